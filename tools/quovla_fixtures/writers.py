"""Log writers with one interface: MCAP (mcap library), ROS2 bag and ROS1 bag (rosbags).

All of them stream: messages go to disk chunk by chunk (MCAP, ROS1) or row by
row (sqlite3); nothing holds the whole log.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from .msgs import Msgs

LIBRARY = "quovla tools/gen_fixtures.py"


def qos(*, reliable: bool = True, transient_local: bool = False, depth: int = 10) -> Qos:
    zero = QosTime(sec=0, nsec=0)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        deadline=zero,
        lifespan=zero,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=zero,
        avoid_ros_namespace_conventions=False,
    )


def remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


class LogWriter:
    """Base: topics are added first, then messages in log-time order."""

    format = "?"
    ros_version = 2

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.msgs = Msgs(self.ros_version)
        self.counts: dict[str, int] = {}
        self.first: dict[str, int] = {}
        self.last: dict[str, int] = {}
        self.types: dict[str, str] = {}

    def add_topic(self, topic: str, msgtype: str, *, latched: bool = False, sensor: bool = False) -> None:
        raise NotImplementedError

    def _write(self, topic: str, log_ns: int, data: bytes, publish_ns: int, seq: int) -> None:
        raise NotImplementedError

    def write(self, topic: str, log_ns: int, msg, publish_ns: int | None = None) -> None:
        data = self.msgs.serialize(msg, self.types[topic])
        n = self.counts.get(topic, 0)
        self._write(topic, int(log_ns), data, int(log_ns if publish_ns is None else publish_ns), n)
        self.counts[topic] = n + 1
        self.first.setdefault(topic, int(log_ns))
        self.last[topic] = int(log_ns)

    def close(self) -> None:
        raise NotImplementedError

    def size(self) -> int:
        if self.path.is_dir():
            return sum(p.stat().st_size for p in self.path.rglob("*") if p.is_file())
        return self.path.stat().st_size


class McapLog(LogWriter):
    """Plain MCAP, ros2 profile, ros2msg schemas, cdr messages, chunked."""

    format = "mcap"
    ros_version = 2

    def __init__(self, path: Path, *, compression: str = "zstd", chunk_size: int = 256 * 1024) -> None:
        super().__init__(path)
        remove(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.path.open("wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = McapWriter(self._f, chunk_size=chunk_size, compression=comp)
        self._w.start(profile="ros2", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def add_topic(self, topic, msgtype, *, latched=False, sensor=False):
        if msgtype not in self._schemas:
            text, _ = self.msgs.msgdef(msgtype)
            self._schemas[msgtype] = self._w.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
        self._channels[topic] = self._w.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[msgtype], metadata={}
        )
        self.types[topic] = msgtype

    def _write(self, topic, log_ns, data, publish_ns, seq):
        self._w.add_message(
            channel_id=self._channels[topic], log_time=log_ns, data=data, publish_time=publish_ns, sequence=seq
        )

    def close(self):
        self._w.finish()
        self._f.close()


class Ros2Log(LogWriter):
    """ROS2 bag folder (metadata.yaml version 9) with sqlite3 or mcap storage."""

    ros_version = 2

    def __init__(self, path: Path, *, storage: str = "sqlite3") -> None:
        super().__init__(path)
        remove(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
        self.format = "ros2-sqlite3" if storage == "sqlite3" else "ros2-mcap"
        self._w = Ros2Writer(self.path, version=9, storage_plugin=plugin)
        self._w.open()
        self._conns = {}

    def add_topic(self, topic, msgtype, *, latched=False, sensor=False):
        text, digest = self.msgs.msgdef(msgtype)
        profile = qos(reliable=not sensor, transient_local=latched, depth=1 if latched else 10)
        self._conns[topic] = self._w.add_connection(
            topic, msgtype, msgdef=text, rihs01=digest, offered_qos_profiles=[profile]
        )
        self.types[topic] = msgtype

    def _write(self, topic, log_ns, data, publish_ns, seq):
        self._w.write(self._conns[topic], log_ns, data)

    def close(self):
        self._w.close()


class Ros1Log(LogWriter):
    """ROS1 bag v2.0, chunked, compression none / bz2 / lz4."""

    format = "ros1"
    ros_version = 1

    def __init__(self, path: Path, *, compression: str = "lz4", chunk_threshold: int = 256 * 1024) -> None:
        super().__init__(path)
        remove(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._w = Ros1Writer(self.path)
        if compression != "none":
            self._w.set_compression(
                {"bz2": Ros1Writer.CompressionFormat.BZ2, "lz4": Ros1Writer.CompressionFormat.LZ4}[compression]
            )
        self._w.chunk_threshold = chunk_threshold
        self._w.open()
        self._conns = {}

    def add_topic(self, topic, msgtype, *, latched=False, sensor=False):
        text, digest = self.msgs.msgdef(msgtype)
        callerid = {"/task": "/task_console", "/arm/command": "/teleop_master"}.get(topic)
        if callerid is None:
            callerid = "/camera_driver" if topic.startswith("/camera") else "/arm_driver"
        self._conns[topic] = self._w.add_connection(
            topic, msgtype, msgdef=text, md5sum=digest, callerid=callerid, latching=1 if latched else None
        )
        self.types[topic] = msgtype

    def _write(self, topic, log_ns, data, publish_ns, seq):
        self._w.write(self._conns[topic], log_ns, data)

    def close(self):
        self._w.close()


def open_log(fmt: str, path: Path, **opts) -> LogWriter:
    if fmt == "mcap":
        return McapLog(path, **opts)
    if fmt == "ros2-sqlite3":
        return Ros2Log(path, storage="sqlite3")
    if fmt == "ros2-mcap":
        return Ros2Log(path, storage="mcap")
    if fmt == "ros1":
        return Ros1Log(path, **opts)
    raise ValueError(fmt)
