"""The README's pictures, taken in headless Chromium (Debian's, through selenium; `make install`).

    python docs/screenshots.py collect demo_data/lingzu --episode 2      # -> docs/collect.png
    python docs/screenshots.py view /tmp/lingzu.rrd                      # -> docs/view.png

`collect` starts `gaze-prep collect` on a scratch output, signs in a participant, and photographs the
instruction and the clip playing with the pointer on it (headless screenshots show no cursor: a red dot
is drawn where the pointer is). `view` opens the recording in rerun's web viewer (`rerun --serve-web`,
WebGL on SwiftShader) and photographs it once the frames are in.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.gaze_prep.chromium import chromium, click, mouse  # noqa: E402

DOCS = Path(__file__).resolve().parent


def wait_line(proc: subprocess.Popen[str], pattern: str, timeout: float = 600) -> re.Match[str]:
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    for line in proc.stdout:
        print(line, end="")
        if found := re.search(pattern, line):
            return found
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise SystemExit(f"never saw {pattern!r}")


def shot(driver: object) -> np.ndarray:
    png = driver.get_screenshot_as_png()  # type: ignore[attr-defined]
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def collect(dataset: Path, episode: int) -> None:
    from selenium.webdriver.common.by import By

    out = Path(tempfile.mkdtemp(prefix="collect-shot-"))
    cmd = [sys.executable, "-m", "gaze_prep.cli", "collect", str(dataset), "--episodes", str(episode)]
    server = subprocess.Popen(
        [*cmd, "--out", str(out), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    try:
        url = wait_line(server, r"open (http://\S+)").group(1)
        with chromium(900, 760) as driver:
            driver.get(url)
            driver.find_element(By.ID, "participant").send_keys("p01")
            driver.find_element(By.ID, "begin").click()
            time.sleep(1)
            instruction = shot(driver)
            driver.find_element(By.ID, "watch").click()
            time.sleep(2)
            left, top, width, height = driver.execute_script(
                "const r = document.getElementById('video').getBoundingClientRect();"
                "return [r.left, r.top, r.width, r.height];"
            )
            x, y = left + 0.55 * width, top + 0.6 * height
            click(driver, x, y)
            for step in range(30):  # follow something for a moment, then pause on a frame
                mouse(driver, "mouseMoved", x + 2 * step, y - step)
                time.sleep(0.05)
            driver.execute_script(
                "document.getElementById('video').pause();"
                "const d = document.createElement('div');"
                "d.style.cssText = `position:fixed;left:${arguments[0] - 7}px;top:${arguments[1] - 7}px;"
                "width:14px;height:14px;border-radius:7px;background:#f33;border:2px solid #fff`;"
                "document.body.appendChild(d);",
                x + 58,
                y - 29,
            )
            time.sleep(0.5)
            watching = shot(driver)
    finally:
        server.terminate()
        server.wait(60)
    picture = np.concatenate(
        [instruction, np.full((instruction.shape[0], 12, 3), 255, np.uint8), watching], 1
    )
    cv2.imwrite(
        str(DOCS / "collect.png"), cv2.resize(picture, None, fx=0.6, fy=0.6, interpolation=cv2.INTER_AREA)
    )
    print(f"wrote {DOCS / 'collect.png'}")


def view(recording: Path, wait: float) -> None:
    """rerun's web viewer (`rerun --serve-web`) loading the recording over HTTP, as a whole file."""
    import functools
    import http.server
    import threading
    from urllib.parse import quote

    class Files(http.server.SimpleHTTPRequestHandler):
        def end_headers(self) -> None:
            self.send_header("Access-Control-Allow-Origin", "*")  # the viewer runs on another port
            super().end_headers()

        def log_message(self, *args: object) -> None:
            pass

    files = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(Files, directory=str(recording.resolve().parent))
    )
    threading.Thread(target=files.serve_forever, daemon=True).start()
    rrd = f"http://127.0.0.1:{files.server_address[1]}/{recording.name}"
    viewer = subprocess.Popen(
        [sys.executable, "-m", "rerun", "--serve-web", "--web-viewer-port", "0", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        base = wait_line(viewer, r"web-viewer at (http://[^\s,]+)", 120).group(1)
        with chromium(1400, 800) as driver:
            driver.get(f"{base}/?url={quote(rrd, safe='')}&renderer=webgl")
            time.sleep(wait)
            picture = shot(driver)
    finally:
        viewer.terminate()
        viewer.wait(60)
        files.shutdown()
    cv2.imwrite(
        str(DOCS / "view.png"), cv2.resize(picture, None, fx=0.75, fy=0.75, interpolation=cv2.INTER_AREA)
    )
    print(f"wrote {DOCS / 'view.png'}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="what", required=True)
    c = sub.add_parser("collect")
    c.add_argument("dataset", type=Path)
    c.add_argument("--episode", type=int, default=0)
    v = sub.add_parser("view")
    v.add_argument("recording", type=Path)
    v.add_argument("--wait", type=float, default=40.0, help="seconds for the web viewer to load and draw")
    args = parser.parse_args()
    if args.what == "collect":
        collect(args.dataset, args.episode)
    else:
        view(args.recording, args.wait)


if __name__ == "__main__":
    main()
