"""Benchmark: latency from mouse-up to the exit markers drawn, in a real headless Chromium.

Starts ``python -m app`` on a free port, opens it in Debian's Chromium through Playwright, and
shift-drags boxes at different spots. In the page, a pointerup listener stamps the release and
a MutationObserver stamps the first animation frame after the panel's status shows the new exit
map (the server sends the markers before that status, on the same websocket). Prints the median
and p95 over the trials, beside the server's own planning time.
Needs a source checkout (it reuses tests/browser_harness.py) and ``pip install .[test]``.
Run: ``python -m app bench e2e`` or ``python bench/e2e.py``.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PROBE = """
() => {
  const status = () => {
    const p = [...document.querySelectorAll('p')].find(e => e.innerText.includes('Status:'));
    return p ? p.innerText : '';
  };
  window.__lat = {up: null, done: null, prev: null};
  document.addEventListener('pointerup', () => {
    window.__lat = {up: performance.now(), done: null, prev: status()};
  }, true);
  new MutationObserver(() => {
    const l = window.__lat, t = status();
    if (l.up !== null && l.done === null && t.includes('exits viable') && t !== l.prev) {
      l.done = -1;
      requestAnimationFrame(() => { l.done = performance.now(); });
    }
  }).observe(document.body, {subtree: true, childList: true, characterData: true});
}
"""


def trial_run(browser, url: str, log: Path, trials: int) -> tuple[np.ndarray, np.ndarray]:
    """Latencies (ms) of ``trials`` shift-drags on a fresh page, and the server's planning ms."""
    from tests import browser_harness as bh

    latencies, plan_ms = [], []
    page = bh.open_page(browser, url)
    page.evaluate(PROBE)
    box = bh.canvas_box(page)
    rng = np.random.default_rng(0)
    for _ in range(trials):
        x = box["x"] + box["width"] * rng.uniform(0.35, 0.6)
        y = box["y"] + box["height"] * rng.uniform(0.35, 0.65)
        n_before = len(bh.read_log(log))
        bh.shift_drag(page, (x, y), half=12)
        page.wait_for_function(
            "() => window.__lat.done !== null && window.__lat.done > 0", timeout=20_000
        )
        latencies.append(page.evaluate("() => window.__lat.done - window.__lat.up"))
        plan_ms.append(bh.wait_for_event(log, "exit_map", after=n_before)["ms"])
        page.wait_for_timeout(150)
    page.close()
    return np.array(latencies), np.array(plan_ms)


def main(trials: int = 20) -> None:
    try:
        from playwright.sync_api import sync_playwright

        from tests import browser_harness as bh
    except ImportError as exc:
        print(f"bench/e2e.py needs the test extras and a source checkout: {exc}")
        return
    if not Path(bh.CHROMIUM).exists():
        print(f"bench/e2e.py needs Chromium at {bh.CHROMIUM} (Debian's chromium package)")
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "session.jsonl"
        with bh.running_app(log) as (url, _proc), sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=bh.CHROMIUM, args=bh.CHROMIUM_ARGS)
            # viser's fixedDpr URL setting renders at half resolution: a quarter of the pixels.
            for name, page_url in (
                ("full resolution", url),
                ("half resolution (fixedDpr=0.5)", url + "/?fixedDpr=0.5"),
            ):
                lat, ms = trial_run(browser, page_url, log, trials)
                rows.append((name, lat, ms))
            browser.close()
    vw, vh = bh.VIEWPORT["width"], bh.VIEWPORT["height"]
    print(
        f"End-to-end latency, mouse-up to exit markers drawn: {trials} shift-drags each, "
        f"headless Chromium with software WebGL (SwiftShader), {vw}x{vh}"
    )
    print(f"{'page':<34}{'median ms':>10}{'p95 ms':>10}{'server plan median ms':>23}")
    for name, lat, ms in rows:
        print(
            f"{name:<34}{np.median(lat):>10.0f}{np.percentile(lat, 95):>10.0f}"
            f"{np.median(ms):>23.1f}"
        )
    print("target: <= 250 ms median")


if __name__ == "__main__":
    main()
