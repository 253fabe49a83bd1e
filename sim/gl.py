"""Choosing MuJoCo's OpenGL backend before mujoco is first imported (DESIGN.md 4).

mujoco reads `MUJOCO_GL` once, at its first import; set later it is ignored and the renderer fails. So
`onevla.sim` calls `choose_backend()` on import: an unset variable becomes `egl` on a headless Linux machine
(Mesa's software EGL works everywhere here), `glfw` where a display exists. A value mujoco does not know is
a clear error. Rendering failures are turned into a `RenderError` naming the variable.
"""

import os
import sys

VALID_BACKENDS = ("egl", "osmesa", "glfw")
_chosen_too_late = False  # mujoco was already imported when choose_backend() ran with MUJOCO_GL unset


def choose_backend() -> str:
    """Set `MUJOCO_GL` if unset and return it; raise if it is set to something mujoco cannot use."""
    from onevla.errors import RenderError

    value = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not value:
        headless = sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        )
        value = "egl" if headless else "glfw"
        if "mujoco" in sys.modules:
            global _chosen_too_late
            _chosen_too_late = True
        else:
            os.environ["MUJOCO_GL"] = value
    elif value not in VALID_BACKENDS:
        raise RenderError(
            f"MUJOCO_GL={value!r} is not a backend mujoco can render with; "
            f"use one of {', '.join(VALID_BACKENDS)} (egl on a headless machine)"
        )
    return value


def render_error(exc: Exception) -> Exception:
    """A clear error for a renderer that failed to start."""
    from onevla.errors import RenderError

    value = os.environ.get("MUJOCO_GL", "<unset>")
    late = (
        " (mujoco was imported before onevla.sim, so onevla could not choose one)" if _chosen_too_late else ""
    )
    return RenderError(
        f"offscreen rendering failed with MUJOCO_GL={value}{late}: {exc}. Set MUJOCO_GL to one "
        f"of {', '.join(VALID_BACKENDS)} before mujoco is first imported; on a headless "
        "machine use egl (needs libEGL, e.g. Debian's libegl1) or osmesa (libosmesa6)."
    )
