"""Debian's Chromium, headless, driven by selenium through the system chromedriver (no driver or browser
download: both come from `make system-deps`). Used by the collect browser test and the README's
screenshots (docs/screenshots.py)."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
FLAGS = (
    "--headless",
    "--no-sandbox",  # the sandbox cannot start as root, which is how these machines and CI run
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--mute-audio",
)


def require_chromium() -> None:
    """Skip, saying why, where the browser, its driver or selenium is missing."""
    pytest.importorskip("selenium", reason="selenium is not installed (the collect extra; make install)")
    for path, package in ((CHROMIUM, "chromium"), (CHROMEDRIVER, "chromium-driver")):
        if not path.is_file():
            pytest.skip(f"{path} is missing: apt-get install {package} (make system-deps does, as root)")


@contextmanager
def chromium(width: int = 1000, height: int = 800) -> Iterator[Any]:
    """A fresh headless Chromium (its own profile folder, removed after) as a selenium driver."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="gaze-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (*FLAGS, f"--window-size={width},{height}", f"--user-data-dir={profile}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def mouse(driver: Any, kind: str, x: float, y: float) -> None:
    """A real pointer event at viewport pixel (x, y) through the DevTools protocol (mouseMoved,
    mousePressed, mouseReleased), as a person's mouse sends it."""
    event: dict[str, Any] = {"type": kind, "x": x, "y": y}
    if kind != "mouseMoved":
        event |= {"button": "left", "clickCount": 1}
    driver.execute_cdp_cmd("Input.dispatchMouseEvent", event)


def click(driver: Any, x: float, y: float) -> None:
    mouse(driver, "mouseMoved", x, y)
    mouse(driver, "mousePressed", x, y)
    mouse(driver, "mouseReleased", x, y)
