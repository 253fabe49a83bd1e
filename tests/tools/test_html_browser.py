"""An exported episode page draws the scene in a real headless Chromium (software WebGL), offline, and the
picture changes with the animation time (the page's `#t=SECONDS` pauses it there); a navigation page shows,
beside the scene, the egocentric frame of that time."""

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from onevla.sim.viewer import nav as mn
from onevla.tools.view import ViewConfig, view_main

CHROMIUM = "/usr/bin/chromium"
WIDTH, HEIGHT = 640, 480  # [px] the window
pytestmark = pytest.mark.browser

# WebGL in headless Chromium needs --no-sandbox and --enable-unsafe-swiftshader; the rest keeps
# it off the network (background updates, sync, QUIC) and out of any existing profile.
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
    # No name resolves and no proxy answers: the page must draw with the network out of reach.
    "--host-resolver-rules=MAP * ~NOTFOUND",
    "--proxy-server=127.0.0.1:9",
    f"--window-size={WIDTH},{HEIGHT}",
    "--virtual-time-budget=3000",
)


def _screenshot(page: Path, t: float, out: Path) -> np.ndarray:
    profile = out.with_suffix(".profile")
    cmd = [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", f"--screenshot={out}", f"{page.as_uri()}#t={t}"]
    result = subprocess.run(cmd, capture_output=True, timeout=60, check=False)
    assert out.is_file(), f"chromium wrote no screenshot (rc {result.returncode}): {result.stderr[-2000:]!r}"
    return np.asarray(Image.open(out).convert("RGB"), dtype=np.int16)


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} is not installed (Debian's chromium)")
def test_exported_episode_renders_and_moves_in_headless_chromium(tmp_path):
    page = tmp_path / "ep.html"
    view_main(ViewConfig(task="PutCarrotOnPlate", steps=39, html=str(page)))
    start = _screenshot(page, 0.0, tmp_path / "start.png")
    end = _screenshot(page, 7.8, tmp_path / "end.png")  # frame 39 at 5 Hz
    scene = start[20:-40]  # leave out the controls bar and the caption
    assert scene.std() > 10, "the canvas is uniform: the scene did not draw"
    changed = np.abs(start - end).max(axis=2) > 30
    assert changed.sum() > 200, "the picture at 7.8 s equals the one at 0 s: the animation did not move"
    shutil.rmtree(tmp_path / "start.profile", ignore_errors=True)
    shutil.rmtree(tmp_path / "end.profile", ignore_errors=True)


def _blocks(image: np.ndarray, n: int = 12) -> np.ndarray:
    """The image as n x n block means (what survives the browser's and PIL's different scaling)."""
    return np.asarray(Image.fromarray(image.astype(np.uint8)).resize((n, n), Image.BOX), dtype=float)


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} is not installed (Debian's chromium)")
def test_navigation_page_shows_the_egocentric_frame_of_the_animation_time(tmp_path):
    import io

    page = tmp_path / "nav.html"
    view_main(ViewConfig(task="Nav-R2R", steps=12, html=str(page), ego_size=56))
    frames = [
        np.asarray(Image.open(io.BytesIO(f)).convert("RGB")) for f in mn.decode_ego_frames(page.read_text())
    ]
    side = round(WIDTH * float(mn.EGO_PANEL_WIDTH.removesuffix("vw")) / 100)  # [px] the panel's square image
    inset = side // 10  # [px] away from the image's edges
    shots = {t: _screenshot(page, t, tmp_path / f"t{t}.png") for t in (0.0, 6.0)}  # frames 0 and 12 at 2 Hz
    for t, shot in shots.items():
        assert shot[20:-20, : WIDTH - side - 20].std() > 10, "the 3-D scene did not draw"
        shown = _blocks(shot[inset : side - inset, WIDTH - side + inset : WIDTH - inset])
        errors = []
        for frame in frames:
            scaled = np.asarray(Image.fromarray(frame).resize((side, side), Image.BILINEAR))
            errors.append(np.abs(shown - _blocks(scaled[inset:-inset, inset:-inset])).mean())
        k = round(t * 2)  # the frame of time t (the env's 2 Hz): what the panel must show, no other
        assert errors[k] < 3 and errors[k] == min(errors), f"t={t} s: frame errors {np.round(errors, 1)}"
    for t in shots:
        shutil.rmtree(tmp_path / f"t{t}.profile", ignore_errors=True)
