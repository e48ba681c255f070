"""``SerialLink`` byte for byte, without the simulator.

In the manner of PyMeasure's ``expected_protocol``: each test states the
exact request bytes the link must send and the exact bytes the rig answers.
The rig is a scripted peer thread behind a real TCP socket
(``socket://127.0.0.1:PORT``, :class:`link_support.ScriptedPeer`), so the
link does real I/O through pyserial; the peer checks every request it reads
against the script, and the test fails if the link sent anything else, or
not everything.  Most tests drive the link through ``SerialRig``'s commands
(the frames are those of real commands); one runs over pyserial's
``loop://`` with the replies pre-loaded.
"""

from __future__ import annotations

import datetime
import logging
import socket
import time
import tracemalloc

import pytest

from gonio.devices.base import DeviceConnectionError, DeviceError, DeviceTimeout, Pose
from gonio.devices.link import CHUNK
from gonio.devices.protocol import MAX_LINE
from gonio.devices.serial_rig import SerialRig

from link_support import CLOSE, HELLO, ID_OK, SILENT, make, rep, req

# --------------------------------------------------------------------------- message ids


def test_ids_cycle_from_99_to_00():
    script = [HELLO] + [(req(f"{i:02d} STATUS"), [rep(f"{i:02d} OK IDLE 0000")]) for i in range(2, 100)]
    script += [(req("00 STATUS"), [rep("00 OK IDLE 0000")]), (req("01 STATUS"), [rep("01 OK IDLE 0000")])]
    peer, rig = make(script)
    rig.connect()
    for _ in range(100):
        rig.status()
    peer.check(rig)



# --------------------------------------------------------------------------- stale, damaged, lost


def test_a_stale_reply_is_discarded_and_the_right_one_taken():
    peer, rig = make([
        HELLO,
        (req("02 GET GAIN"), [rep("02 OK IDLE 0000 1")]),
        # the late answer to an earlier MEAS (id 97), with other counts, arrives first
        (req("03 MEAS 10"), [rep("97 OK IDLE 0000 9 9 9 100 1000000"),
                             rep("03 OK IDLE 0000 2150.25 1873.5 1402.125 100 1000000")]),
    ])
    rig.connect()
    assert rig.measure(10).counts == (2150.25, 1873.5, 1402.125)
    assert rig.stats["stale"] == 1 and rig.stats["retries"] == 0
    assert any("stale" in line and "<97" in line for line in rig.transcript_lines())
    peer.check(rig)


@pytest.mark.parametrize("damage", [
    lambda frame: frame.replace(b"2150.25", b"2150.35"),       # a flipped digit: bad checksum
    lambda frame: frame[:-4] + b"\n",                          # truncated: no checksum
    lambda frame: b"\x00\xff<" + frame[4:],                    # the id lost in line noise
    lambda frame: frame.replace(b" 100 ", b" 1e999 "),         # a checksum the damage happened to keep
], ids=["bad-checksum", "truncated", "garbled-id", "non-number"])
def test_a_damaged_reply_makes_the_same_request_go_again_with_the_same_id(damage):
    good = rep("03 OK IDLE 0000 2150.25 1873.5 1402.125 100 1000000")
    bad = damage(good)
    if b"1e999" in bad:  # re-frame it so that only the data, not the checksum, betray it
        bad = rep(bad[1:bad.index(b"*")].decode())
    peer, rig = make([
        HELLO,
        (req("02 GET GAIN"), [rep("02 OK IDLE 0000 1")]),
        (req("03 MEAS 10"), [bad]),
        (req("03 MEAS 10"), [good]),
        (req("03 MEAS 10"), [good]),  # after damage, a reply is taken once two copies agree
    ])
    rig.connect()
    assert rig.measure(10).counts == (2150.25, 1873.5, 1402.125)
    assert rig.stats["retries"] == 1 and rig.stats["confirmations"] == 1
    peer.check(rig)


def test_after_damage_replies_are_taken_only_when_two_copies_agree():
    good = rep("04 OK IDLE 0000 2150.25 1873.5 1402.125 100 1000000")
    # a damaged copy whose checksum still matches (two bytes changed, their sum kept)
    forged = rep("04 OK IDLE 0000 2150.25 1873.5 1402.125 100 1000000").replace(b"2150.25", b"2160.15")
    assert forged[-4:-1] == good[-4:-1]
    peer, rig = make([
        HELLO,
        (req("02 GET GAIN"), [rep("02 OK IDLE 0000 1")[:-5] + b"*00\n"]),  # damaged: the link is suspect now
        (req("02 GET GAIN"), [rep("02 OK IDLE 0000 1")]),
        (req("02 GET GAIN"), [rep("02 OK IDLE 0000 1")]),
        (req("03 SET LAMP ON"), [rep("03 OK IDLE 0000")]),
        (req("03 SET LAMP ON"), [rep("03 OK IDLE 0000")]),
        (req("04 MEAS 10"), [forged]),
        (req("04 MEAS 10"), [good]),   # disagrees with the first copy: neither is taken
        (req("04 MEAS 10"), [good]),   # agrees with the second: taken
    ])
    rig.connect()
    assert rig.gain() == 1
    rig.set_lamp(True)
    assert rig.measure(10).counts == (2150.25, 1873.5, 1402.125)
    peer.check(rig)


def test_confirm_never_takes_the_first_intact_reply():
    peer, rig = make([
        HELLO,
        (req("02 STATUS"), [b"<02 OK IDLE 0000*00\n"]),
        (req("02 STATUS"), [rep("02 OK IDLE 0000")]),
    ], confirm="never")
    rig.connect()
    rig.status()
    assert rig.stats["confirmations"] == 0
    peer.check(rig)


def test_noise_before_the_start_character_and_empty_lines_are_ignored():
    peer, rig = make([
        HELLO,
        (req("02 POS"), [b"\r\n", b"#@!" + rep("02 OK IDLE 0000 1 2 3 4").replace(b"\n", b"\r\n")]),
    ])
    rig.connect()
    assert rig.position().degrees() == pytest.approx((1, 2, 3, 4))
    assert rig.stats["retries"] == 0 and rig.stats["confirmations"] == 0
    peer.check(rig)


def test_a_line_without_a_start_character_is_a_damaged_reply():
    # the rig sends nothing unsolicited, so such a line is most likely our reply with its '<' hit
    peer, rig = make([
        HELLO,
        (req("02 POS"), [b"\x00\x13 ~ line noise ~\r\n"]),
        (req("02 POS"), [rep("02 OK IDLE 0000 1 2 3 4")]),
        (req("02 POS"), [rep("02 OK IDLE 0000 1 2 3 4")]),
    ])
    rig.connect()
    assert rig.position().degrees() == pytest.approx((1, 2, 3, 4))
    assert rig.stats["retries"] == 1
    peer.check(rig)


def test_a_lost_reply_is_asked_for_again_and_the_cached_answer_taken():
    peer, rig = make([
        HELLO,
        (req("02 MOVE 0 30 120 30"), SILENT),
        (req("02 MOVE 0 30 120 30"), [rep("02 OK BUSY 0000")]),
        (req("03 STATUS"), [rep("03 OK IDLE 0000")]),
    ], reply_timeout=0.05)
    rig.connect()
    rig.move_to(Pose.from_degrees(0, 30, 120, 30), timeout=1)
    assert rig.stats["retries"] == 1 and rig.stats["timeouts"] == 1
    peer.check(rig)


def test_no_reply_at_all_gives_device_timeout_with_the_transcript():
    peer, rig = make([HELLO] + [(req("02 STATUS"), SILENT)] * 3, reply_timeout=0.05, retries=2)
    rig.connect()
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout) as timeout:
        rig.status()
    assert time.monotonic() - t0 < 1.0
    error = timeout.value
    assert "no valid reply to STATUS (id 02) after 3 attempt(s)" in str(error)
    sent = [line for line in error.transcript if " TX " in line]
    assert len(sent) >= 3 and all(repr(req("02 STATUS")) in line for line in sent[-3:])
    assert "last lines" in str(error) and ">02 STATUS" in str(error)
    peer.check(rig)


def test_rj_badck_makes_the_request_go_again():
    peer, rig = make([
        HELLO,
        (req("02 SET LAMP ON"), [rep("02 RJ IDLE 0040 BADCK")]),
        (req("02 SET LAMP ON"), [rep("-- RJ IDLE 0040 BADCK")]),   # the rig could not even read the id
        (req("02 SET LAMP ON"), [rep("02 OK IDLE 0000")]),
        (req("02 SET LAMP ON"), [rep("02 OK IDLE 0000")]),         # the confirming copy
    ])
    rig.connect()
    rig.set_lamp(True)
    assert rig.stats["retries"] == 2
    peer.check(rig)


def test_rj_badck_every_time_gives_up_after_the_retries():
    peer, rig = make([HELLO] + [(req("02 HOME"), [rep("02 RJ IDLE 0041 BADCK")])] * 2, retries=1)
    rig.connect()
    with pytest.raises(DeviceTimeout, match="request damaged on the way"):
        rig.home(timeout=1)
    peer.check(rig)



# --------------------------------------------------------------------------- the port going away


def test_the_driver_reconnects_and_sends_the_request_again():
    peer, rig = make([
        HELLO,
        (req("02 MEAS 10"), []), CLOSE,            # the connection drops before the reply
        (req("02 MEAS 10"), [rep("02 OK IDLE 0000 5 6 7 1 1000")]),
    ])
    rig._gain = 1
    rig.connect()
    assert rig.measure(10).counts == (5, 6, 7)
    assert rig.stats["reconnects"] == 1
    peer.check(rig)


def test_a_port_that_never_comes_back_is_a_connection_error():
    peer, rig = make([HELLO], reconnect_attempts=2)
    rig.connect()
    peer.check()  # the peer has closed the connection and stopped listening: reopening is refused
    with pytest.raises(DeviceConnectionError, match="did not come back after 2 reconnection attempt"):
        rig.status()


def test_connecting_to_nothing_is_a_connection_error():
    with socket.create_server(("127.0.0.1", 0)) as s:
        port = s.getsockname()[1]
    with pytest.raises(DeviceConnectionError, match="cannot open"):
        SerialRig(f"socket://127.0.0.1:{port}").connect()


# --------------------------------------------------------------------------- loop:// and the transcript


def test_over_loop_with_preloaded_replies(tmp_path):
    log = tmp_path / "rig.log"
    rig = SerialRig("loop://", reply_timeout=0.2, transcript=log)
    rig.open()
    # loop:// reads back what is written: the replies go in first, the driver's own
    # requests come back after them and are ignored as lines without a reply start
    rig.link.port.write(ID_OK + rep("57 OK IDLE 0000 1 1 1 1 1") + rep("02 OK IDLE 0000 8")
                   + rep("03 OK IDLE 0000 3 2 1 0 10"))
    rig.connect()
    assert rig.gain() == 8
    assert rig.measure(1).counts == (3, 2, 1)
    # what the driver wrote came back after the replies: exactly its three requests
    echoed = bytes(rig.link._buffer) + rig.link.port.read(rig.link.port.in_waiting)
    assert echoed == b">01 ID*F2\n" + req("02 GET GAIN") + req("03 MEAS 1")
    rig.close()
    text = log.read_text().splitlines()
    assert any(" TX b'>01 ID*F2\\n'" in line for line in text)
    assert any(" RX " in line and "<57" in line and "stale" in line for line in text)


def test_the_transcript_has_timestamped_lines(tmp_path):
    peer, rig = make([HELLO, (req("02 STATUS"), [rep("02 OK IDLE 0000")])], transcript=tmp_path / "t.log")
    rig.connect()
    rig.status()
    peer.check(rig)
    lines = (tmp_path / "t.log").read_text().splitlines()
    exchange = [line for line in lines if " TX " in line or " RX " in line]
    assert [line.split(" ", 1)[1] for line in exchange] == [
        "TX b'>01 ID*F2\\n'", f"RX {ID_OK!r}", f"TX {req('02 STATUS')!r}", f"RX {rep('02 OK IDLE 0000')!r}"]
    for line in exchange:
        datetime.datetime.fromisoformat(line.split(" ", 1)[0])


# --------------------------------------------------------------------------- the 256-byte line limit


def pos_reply(mid, length):
    """A valid ``POS`` reply to ``mid`` (degrees 1 2 3 4) whose frame is ``length`` bytes before its LF."""
    head, tail = f"{mid} OK IDLE 0000 1.", " 2 3 4"
    body = head + "0" * (length - 4 - len(head) - len(tail)) + tail   # '<' + body + '*CK'
    frame = rep(body)
    assert len(frame) == length + 1
    return frame


def test_a_reply_of_exactly_the_line_limit_is_taken():
    peer, rig = make([HELLO, (req("02 POS"), [pos_reply("02", MAX_LINE)]),
                      (req("03 POS"), [pos_reply("03", MAX_LINE)[:-1] + b"\r\n"])])  # a CR before the LF is no byte
    rig.connect()
    assert rig.position().degrees() == pytest.approx((1, 2, 3, 4))
    assert rig.position().degrees() == pytest.approx((1, 2, 3, 4))
    assert rig.stats["damaged"] == 0 and rig.stats["retries"] == 0
    peer.check(rig)


@pytest.mark.parametrize("pieces", [1, 7], ids=["one-chunk", "in-pieces"])
def test_an_overlong_line_is_dropped_and_counted_and_the_next_valid_reply_taken(pieces):
    # one byte over the limit, and valid but for its length: a frame the codec alone would take
    long = pos_reply("02", MAX_LINE + 1)
    size = -(-len(long) // pieces)
    peer, rig = make([
        HELLO,
        (req("02 POS"), [long[i:i + size] for i in range(0, len(long), size)]),
        (req("02 POS"), [pos_reply("02", 40)]),
        (req("02 POS"), [pos_reply("02", 40)]),   # after damage, a reply is taken once two copies agree
    ])
    rig.connect()
    assert rig.position().degrees() == pytest.approx((1, 2, 3, 4))
    assert rig.stats["overlong"] == 1 and rig.stats["damaged"] == 1 and rig.stats["retries"] == 1
    assert any("longer than 256 bytes" in line for line in rig.transcript_lines())
    peer.check(rig)


def test_a_valid_reply_right_behind_an_overlong_line_is_taken():
    long = b"<" + b"x" * 5000 + b"\n"
    peer, rig = make([
        HELLO,
        (req("02 POS"), [long + pos_reply("02", 40)]),   # both in one send: read in the same chunk
        (req("02 POS"), [pos_reply("02", 40)]),
        (req("02 POS"), [pos_reply("02", 40)]),
    ])
    rig.connect()
    assert rig.position().degrees() == pytest.approx((1, 2, 3, 4))
    assert rig.stats["overlong"] == 1 and rig.stats["retries"] == 1
    peer.check(rig)


def test_a_peer_sending_only_overlong_lines_gives_a_clear_error():
    long = b"<02 OK IDLE 0000 " + b"9" * 1000 + b"\n"
    peer, rig = make([HELLO] + [(req("02 POS"), [long])] * 3, retries=2)
    rig.connect()
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout) as timeout:
        rig.position()
    assert time.monotonic() - t0 < 1.0
    assert "after 3 attempt(s)" in str(timeout.value)
    assert "a line longer than the protocol's limit of 256 bytes" in str(timeout.value)
    assert rig.stats["overlong"] == 3
    peer.check(rig)


def test_a_peer_babbling_without_end_of_line_does_not_grow_memory():
    babble = b"<" + b"7" * 2_000_000   # 2 MB, no LF ever
    peer, rig = make([HELLO, (req("02 POS"), [babble]), (req("02 POS"), SILENT)], retries=1)
    rig.connect()
    tracemalloc.start()
    try:
        with pytest.raises(DeviceTimeout, match="still inside a line longer than 256 bytes"):
            rig.position()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 200_000
    assert len(rig.link._buffer) <= MAX_LINE + CHUNK
    assert rig.stats["overlong"] == 1 and rig.stats["timeouts"] == 1
    peer.check(rig)


# --------------------------------------------------------------------------- the logger


def test_every_line_goes_to_the_link_logger_at_debug(caplog):
    peer, rig = make([HELLO, (req("02 STATUS"), [rep("02 OK IDLE 0000")])])
    with caplog.at_level(logging.DEBUG, logger="gonio.devices.link"):
        rig.connect()
        rig.status()
    peer.check(rig)
    records = [r for r in caplog.records if r.name == "gonio.devices.link"]
    assert all(r.levelno == logging.DEBUG for r in records)
    exchange = [r.getMessage().split(" ", 1) for r in records if " TX " in r.getMessage() or " RX " in r.getMessage()]
    assert [text for _, text in exchange] == [
        f"{peer.url} TX b'>01 ID*F2\\n'", f"{peer.url} RX {ID_OK!r}",
        f"{peer.url} TX {req('02 STATUS')!r}", f"{peer.url} RX {rep('02 OK IDLE 0000')!r}"]
    for stamp, _ in exchange:
        datetime.datetime.fromisoformat(stamp)


def test_the_transcript_file_goes_on_after_a_failed_connect(tmp_path):
    log = tmp_path / "t.log"
    peer, rig = make([(req("01 ID"), [rep("01 OK IDLE 0041 gonio-sim 2 0.9.0 SIM-0001")]), CLOSE,
                      (req("02 ID"), [rep("02 OK IDLE 0041 gonio-sim 1 0.1.0 SIM-0001")])], transcript=log)
    with pytest.raises(DeviceError, match="protocol version 2"):
        rig.connect()
    rig.connect()   # the same rig, once its firmware is right
    peer.check(rig)
    sent = [line.split(" ", 1)[1] for line in log.read_text().splitlines() if " TX " in line]
    assert sent == [f"TX {req('01 ID')!r}", f"TX {req('02 ID')!r}"]
