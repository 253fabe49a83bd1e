"""Choosing MuJoCo's OpenGL backend before mujoco is first imported.

mujoco reads `MUJOCO_GL` once, at its first import; set later it is ignored and the renderer fails. So
`onevla.sim` calls `choose_backend()` on import. An unset variable becomes, on a headless Linux machine, the
first of `egl`, `osmesa` whose system library is installed (Mesa's software EGL works on these machines),
and `glfw` where a display server answers. A `DISPLAY` or `WAYLAND_DISPLAY` that is set but stale (a
desktop session inherited by tmux, an SSH forwarding that has closed) would make glfw fail, so it is probed
first: a connection to its socket with a timeout of PROBE_TIMEOUT, never a hang; one that does not answer
gives the headless choice and a warning. A value mujoco does not know, or one whose library is missing, is a
clear `RenderError` naming the variable (mujoco itself would fail deep inside PyOpenGL). Renderer failures
later are turned into a `RenderError` too.
"""

import ctypes.util
import ipaddress
import os
import socket
import sys
import warnings

VALID_BACKENDS = ("egl", "osmesa", "glfw")
HEADLESS_BACKENDS = ("egl", "osmesa")
_SYSTEM_LIBRARY = {"egl": ("EGL", "Debian's libegl1"), "osmesa": ("OSMesa", "Debian's libosmesa6")}
_chosen_too_late = False  # mujoco was already imported when choose_backend() ran with MUJOCO_GL unset
X_SOCKET_DIR = "/tmp/.X11-unix"  # a local X server's display :N listens on the socket X<N> here
X_TCP_PORT = 6000  # an X server's display host:N listens on TCP port 6000 + N
PROBE_TIMEOUT = 0.5  # [s] per connection attempt when probing a display server


def has_library(backend: str) -> bool:
    """Whether the backend's system library can be found (glfw ships inside its Python wheel)."""
    lib = _SYSTEM_LIBRARY.get(backend)
    return lib is None or ctypes.util.find_library(lib[0]) is not None


def _connects(family: int, address, timeout: float) -> bool:
    """Whether a stream socket connects to `address` within `timeout` seconds."""
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        try:
            sock.connect(address)
        except OSError:  # refused, missing, or timed out (socket.timeout is an OSError)
            return False
    return True


def x_display_answers(display: str, timeout: float = PROBE_TIMEOUT) -> bool:
    """Whether an X server accepts connections at `display` (`[host]:N[.screen]`), within `timeout` seconds
    per attempt. A local display (`:N`, `unix:N`) is tried on its socket in X_SOCKET_DIR and on Linux's
    abstract socket of the same name (what a container sharing the host's network sees); `localhost:N` or
    an IP address on TCP port X_TCP_PORT + N. A display on another named host is trusted as it is (probing
    it would need a DNS lookup, which has no timeout). Only the connection is tried: an X server that
    refuses our credentials still counts as answering, and glfw's own error then says why."""
    host, sep, number = display.rpartition(":")
    number = number.split(".")[0]
    if not sep or not number.isdigit():
        return False  # not an X display name: Xlib could not open it either
    host = host.removeprefix("unix/").removeprefix("tcp/")
    if host in ("", "unix"):
        path = os.path.join(X_SOCKET_DIR, f"X{number}")
        return _connects(socket.AF_UNIX, path, timeout) or (
            sys.platform.startswith("linux") and _connects(socket.AF_UNIX, "\0" + path, timeout)
        )
    addresses = ("127.0.0.1", "::1") if host == "localhost" else (host,)
    families = [_ip_family(a) for a in addresses]
    if None in families:  # a host name
        return True
    port = X_TCP_PORT + int(number)
    return any(_connects(f, (a, port), timeout) for f, a in zip(families, addresses, strict=True))


def _ip_family(host: str) -> int | None:
    """socket.AF_INET or AF_INET6 for an IP address, None for a host name."""
    try:
        return socket.AF_INET6 if ipaddress.ip_address(host).version == 6 else socket.AF_INET
    except ValueError:
        return None


def wayland_display_answers(name: str, timeout: float = PROBE_TIMEOUT) -> bool:
    """Whether a Wayland compositor accepts connections at `name` (WAYLAND_DISPLAY: a socket name in
    XDG_RUNTIME_DIR, or an absolute path)."""
    runtime_dir = os.environ.get("XDG_RUNTIME_DIR", "")
    if not os.path.isabs(name) and not runtime_dir:
        return False
    return _connects(socket.AF_UNIX, os.path.join(runtime_dir, name), timeout)


def choose_backend() -> str:
    """Set `MUJOCO_GL` if unset and return it; raise if it is set to something that cannot render here."""
    from onevla.errors import RenderError

    global _chosen_too_late
    value = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not value:
        x_display, wayland = os.environ.get("DISPLAY", ""), os.environ.get("WAYLAND_DISPLAY", "")
        headless = sys.platform.startswith("linux") and not (
            (x_display and x_display_answers(x_display)) or (wayland and wayland_display_answers(wayland))
        )
        # With no library at all, egl stays the choice and the renderer's error says what to install.
        usable = [b for b in HEADLESS_BACKENDS if has_library(b)] or ["egl"]
        value = usable[0] if headless else "glfw"
        if "mujoco" in sys.modules:
            _chosen_too_late = True
        else:
            os.environ["MUJOCO_GL"] = value
            stale = [f"{k}={v!r}" for k, v in (("DISPLAY", x_display), ("WAYLAND_DISPLAY", wayland)) if v]
            if headless and stale:
                warnings.warn(
                    f"{' and '.join(stale)} {'is' if len(stale) == 1 else 'are'} set, but no display server "
                    f"answers there (a connection, tried for up to {PROBE_TIMEOUT} s, failed); rendering "
                    f"offscreen with MUJOCO_GL={value} instead of glfw. Unset the stale variable, or set "
                    "MUJOCO_GL before importing onevla to choose the backend yourself.",
                    RuntimeWarning,
                    stacklevel=2,
                )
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
    """A `mujoco.Renderer` of `size` x `size` px with shadows off (on software GL the shadow maps
    are most of a frame's cost); a renderer that cannot start is a clear RenderError. The envs' and the
    viewer's renderers start here, so Triton is loaded first here (`preload_triton`), before their first GL
    context; code that makes a bare `mujoco.Renderer` in a process that may load the model calls
    `preload_triton` itself (the bench does)."""
    import mujoco

    preload_triton()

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
