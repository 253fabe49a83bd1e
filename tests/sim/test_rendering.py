"""Choosing the GL backend in a fresh process (mujoco reads MUJOCO_GL once, at its first import): a working
one when unset, a clear error when unusable, never a hang (the subprocess timeout proves it)."""

import json
import os
import subprocess
import sys

import pytest

from onevla.sim.gl import VALID_BACKENDS, has_library

TIMEOUT = 120  # [s] a hung backend fails the test instead of the run

_SCRIPT = """
import json, os
try:
    import gymnasium as gym
    import onevla.sim.registration
    env = gym.make("OneVLA/WidowX-PutCarrotOnPlate-v0", image_size=56, cameras=("third_person",))
    obs, _ = env.reset(seed=0)
    image = obs["images"]["third_person"]
    print(json.dumps({"backend": os.environ.get("MUJOCO_GL"), "mean": float(image.mean()),
                      "std": float(image.std())}))
except Exception as exc:
    print(json.dumps({"error": type(exc).__name__, "message": str(exc)}))
"""


def _run_fresh(mujoco_gl: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    if mujoco_gl is not None:
        env["MUJOCO_GL"] = mujoco_gl
    done = subprocess.run(
        [sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=TIMEOUT, check=False
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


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
    crash: onevla.sim loads Triton before the first GL context (sim/gl.py)."""
    import subprocess
    import sys

    code = (
        "import gymnasium as gym, onevla.sim.registration\n"
        "env = gym.make('OneVLA/WidowX-PutCarrotOnPlate-v0', image_size=56)\n"
        "env.reset(seed=0)\n"
        "env.close()\n"
        "import torchvision\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
