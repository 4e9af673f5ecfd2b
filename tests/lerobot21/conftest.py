"""Fixtures of tests/lerobot21: quovla's LeRobot v2.1 output loaded by LeRobot 0.3.3 (README.md)."""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
PREREQUISITES = ["lerobot.datasets.lerobot_dataset", "jsonlines", "datasets", "av", "torch", "pyarrow"]


def ci() -> bool:
    return os.environ.get("CI", "").lower() not in ("", "0", "false")


def require(cond: bool, msg: str):
    """A missing prerequisite skips locally and fails under CI."""
    if not cond:
        if ci():
            pytest.fail(msg + " -- CI is set, so this is an error, not a skip", pytrace=False)
        pytest.skip(msg)


@pytest.fixture(scope="session", autouse=True)
def _prerequisites():
    missing = []
    for name in PREREQUISITES:
        try:
            importlib.import_module(name)
        except Exception as err:  # noqa: BLE001 -- any import failure is a missing prerequisite
            missing.append(f"{name} ({type(err).__name__}: {err})")
    require(not missing, f"missing Python prerequisites: {'; '.join(missing)} (make lerobot21-venv)")
    import lerobot.datasets.lerobot_dataset as ld

    require(ld.CODEBASE_VERSION == "v2.1", f"this LeRobot writes {ld.CODEBASE_VERSION}, not v2.1")


def quovla_bin() -> Path:
    exe = Path(os.environ.get("QUOVLA_BIN", REPO / "target" / "debug" / "quovla"))
    require(exe.is_file(), f"no quovla binary at {exe} (cargo build -p quovla, or set QUOVLA_BIN)")
    return exe


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(quovla_bin()), *map(str, args)], capture_output=True, text=True, timeout=900)


def video_config(tmp: Path) -> Path:
    """fixtures/convert.toml with the main camera as H.264 video."""
    text = (REPO / "fixtures" / "convert.toml").read_text()
    text = text.replace('resize = { width = 64, height = 64 }\nformat = "png"', 'resize = { width = 64, height = 64 }\nformat = "video"', 1)
    assert 'format = "video"' in text
    path = tmp / "video.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="session")
def datasets_(tmp_path_factory):
    """{"images"|"video": (v3.0 root, v2.1 root)}: the fixtures converted, then exported."""
    tmp = tmp_path_factory.mktemp("lerobot21")
    out = {}
    for name, config in [("images", REPO / "fixtures" / "convert.toml"), ("video", video_config(tmp))]:
        v30, v21 = tmp / f"{name}-v30", tmp / f"{name}-v21"
        r = run("convert", "--config", config, "--output", v30, "--quiet", REPO / "fixtures")
        assert r.returncode == 0, r.stderr
        r = run("export", v30, "--lerobot-version", "2.1", "--output", v21)
        assert r.returncode == 0, r.stderr
        out[name] = (v30, v21)
    return out


@pytest.fixture()
def copy_of(tmp_path):
    def copy(root: Path) -> Path:
        dst = tmp_path / root.name
        shutil.copytree(root, dst)
        return dst

    return copy
