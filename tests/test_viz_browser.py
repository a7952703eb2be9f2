"""The Rerun web viewer draws a recording: served headless, screenshotted in Chromium (tools/screenshot_viewer.py).

Skipped, with a message, where Chromium is missing; `.ci/run` installs it.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cdec_sumo.cli import main
from cdec_sumo.viz.layout import BORDER_COLOR, STATE_COLORS

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "screenshot_viewer.py"


def _tool():
    spec = importlib.util.spec_from_file_location("screenshot_viewer", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def near(img: np.ndarray, color, tol: int) -> np.ndarray:
    return np.abs(img - np.asarray(color, int)).max(-1) <= tol


def test_web_viewer_shows_zone_borders_and_vehicles(tmp_path):
    if _tool().find_chromium() is None:
        pytest.skip("Chromium not found: install Debian's `chromium` (apt-get install chromium) to run the "
                    "browser test of the Rerun web viewer")
    pytest.importorskip("libsumo")
    Image = pytest.importorskip("PIL.Image")
    rrd, png = tmp_path / "val.rrd", tmp_path / "shot.png"
    assert main(["validate", str(ROOT / "scenarios" / "grid3"), "--episodes", "2", "--out", str(tmp_path / "val"),
                 "--rerun", str(rrd)]) == 0
    run = subprocess.run([sys.executable, str(TOOL), str(rrd), str(png), "--width", "1600", "--height", "1000"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    h = img.shape[0]
    maps = img[int(0.06 * h) : int(0.5 * h)]  # the blueprint puts both map views in the top half
    colors, counts = np.unique(maps.reshape(-1, 3), axis=0, return_counts=True)
    background = colors[counts.argmax()]
    drawn = ~near(maps, background, 12)
    assert len(colors) > 300, "the map views look blank"
    assert drawn.mean() > 0.15, f"only {drawn.mean():.1%} of the map area differs from the background"
    assert (near(maps, BORDER_COLOR, 8) & drawn).sum() > 500, "no zone borders in the map views"
    vehicles = sum((near(maps, c, 40) & drawn).sum() for c in STATE_COLORS)
    assert vehicles > 50, "no vehicles in the SUMO map view"
