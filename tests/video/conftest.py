"""Fixtures of the video peer tests; the helpers are in videolib.py (tests/video/README.md)."""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import videolib  # noqa: E402


def pytest_terminal_summary(terminalreporter):
    if videolib.MEASURED:
        terminalreporter.section("video: measured")
        for line in videolib.MEASURED:
            terminalreporter.write_line(line)


# The Python side (the PI05 venv of tests/pi05/requirements.txt + lerobot --no-deps). Missing, every
# test skips, or fails under CI like a missing binary.
PREREQUISITES = ["lerobot.datasets.lerobot_dataset", "av", "torch", "torchvision", "PIL", "pandas", "pyarrow"]


@pytest.fixture(scope="session")
def _prerequisites():
    missing = []
    for name in PREREQUISITES:
        try:
            importlib.import_module(name)
        except Exception as err:  # noqa: BLE001 -- any import failure is a missing prerequisite
            missing.append(f"{name} ({type(err).__name__}: {err})")
    return missing


@pytest.fixture(autouse=True)
def _require_python_side(_prerequisites):
    if _prerequisites:
        msg = f"missing Python prerequisites: {'; '.join(_prerequisites)} (make pi05-venv)"
        if videolib.ci():
            pytest.fail(msg + " -- CI is set, so this is an error, not a skip", pytrace=False)
        pytest.skip(msg)


@pytest.fixture(scope="session")
def quovla() -> videolib.Quovla:
    return videolib.Quovla()


@pytest.fixture(scope="session")
def lerobot_video_dataset(tmp_path_factory):
    """lerobot_video_dataset("av1" | "h264") -> the root of a dataset LeRobot wrote (built once)."""
    cache: dict[str, Path] = {}

    def get(codec: str) -> Path:
        if codec not in cache:
            vcodec = {"av1": None, "h264": "h264"}[codec]  # None: LeRobot's default, libsvtav1
            root = tmp_path_factory.mktemp(f"lerobot_{codec}") / "ds"
            cache[codec] = videolib.make_lerobot_video_dataset(root, vcodec)
        return cache[codec]

    return get
