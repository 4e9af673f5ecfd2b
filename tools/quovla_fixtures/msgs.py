"""Type stores and message builders for the synthetic recordings.

One `Msgs` object per ROS version: it owns a rosbags typestore with the custom
`quovla_msgs/msg/ArmCommand` registered from its .msg text, and builds and
serializes the messages the recordings contain.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

REPO = Path(__file__).resolve().parents[2]
ARMCOMMAND_MSG_PATH = REPO / "fixtures" / "msg" / "quovla_msgs" / "msg" / "ArmCommand.msg"
ARMCOMMAND = "quovla_msgs/msg/ArmCommand"

# Kept in sync with fixtures/msg/quovla_msgs/msg/ArmCommand.msg (the generator
# reads that file when it exists; this copy is the fallback and the reference).
ARMCOMMAND_MSG_TEXT = """\
# Joint-space command from the quovla synthetic teleoperation master.
#
# joint_targets are always in the order joint_1 .. joint_6 (radians);
# gripper is the commanded opening, 0 = closed, 1 = fully open.
# mode is "hold" while the operator is not moving the arm, "teleop" while he is.
uint8 FLAG_ENGAGED=1         # operator is moving the arm (mode == "teleop")
uint8 FLAG_GRIPPER_CLOSED=2  # commanded gripper < 0.5

std_msgs/Header header
float64[] joint_targets
float32 gripper
string mode
uint8 flags
"""

FLAG_ENGAGED = 1
FLAG_GRIPPER_CLOSED = 2

SEP = "=" * 80 + "\n"


def armcommand_text() -> str:
    if ARMCOMMAND_MSG_PATH.exists():
        return ARMCOMMAND_MSG_PATH.read_text()
    return ARMCOMMAND_MSG_TEXT


class Msgs:
    """Message factory for one ROS version (1 or 2)."""

    def __init__(self, ros_version: int) -> None:
        self.ros_version = ros_version
        store = Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE
        self.ts = get_typestore(store)
        self.arm_text = armcommand_text()
        self.ts.register(get_types_from_msg(self.arm_text, ARMCOMMAND))
        t = self.ts.types
        self.Header = t["std_msgs/msg/Header"]
        self.Time = t["builtin_interfaces/msg/Time"]
        self.Image = t["sensor_msgs/msg/Image"]
        self.CompressedImage = t["sensor_msgs/msg/CompressedImage"]
        self.JointState = t["sensor_msgs/msg/JointState"]
        self.String = t["std_msgs/msg/String"]
        self.ArmCommand = t[ARMCOMMAND]
        self._seq: dict[str, int] = {}
        if ros_version == 1:
            self.serialize = self.ts.serialize_ros1
        else:
            self.serialize = self.ts.serialize_cdr

    # -- definitions -------------------------------------------------------
    def msgdef(self, msgtype: str) -> tuple[str, str]:
        """(definition text, digest) as the log stores it.

        ROS1: md5sum; ROS2: RIHS01 hash. For the custom type the top-level
        section is the original .msg text with its comments, as real ROS tools
        embed it; dependencies are rosbags' generated (comment-free) sections.
        """
        if self.ros_version == 1:
            text, digest = self.ts.generate_msgdef(msgtype)
        else:
            text, _ = self.ts.generate_msgdef(msgtype, ros_version=2)
            digest = self.ts.hash_rihs01(msgtype)
        if msgtype == ARMCOMMAND:
            deps = text.split(SEP, 1)
            text = self.arm_text.rstrip("\n") + "\n" + (SEP + deps[1] if len(deps) > 1 else "")
        return text, digest

    # -- builders ----------------------------------------------------------
    def header(self, topic: str, stamp_ns: int, frame_id: str):
        stamp = self.Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
        if self.ros_version == 1:
            seq = self._seq.get(topic, 0)
            self._seq[topic] = seq + 1
            return self.Header(seq=seq, stamp=stamp, frame_id=frame_id)
        return self.Header(stamp=stamp, frame_id=frame_id)

    def image(self, topic: str, stamp_ns: int, frame_id: str, rgb: np.ndarray):
        h, w, _ = rgb.shape
        return self.Image(
            header=self.header(topic, stamp_ns, frame_id),
            height=h,
            width=w,
            encoding="rgb8",
            is_bigendian=0,
            step=w * 3,
            data=np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1),
        )

    def compressed(self, topic: str, stamp_ns: int, frame_id: str, jpeg: bytes):
        return self.CompressedImage(
            header=self.header(topic, stamp_ns, frame_id),
            format="jpeg",
            data=np.frombuffer(jpeg, dtype=np.uint8),
        )

    def joint_state(self, topic, stamp_ns, names, pos, vel, eff):
        return self.JointState(
            header=self.header(topic, stamp_ns, ""),
            name=list(names),
            position=np.asarray(pos, dtype=np.float64),
            velocity=np.asarray(vel, dtype=np.float64),
            effort=np.asarray(eff, dtype=np.float64),
        )

    def arm_command(self, topic, stamp_ns, targets, gripper, mode, flags):
        return self.ArmCommand(
            header=self.header(topic, stamp_ns, "base_link"),
            joint_targets=np.asarray(targets, dtype=np.float64),
            gripper=float(np.float32(gripper)),
            mode=mode,
            flags=int(flags),
        )

    def string(self, text: str):
        return self.String(data=text)
