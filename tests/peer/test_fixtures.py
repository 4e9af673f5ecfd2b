"""quovla against the committed fixtures (tools/gen_fixtures.py), peer: rosbags AnyReader.

* inspect of every fixture log: counts, first/last log times, types, encodings;
* a full `cat` of one fixture per format, value by value;
* the fixtures are what the generator writes now (byte for byte), and they have
  the properties fixtures/README.md promises.
"""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

import peerlib
from conftest import REPO

FIXTURES = REPO / "fixtures"
FULL_CAT = ["mcap/episode_001.mcap", "ros2/episode_000", "ros1/episode_001.bag"]


def fixture_logs() -> list[tuple[str, str]]:
    """(path relative to fixtures/, format) of every committed log."""
    logs = [(f"mcap/{p.name}", "mcap") for p in sorted((FIXTURES / "mcap").glob("*.mcap"))]
    logs += [(f"ros2/{p.parent.name}", "ros2-sqlite3") for p in sorted((FIXTURES / "ros2").glob("*/metadata.yaml"))]
    logs += [(f"ros1/{p.name}", "ros1") for p in sorted((FIXTURES / "ros1").glob("*.bag"))]
    return logs


LOGS = fixture_logs()


def test_fixtures_present():
    assert len(LOGS) >= 12, (
        f"expected the committed fixtures under {FIXTURES}; regenerate: .venv/bin/python tools/gen_fixtures.py "
        "--out fixtures"
    )


@pytest.mark.parametrize(("rel", "fmt"), LOGS, ids=[r for r, _ in LOGS])
def test_fixture_inspect(rel, fmt, quovla):
    path = FIXTURES / rel
    exp = peerlib.expected_inspect_anyreader(path, fmt)
    given = [path]
    if fmt == "ros2-sqlite3":
        given.append(path / f"{path.name}.db3")
    for g in given:
        j = quovla.inspect(g)
        errs = peerlib.check_inspect(j, exp, [g, path], {fmt}, hz_rel=0.05)
        assert not errs, f"quovla inspect {g} --json:\n" + "\n".join(errs)


@pytest.mark.parametrize("rel", FULL_CAT)
def test_fixture_cat(rel, quovla):
    path = FIXTURES / rel
    ros_version = 1 if rel.endswith(".bag") else 2
    view = peerlib.read_anyreader(path, ros_version)
    expected = peerlib.expected_lines(view)
    assert len(expected) > 300
    lines = quovla.cat(path)
    errs = peerlib.compare_cat(view, lines, expected)
    assert not errs, f"quovla cat {path} --json vs rosbags:\n" + "\n".join(errs)


def _load_generator():
    spec = importlib.util.spec_from_file_location("gen_fixtures", REPO / "tools" / "gen_fixtures.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _digests(root: Path) -> dict[str, str]:
    out = {}
    for sub in ("mcap", "ros2", "ros1"):
        for p in sorted((root / sub).rglob("*")):
            if p.is_file():
                out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_fixtures_match_generator(tmp_path):
    """Committed fixtures == what `tools/gen_fixtures.py --out fixtures` writes (pinned library versions)."""
    gen = _load_generator()
    gen.write_fixtures(tmp_path, seed=7)
    want, have = _digests(tmp_path), _digests(FIXTURES)
    stale = sorted(k for k in want if have.get(k) != want[k])
    extra = sorted(k for k in have if k not in want)
    assert not stale and not extra, (
        f"fixtures differ from the generator's output (stale: {stale}, not generated: {extra}); regenerate with "
        "`.venv/bin/python tools/gen_fixtures.py --out fixtures` (and check tests/requirements.txt versions)"
    )


def test_fixture_properties():
    """What fixtures/README.md says: topics, image sizes, the one recording that reorders joint names."""
    arm = ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper"]
    tasks = set()
    for rel, fmt in LOGS:
        path = FIXTURES / rel
        with AnyReader([path]) as r:
            topics = {c.topic: c.msgtype for c in r.connections}
            assert topics == {
                "/task": "std_msgs/msg/String",
                "/camera/image_raw": "sensor_msgs/msg/Image",
                "/camera/wrist/compressed": "sensor_msgs/msg/CompressedImage",
                "/joint_states": "sensor_msgs/msg/JointState",
                "/arm/command": "quovla_msgs/msg/ArmCommand",
            }, rel
            reordered = 0
            first = None
            for c, t, raw in r.messages():
                if first is None:
                    first = c.topic
                if c.topic == "/joint_states":
                    m = r.deserialize(raw, c.msgtype)
                    assert sorted(m.name) == sorted(arm)
                    assert len(m.position) == len(m.velocity) == len(m.effort) == 7
                    reordered += list(m.name) != arm
                elif c.topic == "/camera/image_raw" and reordered == 0:
                    m = r.deserialize(raw, c.msgtype)
                    assert (m.width, m.height, m.encoding, m.step) == (80, 60, "rgb8", 240)
                    assert np.asarray(m.data).size == 80 * 60 * 3
                elif c.topic == "/task":
                    tasks.add(r.deserialize(raw, c.msgtype).data)
                elif c.topic == "/arm/command":
                    m = r.deserialize(raw, c.msgtype)
                    assert len(m.joint_targets) == 6 and m.mode in ("hold", "teleop")
            assert first == "/task", f"{rel}: the task prompt is not the first message"
            if rel == "mcap/episode_001.mcap":
                assert reordered > 10, "mcap/episode_001.mcap should reorder joint names for a while"
            else:
                assert reordered == 0, f"{rel} reorders joint names"
            if fmt == "ros1":
                task_conn = next(c for c in r.connections if c.topic == "/task")
                assert task_conn.ext.latching == 1, f"{rel}: /task should be latched"
    assert len(tasks) == 5, tasks
