"""The protocol codec against the test vectors published in docs/protocol.md."""

import re
from pathlib import Path

import pytest

from gonio.devices.protocol import Flag, ProtocolError, Reply, Request, checksum, decode_reply, decode_request

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def _vectors():
    text = DOC.read_text()
    table = text[text.index("<!-- vectors -->"):text.index("<!-- /vectors -->")]
    rows = re.findall(r"^\| `([^`]+)` \| (request|reply) \| (\S+) \| `([^`]+)` \|$", table, re.M)
    assert len(rows) >= 20, "the vectors table in docs/protocol.md lost rows"
    return rows


@pytest.mark.parametrize("frame, kind, mid, fields", _vectors())
def test_published_vector_encodes_and_decodes(frame, kind, mid, fields):
    words = fields.split(" ")
    if kind == "request":
        request = Request(int(mid), words[0], tuple(words[1:]))
        assert request.encode() == (frame + "\n").encode()
        assert decode_request(frame + "\n") == request
    else:
        reply = Reply(None if mid == "--" else int(mid), words[0] == "OK", words[1] == "BUSY",
                      Flag(int(words[2], 16)), tuple(words[3:]))
        assert reply.encode() == (frame + "\n").encode()
        assert decode_reply(frame + "\r\n") == reply


def test_checksum_worked_by_hand_in_the_spec():
    assert checksum("01 ID") == "F2"
    body = "07 MOVE -45.5 12.25 134.5 60"
    assert (sum(body.encode()) + int(checksum(body), 16)) % 256 == 0


@pytest.mark.parametrize("frame, _kind, _mid, _fields", _vectors())
def test_every_single_byte_error_is_detected(frame, _kind, _mid, _fields):
    decode = decode_request if frame.startswith(">") else decode_reply
    for at in range(1, len(frame)):
        for replacement in "0A *":
            if frame[at] == replacement:
                continue
            damaged = frame[:at] + replacement + frame[at + 1:]
            with pytest.raises(ProtocolError):
                decode(damaged)


def test_garbage_before_the_start_is_discarded():
    assert decode_request("\x00\xffnoise>>03 x>04 STATUS*98\n") == Request(4, "STATUS")


def test_damaged_frames_carry_the_reason_and_the_readable_id():
    with pytest.raises(ProtocolError) as error:
        decode_request(">04 STATUS*00")
    assert (error.value.reason, error.value.message_id) == ("BADCK", 4)
    with pytest.raises(ProtocolError) as error:
        decode_request(">04 ST\u00e9TUS*98")
    assert error.value.reason == "BADCK"
    with pytest.raises(ProtocolError) as error:
        decode_request(">4x STATUS*" + checksum("4x STATUS"))
    assert error.value.reason == "BADFRAME"
    with pytest.raises(ProtocolError) as error:
        decode_request(">04 STATUS")
    assert error.value.reason == "BADFRAME"
    with pytest.raises(ProtocolError, match="start"):
        decode_reply("no frame here")


def test_reply_fields_are_checked():
    body = "05 MAYBE IDLE 0000"
    with pytest.raises(ProtocolError, match="OK\\|RJ"):
        decode_reply("<" + body + "*" + checksum(body))
    body = "05 OK IDLE 00G0"
    with pytest.raises(ProtocolError, match="hex"):
        decode_reply("<" + body + "*" + checksum(body))


def test_ids_outside_0_99_cannot_be_encoded():
    with pytest.raises(ValueError, match="0..99"):
        Request(100, "ID").encode()
