"""Hostile requests over a real uvicorn server: no file is created, truncated or read through the API.

Each request names a file of the test's folder through a device URL
(pyserial's ``spy://`` opened its ``?file=`` for writing while the URL was
checked) or a material path; the folder is walked before and after, so a
file created, truncated, rewritten or replaced fails the test.  Rig dicts
with huge numbers are refused with a 422 naming the field before the planner
runs; ``GET /`` and ``GET /devices`` tell the store's path and the
simulators' pids only to a token holder; the OpenAPI schema declares the
error body every error sends.
"""

from __future__ import annotations

import os
import pty
import stat

import pytest

from gonio.acquisition.planner import make_plan
from gonio.devices.rig_model import RigModel
from gonio.devices.urls import DeviceUrlError, check_device_url

from api_support import client, thread_server

SECRET = "root:x:0:0:TOPSECRET-LINE:/root:/bin/bash\n"


def walk(folder):
    """``{relative path: (kind, content)}`` of everything under ``folder``, read without following links."""
    found = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = os.path.join(root, name)
            st = os.lstat(path)
            if stat.S_ISLNK(st.st_mode):
                found[os.path.relpath(path, folder)] = ("link", os.readlink(path))
            elif stat.S_ISREG(st.st_mode):
                with open(path, "rb") as f:
                    found[os.path.relpath(path, folder)] = ("file", f.read(), st.st_mtime_ns)
            else:
                found[os.path.relpath(path, folder)] = (stat.S_IFMT(st.st_mode), st.st_mtime_ns)
    return found


@pytest.fixture(scope="module")
def bait(tmp_path_factory):
    """A folder of files a hostile request might name: text files, a symlink, a FIFO, a folder."""
    folder = tmp_path_factory.mktemp("bait")
    (folder / "passwd").write_text(SECRET)
    (folder / "victim.log").write_text("precious measurements\n" * 50)
    (folder / "a-folder").mkdir()
    os.symlink(folder / "passwd", folder / "link-to-passwd")
    os.mkfifo(folder / "fifo")
    materials = folder / "materials"
    materials.mkdir()
    (materials / "text.binary").write_text(SECRET * 3)
    os.symlink(folder / "passwd", materials / "escape.binary")
    os.symlink(folder / "passwd", folder / "passwd.binary")
    return folder


@pytest.fixture(scope="module")
def server(tmp_path_factory, bait):
    db = tmp_path_factory.mktemp("hostile") / "gonio.sqlite"
    with thread_server(db, materials_dir=bait / "materials") as (url, app):
        yield url


def hostile_urls(bait):
    return [
        f"spy://127.0.0.1:1?file={bait}/victim.log&bogus=1",
        f"spy://127.0.0.1:1?file={bait}/victim.log",
        f"spy://127.0.0.1:1?file={bait}/created-by-spy.log",
        f"spy://loop://?file={bait}/created-too.log",
        "loop://",
        str(bait / "passwd"),
        str(bait / "link-to-passwd"),
        str(bait / "a-folder"),
        str(bait / "fifo"),
        str(bait / "missing-device"),
        "passwd",
        f"file://{bait}/passwd",
        "hwgrep://.*",
        "alt:///dev/null?class=PosixPollSerial",
        "rfc2217://127.0.0.1:0",
        "rfc2217://127.0.0.1:70000",
        "rfc2217://127.0.0.1:-5",
        "socket://127.0.0.1:9?logging=debug",
        "socket://127.0.0.1:9/path",
        "socket://user@127.0.0.1:9",
        "socket://:9",
        "socket://127.0.0.1",
        "/dev/null",
        "/dev/zero",
        "/dev/tty",
        "socket://127.0.0.1:9\x00",
        "/dev/pts/0\n",
        " socket://127.0.0.1:9",
        "socket://" + "a" * 600 + ":9",
        "/" + "a" * 100_000,
    ]


def test_hostile_device_urls_are_422_and_touch_no_file(server, bait):
    before = walk(bait)
    with client(server) as http:
        for url in hostile_urls(bait):
            response = http.post("/devices", json={"url": url})
            assert response.status_code == 422, (url, response.status_code, response.text[:300])
            detail = response.json()["detail"]
            accepted = "at most 500 characters" if len(url) > 500 else "socket://HOST:PORT"
            assert isinstance(detail, str) and "url" in detail and accepted in detail, (url, detail)
            assert "TOPSECRET" not in detail
        for body in ({"url": 5}, {"url": ["loop://"]}, {"url": {"file": "x"}}, {"url": True}, {"url": ""}):
            response = http.post("/devices", json=body)
            assert response.status_code == 422, (body, response.text)
            assert isinstance(response.json()["detail"], str)
        assert http.get("/devices").json() == []
    assert walk(bait) == before


def test_check_device_url_accepts_a_rigs_ports_and_only_tests_get_loop_and_spy(bait):
    main, worker = pty.openpty()
    try:
        tty = os.ttyname(worker)
        for url in ("socket://127.0.0.1:7777", "socket://[::1]:80", "rfc2217://rig.lab.example:2217", tty):
            assert check_device_url(url) == url
    finally:
        os.close(main)
        os.close(worker)
    for url in ("loop://", f"spy://loop://?file={bait}/spy-test.log"):
        with pytest.raises(DeviceUrlError, match="only tests"):
            check_device_url(url)
        assert check_device_url(url, allow_test_schemes=True) == url
    with pytest.raises(DeviceUrlError, match="regular file") as error:
        check_device_url(str(bait / "passwd"), allow_test_schemes=True)
    assert isinstance(error.value, ValueError) and str(bait / "passwd") in str(error.value)
    assert not (bait / "spy-test.log").exists()


def test_a_pty_is_accepted_as_a_device(server):
    main, worker = pty.openpty()
    try:
        with client(server) as http:
            response = http.post("/devices", json={"url": os.ttyname(worker)})
            assert response.status_code == 201, response.text
            assert response.json()["url"] == os.ttyname(worker) and response.json()["kind"] == "port"
    finally:
        os.close(main)
        os.close(worker)


def test_material_paths_stay_in_the_materials_folder_and_are_never_quoted(server, bait):
    before = walk(bait)
    cases = [
        ("text.binary", "not a MERL table"),
        ("escape.binary", "not inside the materials folder"),
        (str(bait / "passwd.binary"), "not inside the materials folder"),
        ("../passwd.binary", "not inside the materials folder"),
        ("~nosuchuser/table.binary", "does not exist"),
        ("~/table.binary", "does not exist"),
        ("missing.binary", "does not exist"),
        (".binary", "does not exist"),
        ("/etc/passwd", "neither a built-in"),
        ("x\x00.binary", "control characters"),
        ("a" * 1000 + ".binary", "at most 500 characters"),
    ]
    with client(server) as http:
        for material, named in cases:
            for path, body in (("/devices", {"simulator": {"material": material}}),
                               ("/runs", {"plan_id": 1, "device_id": 1, "reference": material})):
                response = http.post(path, json=body)
                assert response.status_code == 422, (path, material, response.text)
                detail = response.json()["detail"]
                assert named in detail, (path, material, detail)
                assert "TOPSECRET" not in detail and "root:x" not in detail
    assert walk(bait) == before


def test_no_table_files_without_a_materials_folder(tmp_path, monkeypatch):
    monkeypatch.delenv("GONIO_MATERIALS_DIR", raising=False)
    with thread_server(tmp_path / "gonio.sqlite") as (url, app), client(url) as http:
        assert app.state.materials_dir is None
        response = http.post("/devices", json={"simulator": {"material": "table.binary"}})
        assert response.status_code == 422 and "--materials" in response.json()["detail"]


def rig(**changes):
    data = RigModel.default().as_dict()
    data.update(changes)
    return data


def test_huge_numbers_in_a_plan_request_are_422_naming_the_field(server):
    axes = rig()["axes"]
    fast = {**axes, "light_azimuth": {**axes["light_azimuth"], "speed": 10**400}}
    cases = [
        ({"rate": 0.01, "rig": rig(azimuth_step=0.00005)}, "azimuth_step"),
        ({"rate": 0.01, "rig": rig(azimuth_step=0.5)}, "azimuth_step"),
        ({"rate": 0.01, "rig": rig(settle_time=10**400)}, "settle_time"),
        ({"rate": 0.01, "rig": rig(axes=fast)}, "speed"),
        ({"rate": 0.01, "rig": rig(home=[0, 0, 0, 10**400])}, "home"),
        ({"rate": 0.01, "rig": rig(axes={"light_azimuth": axes["light_azimuth"]})}, "axes"),
        ({"rate": 0.01, "rig": rig(bogus=1)}, "bogus"),
        ({"rate": 0.01, "block": [2**70, 10, 10]}, "block"),
        ({"rate": 0.01, "block": "1180591620717411303424x10x10"}, "block"),
        ({"rate": 0.01, "block": "9" * 5000 + "x1x1"}, "block"),
        ({"rate": 0.01, "block": [10, 10, 181]}, "block"),
        ({"rate": 0.01, "exposure_ms": 10**400}, "exposure_ms"),
        ({"rate": 0.01, "seed": 2**70}, "seed"),
        ({"rate": 10**400}, "rate"),
        ({"rate": True}, "rate"),  # not a rate of 1: a minute of planning and 800 MB
        ({"rate": "0.01"}, "rate"),
        ({"rate": 0.01, "seed": "5"}, "seed"),
    ]
    with client(server) as http:
        for body, field in cases:
            response = http.post("/plans", json=body)
            assert response.status_code == 422, (body, response.status_code, response.text[:300])
            assert field in response.json()["detail"], (field, response.json()["detail"])
        for body, field in (({"plan_id": 2**70, "device_id": 1}, "plan_id"),
                            ({"plan_id": 1, "device_id": 1, "every": 10**400}, "every")):
            response = http.post("/runs", json=body)
            assert response.status_code == 422 and field in response.json()["detail"], response.text
        for url in (f"/runs/{2**70}", f"/plans/{2**64}", f"/devices/{10**400}", f"/runs/1/readings?after={2**64}"):
            response = http.get(url)
            assert response.status_code == 422, (url, response.text)
        plan = make_plan(0.0005, seed=2).to_dict()
        plan["entries"] = plan["entries"][:20]
        deep = {"file": plan, "x": 1}
        for _ in range(50):
            deep = {"a": deep}
        for file, field in (({**plan, "exposure_ms": 10**400}, "file.exposure_ms"),
                            ({**plan, "exposure_ms": 1e308}, "file.exposure_ms"),
                            ({**plan, "seed": 2**70}, "file.seed"),
                            ({**plan, "block": [2**62, 1, 1]}, "file.block"),
                            ({**plan, "rig": {**plan["rig"], "azimuth_step": 0.00005}}, "file.rig.azimuth_step"),
                            ({**plan, "rig": {**plan["rig"], "settle_time": 1e308}}, "file.rig.settle_time"),
                            ({**plan, "note": deep}, "nested deeper")):
            response = http.post("/plans", json={"file": file})
            assert response.status_code == 422 and field in response.json()["detail"], (field, response.text[:300])
        response = http.post("/plans", content="[" * 100_000 + "]" * 100_000,
                             headers={"Content-Type": "application/json"})
        assert response.status_code == 422 and "JSON" in response.json()["detail"], response.text[:300]
        assert http.get("/plans").json() == []
        assert http.post("/plans", json={"file": plan}).status_code == 201  # the same plan, bounded, is fine


def test_store_path_and_pids_only_with_the_token(tmp_path):
    with thread_server(tmp_path / "gonio.sqlite") as (url, _), client(url) as http, client(url, token=None) as anyone:
        assert http.get("/").json()["store"] == str(tmp_path / "gonio.sqlite")
        assert "store" not in anyone.get("/").json()
        assert "store" not in client(url, token="not-the-token").get("/").json()
        device = http.post("/devices", json={"simulator": {"material": "fabric", "speed": 0}})
        assert device.status_code == 201, device.text
        device = device.json()
        assert device["pid"] > 0
        assert http.get("/devices").json()[0]["pid"] == device["pid"]
        assert http.get(f"/devices/{device['id']}").json()["pid"] == device["pid"]
        for seen in (anyone.get("/devices").json()[0], anyone.get(f"/devices/{device['id']}").json()):
            assert seen["pid"] is None and seen["status"] == "ready"


def test_the_schema_declares_the_error_body_every_error_sends(server):
    with client(server) as http:
        schema = http.get("/openapi.json").json()
        assert "HTTPValidationError" not in schema["components"]["schemas"]
        error = schema["components"]["schemas"]["ErrorOut"]
        assert error["properties"]["detail"]["type"] == "string" and error["required"] == ["detail"]
        for path, items in schema["paths"].items():
            for method, operation in items.items():
                codes = set(operation["responses"])
                for code, answer in operation["responses"].items():
                    if code.startswith("4"):
                        assert answer["content"]["application/json"]["schema"] == {
                            "$ref": "#/components/schemas/ErrorOut"}, (method, path, code)
                if "{" in path:
                    assert {"404", "422"} <= codes, (method, path, codes)
                if method == "post":
                    assert {"401", "403", "422"} <= codes, (method, path, codes)
                if path.startswith("/runs/{run_id}/") and method == "post":
                    assert "409" in codes, (method, path)
        answer = http.post("/runs/1/start")
        assert answer.status_code == 404 and isinstance(answer.json()["detail"], str)
        answer = http.post("/plans", json={"rate": "x"})
        assert answer.status_code == 422 and isinstance(answer.json()["detail"], str)
