"""Skip gate for the tests that render MuJoCo scenes offscreen: say which library is missing.

Without libEGL or libOSMesa MuJoCo fails deep inside robosuite with an unrelated-looking error; a test
that cannot render here should say why and how to fix it instead.
"""

from __future__ import annotations

import ctypes.util

import pytest

HOW = "install libegl1 libegl-mesa0 libgl1-mesa-dri (or libosmesa6); `make system-deps` does this as root"


def missing_gl() -> str | None:
    """Why offscreen rendering cannot work here, or None when an EGL or OSMesa library is present."""
    if ctypes.util.find_library("EGL") or ctypes.util.find_library("OSMesa"):
        return None
    return f"no libEGL or libOSMesa for offscreen MuJoCo rendering: {HOW}"


needs_gl = pytest.mark.skipif(missing_gl() is not None, reason=missing_gl() or "")


def require_gl() -> None:
    """In a fixture: skip the tests that use it when rendering cannot work."""
    why = missing_gl()
    if why:
        pytest.skip(why)
