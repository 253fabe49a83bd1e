"""An exported episode page draws the scene in a real headless Chromium (software WebGL), offline, and the
picture changes with the animation time (the page's `#t=SECONDS` pauses it there)."""

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from onevla.tools.view import ViewConfig, view_main

CHROMIUM = "/usr/bin/chromium"
pytestmark = pytest.mark.browser

# DESIGN.md 4: WebGL in headless Chromium needs --no-sandbox and --enable-unsafe-swiftshader; the rest keeps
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
    "--window-size=640,480",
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
