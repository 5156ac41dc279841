"""`gaze_common.hub.stay_offline` as a specification: the hub is offline unless the user said otherwise."""

from __future__ import annotations

import os

from gaze_common.hub import stay_offline


def test_the_hub_is_made_offline_when_nothing_is_set(monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    stay_offline()
    assert os.environ["HF_HUB_OFFLINE"] == "1"


def test_a_users_own_setting_is_kept(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    stay_offline()
    assert os.environ["HF_HUB_OFFLINE"] == "0"
