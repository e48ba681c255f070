"""The bearer token over a real uvicorn server: near misses of the token are refused, and only the token passes.

A check weakened to a prefix, suffix or case-insensitive match, or one that
strips what it should not, lets one of these through.  GETs stay open, but
a GET with a wrong token sees no more than one without a token.
"""

from __future__ import annotations

import httpx
import pytest

from api_support import TOKEN, thread_server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with thread_server(tmp_path_factory.mktemp("auth") / "gonio.sqlite") as (url, _):
        yield url


def near_misses(token):
    changed = token[:5] + ("A" if token[5] != "A" else "B") + token[6:]
    return [
        ("a prefix", token[:-1]),
        ("a short prefix", token[:1]),
        ("the token and more", token + "x"),
        ("a suffix", token[1:]),
        ("one character changed", changed),
        ("upper case", token.upper()),
        ("twice", token + token),
        ("inner space", token[:4] + " " + token[4:]),
        ("a comma list", f"{token},other"),
    ]


def test_only_the_exact_token_passes(server):
    body = {"rate": "not a number"}  # 422 once past the token: nothing is created
    with httpx.Client(base_url=server, timeout=30) as http:
        for what, token in near_misses(TOKEN):
            response = http.post("/plans", json=body, headers={"Authorization": f"Bearer {token}"})
            assert response.status_code == 403, (what, response.status_code, response.text)
            assert response.json() == {"detail": "the bearer token is not this service's token"}
        for header in ("", "Bearer", TOKEN, f"Basic {TOKEN}", f"Token {TOKEN}", f"Bearer{TOKEN}"):
            response = http.post("/plans", json=body, headers={"Authorization": header})
            assert response.status_code == 401, (header, response.status_code, response.text)
            assert response.headers["www-authenticate"].startswith("Bearer")
        response = http.post("/plans", json=body)
        assert response.status_code == 401
        for header in (f"Bearer {TOKEN}", f"bearer {TOKEN}", f"Bearer  {TOKEN}"):
            response = http.post("/plans", json=body, headers={"Authorization": header})
            assert response.status_code == 422 and "rate" in response.json()["detail"], (header, response.text)
        assert http.get("/plans").json() == []


def test_a_get_with_a_wrong_token_sees_what_anyone_sees(server):
    with httpx.Client(base_url=server, timeout=30) as http:
        anyone = http.get("/").json()
        for _, token in near_misses(TOKEN):
            assert http.get("/", headers={"Authorization": f"Bearer {token}"}).json() == anyone
        assert "store" in http.get("/", headers={"Authorization": f"Bearer {TOKEN}"}).json()
