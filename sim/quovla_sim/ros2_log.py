"""One episode as a ROS 2 MCAP log, written the way a robot logger would (mcap-ros2-support,
CDR messages, `ros2msg` schemas with their dependencies), to a temporary name that is renamed
only once the file is complete: a crash or a kill leaves no half-written log behind."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from mcap_ros2.writer import Writer

SEP = "=" * 80 + "\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"

MSGDEFS = {
    "sensor_msgs/msg/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data\n" + SEP + HEADER + SEP + TIME
    ),
    "geometry_msgs/msg/PointStamped": (
        "std_msgs/Header header\ngeometry_msgs/Point point\n"
        + SEP + HEADER + SEP + TIME + SEP
        + "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    ),
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n" + SEP + HEADER + SEP + TIME
    ),
    "std_msgs/msg/Float32MultiArray": (
        "std_msgs/MultiArrayLayout layout\nfloat32[] data\n" + SEP
        + "MSG: std_msgs/MultiArrayLayout\nstd_msgs/MultiArrayDimension[] dim\nuint32 data_offset\n"
        + SEP + "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride\n"
    ),
    "std_msgs/msg/String": "string data\n",
}

# Topic → message type; the names a Sawyer cell's logger might publish.
TOPICS = {
    "/task": "std_msgs/msg/String",
    "/camera/scene/image_raw": "sensor_msgs/msg/Image",
    "/camera/side/image_raw": "sensor_msgs/msg/Image",
    "/robot/ee_position": "geometry_msgs/msg/PointStamped",
    "/robot/gripper/joint_states": "sensor_msgs/msg/JointState",
    "/robot/command": "std_msgs/msg/Float32MultiArray",
}
ACTION_LABELS = ["dx", "dy", "dz", "grip"]


def stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


class EpisodeLog:
    """Streams one episode into `<path>.part`; `commit()` finishes and renames it to `path`."""

    def __init__(self, path: Path, metadata: dict[str, str]) -> None:
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = self.part.open("wb")
        self._w = Writer(self._f)
        self._schemas = {t: self._w.register_msgdef(t, MSGDEFS[t]) for t in set(TOPICS.values())}
        self._seq: dict[str, int] = {}
        self._w.add_metadata("episode", {k: str(v) for k, v in metadata.items()})
        self.frames = 0

    def _put(self, topic: str, msg: dict, ns: int) -> None:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.write_message(topic, self._schemas[TOPICS[topic]], msg, log_time=ns, publish_time=ns, sequence=seq)

    def task(self, prompt: str, ns: int) -> None:
        self._put("/task", {"data": prompt}, ns)

    def frame(self, ns: int, images: dict[str, np.ndarray], state: np.ndarray, action: np.ndarray) -> None:
        """One control tick: every camera, the state it acted on and the command it sent."""
        header = {"stamp": stamp(ns), "frame_id": ""}
        for name, rgb in images.items():
            h, w, _ = rgb.shape
            self._put(
                f"/camera/{name}/image_raw",
                {
                    "header": {"stamp": stamp(ns), "frame_id": f"{name}_camera"},
                    "height": h,
                    "width": w,
                    "encoding": "rgb8",
                    "is_bigendian": 0,
                    "step": w * 3,
                    "data": np.ascontiguousarray(rgb, dtype=np.uint8).tobytes(),
                },
                ns,
            )
        x, y, z, grip = (float(v) for v in state[:4])
        self._put("/robot/ee_position", {"header": {**header, "frame_id": "base"}, "point": {"x": x, "y": y, "z": z}}, ns)
        self._put(
            "/robot/gripper/joint_states",
            {"header": header, "name": ["gripper"], "position": [grip], "velocity": [], "effort": []},
            ns,
        )
        dims = [{"label": "action", "size": len(ACTION_LABELS), "stride": len(ACTION_LABELS)}]
        self._put(
            "/robot/command",
            {"layout": {"dim": dims, "data_offset": 0}, "data": [float(v) for v in action[:4]]},
            ns,
        )
        self.frames += 1

    def commit(self) -> None:
        self._w.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self.part, self.path)

    def discard(self) -> None:
        if not self._f.closed:
            self._f.close()
        self.part.unlink(missing_ok=True)
