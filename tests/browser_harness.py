"""Drives the real app in Debian's headless Chromium through Playwright (tests and bench/e2e).

Starts ``python -m app`` on a free port as a subprocess, opens the page, waits for the scene,
and offers the operator's gestures in screen pixels, computed from the endoscope view that the
browser starts in.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
VIEWPORT = {"width": 1280, "height": 800}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running_app(log_path: Path, *, timeout: float = 120.0):
    """Starts ``python -m app`` on a free port; yields (url, process); stops it after."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "--port", str(port), "--session-log", str(log_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = []
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                raise RuntimeError("the app exited early:\n" + "".join(lines))
            lines.append(line)
            if "Supervisor ready" in line:
                break
        else:
            raise TimeoutError("the app did not start:\n" + "".join(lines))
        yield f"http://127.0.0.1:{port}", proc
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def open_page(browser, url: str):
    """A new page on ``url`` with the scene loaded and viser's software-WebGL notice closed."""
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(url)
    page.wait_for_selector("canvas[data-engine]", timeout=60_000)
    # The canvas fades in once the scene is ready.
    page.wait_for_function(
        "() => { const c = document.querySelector('canvas[data-engine]');"
        " return c && (c.style.opacity === '' || c.style.opacity === '1'); }",
        timeout=60_000,
    )
    page.get_by_text("Status:").first.wait_for(timeout=60_000)
    page.wait_for_timeout(500)
    close_webgl_notice(page)
    page.wait_for_timeout(500)
    return page


def close_webgl_notice(page) -> None:
    """Closes viser's "Software WebGL" notice: it covers the canvas's top-left corner."""
    notice = page.locator(".mantine-Notification-root", has_text="Software WebGL")
    for i in range(notice.count()):
        with contextlib.suppress(Exception):
            notice.nth(i).locator("button").first.click(timeout=2000)


def screenshot(page, path: Path) -> None:
    close_webgl_notice(page)
    page.screenshot(path=str(path))


def canvas_box(page) -> dict:
    return page.locator("canvas[data-engine]").first.bounding_box()


def endoscope_pixel(page, point_cam: np.ndarray, vfov: float) -> tuple[float, float]:
    """Page pixel of a camera-frame point (3,) in the browser's initial (endoscope) view."""
    box = canvas_box(page)
    f = 0.5 / math.tan(vfov / 2)
    aspect = box["width"] / box["height"]
    u = 0.5 + point_cam[0] / point_cam[2] * f / aspect
    v = 0.5 + point_cam[1] / point_cam[2] * f
    return box["x"] + u * box["width"], box["y"] + v * box["height"]


def shift_drag(page, center: tuple[float, float], half: float = 14.0) -> None:
    """A shift + drag box of 2*half pixels around ``center`` (page pixels)."""
    x, y = center
    page.keyboard.down("Shift")
    page.mouse.move(x - half, y - half)
    page.mouse.down()
    page.mouse.move(x, y, steps=4)
    page.mouse.move(x + half, y + half, steps=4)
    page.mouse.up()
    page.keyboard.up("Shift")


def read_log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def wait_for_event(path: Path, event: str, after: int = 0, timeout: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        events = read_log(path)[after:]
        for e in events:
            if e["event"] == event:
                return e
        time.sleep(0.05)
    raise TimeoutError(f"no {event!r} event in {path} within {timeout} s")


def status_text(page) -> str:
    return page.locator("p", has_text="Status:").first.inner_text()
