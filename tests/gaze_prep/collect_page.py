"""A scripted participant on the `gaze-prep collect` page: the server in its own process, the page in
headless Chromium (tests/gaze_prep/chromium.py), the pointer following a known path frame by frame."""

from __future__ import annotations

import math
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tests.gaze_prep.chromium import click, mouse

FRONT = "observation.images.front"
AWAY = (0.95, 0.05)  # where the pointer rests while the clip is paused (no path point is near)
STARTUP = 600  # s for the server to start: importing lerobot takes 10 s of CPU, minutes on busy cores

Path2D = Callable[[int], tuple[float, float]]


def zigzag(length: int, phase: float = 0.0) -> Path2D:
    """A known pointer path over the picture, one point per frame."""

    def at(frame: int) -> tuple[float, float]:
        return 0.15 + 0.7 * frame / (length - 1), 0.5 + 0.3 * math.sin(1.3 * frame + phase)

    return at


class Server:
    """`gaze-prep collect` in a subprocess; `url` once it listens."""

    def __init__(self, dataset: Path, out: Path, port: int = 0, episodes: str = "0,2", cameras: str = FRONT):
        args = ["collect", str(dataset), "--out", str(out), "--port", str(port)]
        args += ["--episodes", episodes, "--cameras", cameras]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gaze_prep.cli", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, "HF_HUB_OFFLINE": "1"},
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        self.url = self.wait_for("open http", STARTUP).split()[1]
        self.port = int(self.url.rstrip("/").rsplit(":", 1)[1])

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)

    def wait_for(self, prefix: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.5)
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    break
                continue
            self.output.append(line)
            if line.startswith(prefix):
                return line
        self.proc.kill()
        raise AssertionError(f"gaze-prep collect never printed {prefix!r}:\n{''.join(self.output)}")

    def stop(self, sig: int) -> int:
        """Send `sig` and wait for the exit status (uvicorn drains, then lerobot and torch unload: long
        on busy cores)."""
        self.proc.send_signal(sig)
        return self.proc.wait(STARTUP)


def state(driver: Any) -> dict[str, Any]:
    return driver.execute_script(
        "const g = window.gazeCollect, v = document.getElementById('video');"
        "return {status: g.status, frame: g.frame, finished: g.finished, paused: v.paused,"
        " item: g.item && g.item.id, error: g.error, saved: g.saved};"
    )


def wait_until(driver: Any, test: Callable[[dict[str, Any]], bool], what: str, timeout: float = 30) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        now = state(driver)
        if test(now):
            return now
        time.sleep(0.02)
    raise AssertionError(f"the page never got to {what}: {state(driver)}")


def press(driver: Any, key: str) -> None:
    from selenium.webdriver.common.action_chains import ActionChains

    ActionChains(driver).send_keys(key).perform()


def sign_in(driver: Any, url: str, name: str) -> dict[str, Any]:
    from selenium.webdriver.common.by import By

    driver.get(url)
    wait_until(driver, lambda s: s["status"] == "name", "the name form")
    driver.find_element(By.ID, "participant").send_keys(name)
    driver.find_element(By.ID, "begin").click()
    return wait_until(driver, lambda s: s["status"] in ("instruction", "finished"), "the first clip")


def play_clip(
    driver: Any,
    path: Path2D,
    length: int,
    *,
    retry: bool = False,
    pause_at: int | None = None,
    when: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """From the instruction screen: watch the clip, pointing at `path(frame)` on every frame, until the
    page leaves it (saved, or an error). `pause_at`: pause there, point away, seek back 1 s, play on."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    driver.find_element(By.ID, "retry" if retry else "watch").click()
    wait_until(driver, lambda s: s["status"] == "watching" and s["frame"] == 0, "the clip's first frame")
    left, top, width, height = driver.execute_script(
        "const r = document.getElementById('video').getBoundingClientRect();"
        "return [r.left, r.top, r.width, r.height];"
    )

    def point(p: tuple[float, float]) -> tuple[float, float]:
        return left + p[0] * width, top + p[1] * height

    click(driver, *point(path(0)))  # the click that starts the clip, on the path's first point
    paused = False
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        now = state(driver)
        if now["finished"] or now["status"] != "watching" or now["error"]:
            break
        frame = now["frame"]
        if pause_at is not None and not paused and frame >= pause_at:
            paused = True
            press(driver, Keys.SPACE)
            wait_until(driver, lambda s: s["paused"], "a pause")
            mouse(driver, "mouseMoved", *point(AWAY))  # no frame is presented: nothing is recorded
            time.sleep(0.4)
            press(driver, Keys.ARROW_LEFT)  # back 1 s (10 frames, clamped to the clip's start)
            shown = wait_until(driver, lambda s: s["frame"] < pause_at - 4, "the seek back")["frame"]
            mouse(driver, "mouseMoved", *point(path(shown)))
            press(driver, Keys.SPACE)
            continue
        if when is not None:
            when(frame)
        # the next frame to be presented finds the pointer on its point of the path
        mouse(driver, "mouseMoved", *point(path(min(frame + 1, length - 1))))
    return wait_until(driver, lambda s: s["status"] != "saving", "the end of the clip")
