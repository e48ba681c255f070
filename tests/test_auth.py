"""The bearer-token check against near misses of the token, over a real uvicorn server and raw HTTP/1.1.

:mod:`gonio.api.auth` documents the answers: no ``Authorization`` header,
or one that is not ``Bearer TOKEN``: 401 with ``WWW-Authenticate: Bearer``;
a bearer token that is not the service's: 403.  Every near miss of the
token below (a prefix, a suffix, one character changed, its case changed,
a look-alike, a different scheme, an empty one) must be refused so: a check
weakened to a prefix or suffix match, a case-insensitive or a normalising
comparison fails here.

What counts as the same credentials follows the RFCs, and the framing
variants that carry exactly the token are accepted:

- the scheme is case-insensitive (RFC 7235 section 2.1, which RFC 6750
  section 2.1 builds on): ``bearer TOKEN`` and ``BEARER TOKEN`` are accepted;
- ``"Bearer" 1*SP b64token`` (RFC 6750 section 2.1): one or more spaces
  between scheme and token; a tab there is not a space (401);
- whitespace around a field value is not part of it (RFC 9110 section 5.5):
  ``Authorization:  Bearer TOKEN  `` is the token.

Requests go over a raw socket (an HTTP client library would refuse or
normalise several of them), to ``POST /runs`` with an empty JSON object:
authorised, it is a 422 from the body's validation.
"""

from __future__ import annotations

import base64
import json
import socket
from urllib.parse import urlsplit

import pytest

from api_support import TOKEN, thread_server

#: What ``POST /runs`` with ``{}`` answers once the token is accepted (the body is invalid).
ACCEPTED = 422


@pytest.fixture(scope="module")
def address(tmp_path_factory):
    db = tmp_path_factory.mktemp("auth") / "gonio.sqlite"
    with thread_server(db) as (url, _):
        parts = urlsplit(url)
        yield parts.hostname, parts.port


def post(address, authorization=(), path="/runs"):
    """``(status, headers, body)`` of ``POST path`` with ``{}`` and the given Authorization field values.

    ``authorization``: raw field values (bytes or str, sent as UTF-8), one
    header line each, written as given (no trimming, no validation).
    """
    if isinstance(authorization, (bytes, str)):
        authorization = (authorization,)
    body = b"{}"
    lines = [f"POST {path} HTTP/1.1".encode(), f"Host: {address[0]}:{address[1]}".encode(),
             b"Content-Type: application/json", f"Content-Length: {len(body)}".encode(), b"Connection: close"]
    for value in authorization:
        lines.append(b"Authorization:" + (value if isinstance(value, bytes) else value.encode("utf-8")))
    request = b"\r\n".join(lines) + b"\r\n\r\n" + body
    with socket.create_connection(address, timeout=30) as sock:
        sock.sendall(request)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    head, _, content = reply.partition(b"\r\n\r\n")
    status_line, *header_lines = head.decode("latin-1").split("\r\n")
    headers = {}
    for line in header_lines:
        name, _, value = line.partition(":")
        headers[name.strip().lower()] = value.strip()
    return int(status_line.split()[1]), headers, content


def changed(token, index):
    """``token`` with the character at ``index`` replaced by another allowed one."""
    c = token[index]
    return token[:index] + ("y" if c != "y" else "z") + token[index + 1:]


MIDDLE = len(TOKEN) // 2

#: name -> Authorization value whose bearer token is wrong: 403.
WRONG_TOKEN = {
    "prefix of one character": "Bearer " + TOKEN[:1],
    "prefix 't'": "Bearer t",
    "prefix of half the token": "Bearer " + TOKEN[:MIDDLE],
    "the token less its last character": "Bearer " + TOKEN[:-1],
    "the token less its first character": "Bearer " + TOKEN[1:],
    "the token and a character": "Bearer " + TOKEN + "x",
    "the token twice": "Bearer " + TOKEN + TOKEN,
    "a character before the token": "Bearer x" + TOKEN,
    "first character changed": "Bearer " + changed(TOKEN, 0),
    "middle character changed": "Bearer " + changed(TOKEN, MIDDLE),
    "last character changed": "Bearer " + changed(TOKEN, -1),
    "upper case": "Bearer " + TOKEN.upper(),
    "one character's case changed": "Bearer " + TOKEN[:MIDDLE] + TOKEN[MIDDLE].swapcase() + TOKEN[MIDDLE + 1:],
    "a space inside the token": "Bearer " + TOKEN[:MIDDLE] + " " + TOKEN[MIDDLE:],
    "the token and another word": "Bearer " + TOKEN + " " + TOKEN,
    "a tab inside the token": "Bearer " + TOKEN[:MIDDLE] + "\t" + TOKEN[MIDDLE:],
    "cyrillic look-alike of one letter": "Bearer " + TOKEN.replace("e", "\u0435", 1),
    "fullwidth look-alike": "Bearer " + TOKEN.replace("t", "\uff54", 1),
    "the token percent-encoded": "Bearer " + TOKEN.replace("-", "%2D"),
    "the token base64-encoded": "Bearer " + base64.b64encode(TOKEN.encode()).decode(),
    "the token quoted": f'Bearer "{TOKEN}"',
    "the token as an auth-param": f"Bearer token={TOKEN}",
}

#: name -> Authorization value that is not ``Bearer TOKEN``: 401.
MALFORMED = {
    "empty": "",
    "spaces only": "   ",
    "Bearer alone": "Bearer",
    "Bearer and spaces": "Bearer   ",
    "the token without a scheme": TOKEN,
    "no space after Bearer": "Bearer" + TOKEN,
    "a tab after Bearer": "Bearer\t" + TOKEN,
    "a colon after Bearer": "Bearer: " + TOKEN,
    "Basic with the token": "Basic " + TOKEN,
    "Basic with user and password": "Basic " + base64.b64encode(b"user:" + TOKEN.encode()).decode(),
    "Token scheme": "Token " + TOKEN,
    "Bearer with a letter missing": "Beare " + TOKEN,
    "Bearer with a letter more": "Bearerr " + TOKEN,
    "a look-alike B in Bearer": "\u0392earer " + TOKEN,
    "a prefix of the scheme": "B " + TOKEN,
}

#: name -> Authorization value that carries exactly the token (see the module docstring): accepted.
SAME_TOKEN = {
    "the token": "Bearer " + TOKEN,
    "lower-case scheme": "bearer " + TOKEN,
    "upper-case scheme": "BEARER " + TOKEN,
    "mixed-case scheme": "bEaReR " + TOKEN,
    "two spaces after the scheme": "Bearer  " + TOKEN,
    "spaces around the field value": "   Bearer " + TOKEN + "   ",
    "tabs around the field value": "\tBearer " + TOKEN + "\t",
}


def detail(body):
    found = json.loads(body)
    assert set(found) == {"detail"} and isinstance(found["detail"], str), found
    return found["detail"]


@pytest.mark.parametrize("name", WRONG_TOKEN)
def test_a_near_miss_of_the_token_is_403(address, name):
    status, headers, body = post(address, WRONG_TOKEN[name])
    assert status == 403, (name, status, body)
    assert "token" in detail(body)


@pytest.mark.parametrize("name", MALFORMED)
def test_credentials_that_are_not_bearer_token_are_401_with_the_challenge(address, name):
    status, headers, body = post(address, MALFORMED[name])
    assert status == 401, (name, status, body)
    assert headers["www-authenticate"].startswith("Bearer")
    assert "Bearer" in detail(body)


def test_no_authorization_header_is_401_with_the_challenge(address):
    status, headers, body = post(address)
    assert status == 401 and headers["www-authenticate"] == "Bearer"
    assert "Bearer TOKEN" in detail(body)


@pytest.mark.parametrize("name", SAME_TOKEN)
def test_the_token_itself_is_accepted_however_it_is_framed(address, name):
    status, _, body = post(address, SAME_TOKEN[name])
    assert status == ACCEPTED, (name, status, body)


def test_a_second_authorization_header_does_not_make_a_wrong_one_right(address):
    # The service reads one Authorization header; a client cannot get in by
    # sending a wrong or malformed one first and the token after it.
    status, _, _ = post(address, ("Bearer not-the-token", "Bearer " + TOKEN))
    assert status == 403
    status, _, _ = post(address, ("Bearer", "Bearer " + TOKEN))
    assert status == 401
    status, _, _ = post(address, ("Bearer " + TOKEN[:1], "Bearer " + TOKEN[1:]))
    assert status == 403


def test_near_misses_are_refused_on_other_endpoints(address):
    # a run action and the other collections too: refused before the route is looked at
    for path in ("/runs", "/runs/1/start", "/devices", "/plans"):
        for value in ("Bearer t", "Bearer " + TOKEN[:-1], "Bearer " + TOKEN + "x", "bearer " + TOKEN.upper()):
            status, _, body = post(address, value, path=path)
            assert status == 403, (path, value, status, body)
