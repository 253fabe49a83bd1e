"""Choosing MuJoCo's OpenGL backend before mujoco is first imported (DESIGN.md 4).

mujoco reads `MUJOCO_GL` once, at its first import; set later it is ignored and the renderer fails. So
`onevla.sim` calls `choose_backend()` on import. An unset variable becomes, on a headless Linux machine, the
first of `egl`, `osmesa` whose system library is installed (Mesa's software EGL works on these machines),
and `glfw` where a display exists. A value mujoco does not know, or one whose library is missing, is a clear
`RenderError` naming the variable (mujoco itself would fail deep inside PyOpenGL). Renderer failures later
are turned into a `RenderError` too.
"""

import ctypes.util
import os
import sys

VALID_BACKENDS = ("egl", "osmesa", "glfw")
HEADLESS_BACKENDS = ("egl", "osmesa")
_SYSTEM_LIBRARY = {"egl": ("EGL", "Debian's libegl1"), "osmesa": ("OSMesa", "Debian's libosmesa6")}
_chosen_too_late = False  # mujoco was already imported when choose_backend() ran with MUJOCO_GL unset


def has_library(backend: str) -> bool:
    """Whether the backend's system library can be found (glfw ships inside its Python wheel)."""
    lib = _SYSTEM_LIBRARY.get(backend)
    return lib is None or ctypes.util.find_library(lib[0]) is not None


def choose_backend() -> str:
    """Set `MUJOCO_GL` if unset and return it; raise if it is set to something that cannot render here."""
    from onevla.errors import RenderError

    global _chosen_too_late
    value = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not value:
        headless = sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        )
        # With no library at all, egl stays the choice and the renderer's error says what to install.
        usable = [b for b in HEADLESS_BACKENDS if has_library(b)] or ["egl"]
        value = usable[0] if headless else "glfw"
        if "mujoco" in sys.modules:
            _chosen_too_late = True
        else:
            os.environ["MUJOCO_GL"] = value
    elif value not in VALID_BACKENDS:
        raise RenderError(
            f"MUJOCO_GL={value!r} is not a backend mujoco can render with; "
            f"use one of {', '.join(VALID_BACKENDS)} (egl on a headless machine)"
        )
    elif "mujoco" not in sys.modules and not has_library(value):
        lib, package = _SYSTEM_LIBRARY[value]
        others = [b for b in HEADLESS_BACKENDS if b != value and has_library(b)]
        hint = f"; {others[0]} is available here" if others else ""
        raise RenderError(
            f"MUJOCO_GL={value} needs the system library lib{lib}, which is not installed "
            f"(install {package}){hint}. Set MUJOCO_GL to one of {', '.join(VALID_BACKENDS)}."
        )
    return value


def preload_triton() -> None:
    """Load Triton (when installed, as beside a CUDA build of torch) before any GL context exists.

    Mesa's software renderer (llvmpipe) loads its LLVM into the process with the first context; Triton's
    library carries its own LLVM, and loading it after Mesa's crashes the process (a segmentation fault in
    `import torchvision`, which imports Triton through torch._dynamo). Loaded first, both work. Triton does
    not import torch, so sim/ stays torch-free; without Triton installed this does nothing."""
    import importlib.util

    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def shadowless_renderer(model, size: int):
    """A `mujoco.Renderer` of `size` x `size` px with shadows off (DESIGN.md 4: on software GL the shadow
    maps are most of a frame's cost); a renderer that cannot start is a clear RenderError."""
    import mujoco

    try:
        renderer = mujoco.Renderer(model, size, size)
    except Exception as exc:  # mujoco raises a FatalError or RuntimeError of its own kind
        raise render_error(exc) from exc
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    return renderer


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
