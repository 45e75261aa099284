"""`srf view` and `srf render --scene` on the command line: bad input is one line and exit
status 2 before a port is bound; the server listens on 127.0.0.1 unless --host says otherwise."""

import os
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from srf.files import read_exr
from tests.test_cli import assert_user_error, run


def test_view_refuses_bad_input_before_binding(tiny_store, tmp_path):
    assert_user_error(run("view", tmp_path / "nothing.srf"), "nothing.srf")
    (tmp_path / "plain").mkdir()
    assert_user_error(run("view", tmp_path / "plain"))
    assert_user_error(run("view", tiny_store, "--resolution", "10"), "--resolution")
    assert_user_error(run("view", tiny_store, "--preview", "2"), "--preview")
    assert_user_error(run("view", tiny_store, "--env", tmp_path / "missing.exr"), "missing.exr")
    assert_user_error(run("view", tiny_store, "--port", "0"), "--port")
    bad = tmp_path / "bad.toml"
    bad.write_text(f'store = "{tiny_store}"\n[camera]\nfov = 500\n[[light]]\nposition = [2, 0, 1]\n')
    assert_user_error(run("view", tiny_store, bad), "bad.toml:3", "fov")


def test_view_port_in_use_is_one_line(tiny_store):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert_user_error(run("view", tiny_store, "--port", port), f"port {port}", "--port")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args):
    env = dict(os.environ, COLUMNS="200")
    p = subprocess.Popen([sys.executable, "-m", "srf.cli", *map(str, args)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env)
    return p


def _wait_http(port: int, timeout: float = 60.0) -> str:
    end = time.time() + timeout
    while time.time() < end:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
                return r.read().decode(errors="replace")
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"no server on port {port}")


def _listening(port: int) -> set[str]:
    """The IPv4 addresses with a socket listening on ``port`` (Linux's /proc/net/tcp)."""
    if not os.path.exists("/proc/net/tcp"):
        pytest.skip("no /proc/net/tcp")
    out = set()
    with open("/proc/net/tcp") as f:
        lines = f.read().splitlines()[1:]
    for line in lines:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if int(p, 16) == port and state == "0A":  # LISTEN
            out.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    assert out, f"nothing listens on port {port}"
    return out


@pytest.mark.slow
def test_view_serves_loopback_and_warns_when_exposed(tiny_store):
    port = _free_port()
    p = _start(["view", tiny_store, "--port", port])
    try:
        assert "<html" in _wait_http(port).lower()
        assert _listening(port) <= {"127.0.0.1"}, _listening(port)
    finally:
        p.terminate()
        _, err = p.communicate(timeout=30)
    assert "warning" not in err.lower(), err
    port = _free_port()
    p = _start(["view", tiny_store, "--port", port, "--host", "0.0.0.0"])
    try:
        _wait_http(port)
        assert _listening(port) <= {"0.0.0.0"}
    finally:
        p.terminate()
        _, err = p.communicate(timeout=30)
    assert "warning:" in err and "0.0.0.0" in err, err


def test_render_scene(tiny_store, tmp_path):
    """`srf render --scene` renders a scene file's frame at --time as `srf animate` does."""
    from srf.animate import animate

    scene = tmp_path / "clip.toml"
    scene.write_text(f'store = "{tiny_store}"\n[output]\nsize = [48, 32]\nfps = 2\nduration = 1.0\n'
                     'formats = ["exr"]\ncontact_sheet = false\n'
                     '[[light]]\nposition = [[0.0, [2.0, 0.0, 1.0]], [1.0, [0.0, 2.0, 1.0]]]\n'
                     '[[warp]]\nname = "twist"\nangle = [[0.0, 0.0], [1.0, 60.0]]\n')
    animate(scene, tmp_path / "out")
    res = run("render", "--scene", scene, "--time", 0.5, "-o", tmp_path / "f.exr")
    assert res.exit_code == 0, res.output
    a = read_exr(tmp_path / "f.exr")["RGBA"]
    b = read_exr(tmp_path / "out" / "frames" / "frame_00001.exr")["RGBA"]
    assert a.shape == (32, 48, 4) and np.array_equal(a, b)
    res = run("render", "--scene", scene, "--time", 0.5, "-o", tmp_path / "f.png")
    assert res.exit_code == 0 and (tmp_path / "f.png").stat().st_size > 0
    assert_user_error(run("render", tiny_store, "--scene", scene, "-o", tmp_path / "g.exr"), "STORE", "--scene")
    assert_user_error(run("render", "--scene", scene, "--camera", "view:0", "-o", tmp_path / "g.exr"), "--camera")
    assert_user_error(run("render", "-o", tmp_path / "g.exr"), "STORE")
    assert not (tmp_path / "g.exr").exists()
