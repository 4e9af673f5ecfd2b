"""quovla against logs that Python rosbags / mcap wrote (DESIGN.md §2 contract).

Each variant is one log with five topics (a custom message with every field
kind, JointState, Image, PoseStamped, String), a few messages each, written
topic by topic so the file order is not the log-time order:

    ros1-none, ros1-bz2, ros1-lz4   rosbags ROS1 bag v2.0, 2 KiB chunks (several per file, overlapping
                                    time ranges, connection records in later chunks), definitions
                                    with relative type names (Header, Inner) like real ROS1 bags
    ros2-sqlite3, ros2-mcap         rosbags ROS2 bag folder, metadata.yaml v9
    ros2-sqlite3-v8                 the same with metadata.yaml v8 (QoS profiles as a YAML string)
    ros2-sqlite3-zstd-message       per-message zstd (compression_mode: message)
    ros2-sqlite3-zstd-file          the whole .db3 zstd-compressed (.db3.zstd, compression_mode: file)
    ros2-mcap-zstd                  mcap storage with zstd chunks
    mcap-ros2                       mcap + mcap-ros2-support, zstd 1 KiB chunks
    mcap-ros1                       mcap + mcap-ros1-support (genpy), lz4 1 KiB chunks
"""

from __future__ import annotations

import pytest

import peerlib

_CACHE: dict[str, tuple] = {}


@pytest.fixture(params=peerlib.VARIANTS)
def peer(request, peer_dir):
    """(PeerLog, PeerView) for one variant, written once per session."""
    v = request.param
    if v not in _CACHE:
        log = peerlib.write_variant(v, peer_dir / v)
        _CACHE[v] = (log, peerlib.read_peer(log))
    return _CACHE[v]


def test_python_half(peer):
    """The peer reads back exactly what was written (no quovla involved)."""
    log, view = peer
    errs = peerlib.self_check(log, view)
    assert not errs, "\n".join(errs[:40])


def test_cat(peer, quovla):
    log, view = peer
    expected = peerlib.expected_lines(view)
    assert len(expected) == len(log.planned)
    lines = quovla.cat(log.path)
    errs = peerlib.compare_cat(view, lines, expected)
    assert not errs, f"quovla cat {log.path} --json vs {log.format} peer:\n" + "\n".join(errs)


def test_cat_topic_filter(peer, quovla):
    log, view = peer
    topics = ["/pose", "/everything"]
    expected = peerlib.expected_lines(view, topics)
    lines = quovla.cat(log.path, topics)
    errs = peerlib.compare_cat(view, lines, expected)
    assert not errs, f"quovla cat {log.path} --topic /pose --topic /everything --json:\n" + "\n".join(errs)


def test_inspect(peer, quovla):
    log, _view = peer
    exp = peerlib.expected_inspect(log)
    for given in [log.path, *log.alt_paths]:
        j = quovla.inspect(given)
        formats = {exp["format"]} | (log.alt_formats if given != log.path else set())
        errs = peerlib.check_inspect(j, exp, [given, log.path], formats)
        assert not errs, f"quovla inspect {given} --json:\n" + "\n".join(errs)


def test_nonfinite_floats_stay_valid_json(tmp_path, quovla):
    """NaN and infinities must not break the JSON (DESIGN is silent on their spelling:
    null or a string are accepted); the finite fields next to them keep their values."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg("float32 a\nfloat64 b\nfloat64[] c\nfloat64 ok\n", "peer_msgs/msg/NonFinite"))
    cls = ts.types["peer_msgs/msg/NonFinite"]
    import numpy as np

    path = tmp_path / "nonfinite"
    with Writer(path, version=9) as w:
        text, _ = ts.generate_msgdef("peer_msgs/msg/NonFinite", ros_version=2)
        conn = w.add_connection("/nf", "peer_msgs/msg/NonFinite", msgdef=text,
                                rihs01=ts.hash_rihs01("peer_msgs/msg/NonFinite"))
        msg = cls(a=float("nan"), b=float("inf"), c=np.array([float("-inf"), 1.5]), ok=2.5)
        w.write(conn, peerlib.BASE_NS, ts.serialize_cdr(msg, "peer_msgs/msg/NonFinite"))
    lines = quovla.cat(path)  # strict JSON parsing happens in conftest
    assert len(lines) == 1
    m = lines[0]["message"]
    assert set(m) == {"a", "b", "c", "ok"}
    assert m["ok"] == 2.5
    assert isinstance(m["c"], list) and len(m["c"]) == 2 and m["c"][1] == 1.5
    for v in (m["a"], m["b"], m["c"][0]):
        assert v is None or isinstance(v, str), f"non-finite float printed as {v!r}"
