"""Choosing the GL backend in a fresh process (mujoco reads MUJOCO_GL once, at its first import): a working
one when unset, a clear error when unusable, never a hang (the subprocess timeout proves it). A stale
DISPLAY (set, with no X server behind it) falls back to a headless backend; probing it is bounded."""

import json
import os
import socket
import subprocess
import sys
import time

import pytest

from onevla.sim import gl
from onevla.sim.gl import HEADLESS_BACKENDS, VALID_BACKENDS, has_library, x_display_answers

TIMEOUT = 120  # [s] a hung backend fails the test instead of the run

_SCRIPT = """
import json, os
try:
    import gymnasium as gym
    import onevla.sim
    env = gym.make("OneVLA/WidowX-PutCarrotOnPlate-v0", image_size=56, cameras=("third_person",))
    obs, _ = env.reset(seed=0)
    image = obs["images"]["third_person"]
    print(json.dumps({"backend": os.environ.get("MUJOCO_GL"), "mean": float(image.mean()),
                      "std": float(image.std())}))
except Exception as exc:
    print(json.dumps({"error": type(exc).__name__, "message": str(exc)}))
"""


def _run_fresh(mujoco_gl: str | None, display: str | None = None) -> dict:
    """The script's result in a fresh process, with its stderr under "stderr"."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    if mujoco_gl is not None:
        env["MUJOCO_GL"] = mujoco_gl
    if display is not None:
        env["DISPLAY"] = display
    done = subprocess.run(
        [sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=TIMEOUT, check=False
    )
    assert done.returncode == 0, done.stderr
    return {**json.loads(done.stdout.strip().splitlines()[-1]), "stderr": done.stderr}


def test_unset_mujoco_gl_on_headless_machine_picks_a_working_backend():
    result = _run_fresh(None)
    assert "error" not in result, result
    assert result["backend"] in VALID_BACKENDS
    assert result["mean"] > 20 and result["std"] > 5  # a scene, not a black or blank frame


def test_unknown_mujoco_gl_is_a_render_error_naming_the_variable():
    result = _run_fresh("bogus")
    assert result.get("error") == "RenderError", result
    assert "MUJOCO_GL" in result["message"] and "bogus" in result["message"]
    assert all(backend in result["message"] for backend in VALID_BACKENDS)


def test_backend_whose_library_is_missing_is_a_render_error_naming_the_variable():
    missing = [b for b in ("osmesa", "egl") if not has_library(b)]
    if not missing:
        pytest.skip("both EGL and OSMesa are installed here: no missing library to name")
    result = _run_fresh(missing[0])
    assert result.get("error") == "RenderError", result
    assert f"MUJOCO_GL={missing[0]}" in result["message"] and "not installed" in result["message"]


def test_a_model_can_share_the_process_with_the_renderer():
    """Rendering with Mesa's software GL and then importing torchvision (as an eval worker does) must not
    crash: the renderer loads Triton before the first GL context (sim/gl.py)."""
    import subprocess
    import sys

    code = (
        "import gymnasium as gym, onevla.sim\n"
        "env = gym.make('OneVLA/WidowX-PutCarrotOnPlate-v0', image_size=56)\n"
        "env.reset(seed=0)\n"
        "env.close()\n"
        "import torchvision\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_stale_display_falls_back_to_a_headless_backend_with_a_warning():
    """DISPLAY names a display no X server serves (as after the desktop session that set it has gone): the
    env still renders, offscreen, and a warning names the variable."""
    display = next(f":{n}" for n in range(99, 200) if not x_display_answers(f":{n}"))
    result = _run_fresh(None, display=display)
    assert "error" not in result, result
    assert result["backend"] in HEADLESS_BACKENDS
    assert result["mean"] > 20 and result["std"] > 5
    assert f"DISPLAY={display!r}" in result["stderr"] and "RuntimeWarning" in result["stderr"]


def _unix_socket(path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.bind(str(path))
    return sock


def test_display_probe_tells_a_listening_x_socket_from_a_missing_or_dead_one(tmp_path, monkeypatch):
    monkeypatch.setattr(gl, "X_SOCKET_DIR", str(tmp_path))
    assert not x_display_answers(":7")  # no socket at all
    _unix_socket(tmp_path / "X7").close()  # a socket file left behind by a server that has gone
    assert (tmp_path / "X7").exists() and not x_display_answers(":7")
    with _unix_socket(tmp_path / "X8") as server:
        server.listen(1)
        assert x_display_answers(":8") and x_display_answers("unix:8.0")
    assert not x_display_answers("garbage") and not x_display_answers(":x")
    assert x_display_answers("otherhost:0")  # another host is trusted: probing it would need DNS


def test_display_probe_never_hangs_on_a_server_that_does_not_accept(tmp_path, monkeypatch):
    """A listening socket whose backlog is full blocks a plain connect forever; the probe gives up."""
    monkeypatch.setattr(gl, "X_SOCKET_DIR", str(tmp_path))
    with _unix_socket(tmp_path / "X9") as server:
        server.listen(0)
        waiting = []
        try:
            while True:  # fill the backlog: the next connect would block
                client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                client.setblocking(False)
                waiting.append(client)
                client.connect(str(tmp_path / "X9"))
        except BlockingIOError:
            pass
        t0 = time.monotonic()
        assert not x_display_answers(":9", timeout=0.2)
        assert time.monotonic() - t0 < 2.0
        for client in waiting:
            client.close()


def test_display_probe_tries_localhost_displays_on_their_tcp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        for number in range(40, 90):
            try:
                server.bind(("127.0.0.1", gl.X_TCP_PORT + number))
                break
            except OSError:
                continue
        else:
            pytest.skip("no free TCP port in 6040-6089 to stand in for an X server")
        server.listen(1)
        assert x_display_answers(f"localhost:{number}.0") and x_display_answers(f"127.0.0.1:{number}")
    assert not x_display_answers(f"localhost:{number}")
