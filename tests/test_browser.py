"""The HMI in a real headless Chromium: load, shift-drag an entry, click an exit, see the drive.

Screenshots go to ``$ARTIFACTS_DIR/browser`` (default ``artifacts/browser``).
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests import browser_harness as bh

pytestmark = pytest.mark.browser

ARTIFACTS = Path(os.environ.get("ARTIFACTS_DIR", "artifacts")) / "browser"
VFOV = 2 * math.atan(240 / (320 / math.tan(0.35)))  # the endoscope's vertical FOV


@pytest.fixture(scope="module")
def browser():
    if not Path(bh.CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.fail(
            f"Chromium is needed at {bh.CHROMIUM}: install Debian's chromium (./test.sh does)"
        )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=bh.CHROMIUM, args=bh.CHROMIUM_ARGS)
        yield browser
        browser.close()


def test_entry_exit_drive_in_chromium(browser, tmp_path):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    log = tmp_path / "session.jsonl"
    with bh.running_app(log) as (url, _proc):
        page = bh.open_page(browser, url)
        bh.screenshot(page, ARTIFACTS / "1_loaded.png")
        assert "Ready" in bh.status_text(page)

        # Shift-drag a box at the view centre: the entry and the exit map arrive.
        box = bh.canvas_box(page)
        center = (box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        bh.shift_drag(page, center)
        entry = bh.wait_for_event(log, "entry")
        exit_map = bh.wait_for_event(log, "exit_map")
        page.get_by_text("exits viable").first.wait_for(timeout=15_000)
        page.wait_for_timeout(800)
        bh.screenshot(page, ARTIFACTS / "2_exit_map.png")
        # The entry is the tissue at the view centre: on the optical axis, ~80 mm away.
        assert abs(entry["point"][0]) < 0.002 and abs(entry["point"][1]) < 0.002
        assert 0.075 < entry["point"][2] < 0.085
        viable = [e for e in exit_map["exits"] if e["viable"]]
        assert viable, "the default scene's centre entry should have viable exits"

        # Click the best viable exit at its projected screen position.
        best = max(viable, key=lambda e: e["score"])
        x, y = bh.endoscope_pixel(page, np.array(best["point"]), VFOV)
        page.mouse.click(x, y)
        chosen = bh.wait_for_event(log, "exit", timeout=15)
        assert np.linalg.norm(np.array(chosen["point"]) - best["point"]) < 0.003
        page.wait_for_timeout(1500)
        bh.screenshot(page, ARTIFACTS / "3_driving.png")
        done = bh.wait_for_event(log, "drive_done", timeout=90)
        page.get_by_text("Drive done").first.wait_for(timeout=15_000)
        page.wait_for_timeout(800)
        bh.screenshot(page, ARTIFACTS / "4_drive_done.png")
        path = np.array(done["needle_tip_path"])
        assert np.min(np.linalg.norm(path - chosen["point"], axis=-1)) < 1e-4
        assert np.min(np.linalg.norm(path - entry["point"], axis=-1)) < 1e-4

        # A tab opened now shows the same state.
        late = bh.open_page(browser, url)
        assert "Drive done" in bh.status_text(late)
        bh.screenshot(late, ARTIFACTS / "5_late_tab.png")
        late.close()
        page.close()


def test_click_on_empty_space_notifies_in_the_browser(browser, tmp_path):
    log = tmp_path / "session.jsonl"
    with bh.running_app(log) as (url, _proc):
        page = bh.open_page(browser, url)
        # The endoscope image is 4:3 and the page 16:10: left of the cloud there is no tissue.
        box = bh.canvas_box(page)
        page.mouse.click(box["x"] + 40, box["y"] + box["height"] / 2)
        page.get_by_text("Nothing under the pointer").first.wait_for(timeout=10_000)
        bh.screenshot(page, ARTIFACTS / "6_empty_click.png")
        assert not [e for e in bh.read_log(log) if e["event"] == "entry"]
        page.close()
