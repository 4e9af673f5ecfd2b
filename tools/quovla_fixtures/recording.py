"""Topics, their timing, and the stream of messages of a recording in log-time order."""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from .msgs import ARMCOMMAND, FLAG_ENGAGED, FLAG_GRIPPER_CLOSED
from .scene import JOINT_NAMES, Renderer, Segment, View, encode_jpeg
from .writers import LogWriter

# the order one driver uses for a while in the recording that reorders names
REORDERED_NAMES = ["gripper", "joint_2", "joint_1", "joint_3", "joint_5", "joint_4", "joint_6"]
REORDER_PERM = np.array([JOINT_NAMES.index(n) for n in REORDERED_NAMES])

MSGTYPES = {
    "image": "sensor_msgs/msg/Image",
    "wrist_image": "sensor_msgs/msg/Image",
    "wrist_jpeg": "sensor_msgs/msg/CompressedImage",
    "jpeg": "sensor_msgs/msg/CompressedImage",
    "joints": "sensor_msgs/msg/JointState",
    "command": ARMCOMMAND,
    "task": "std_msgs/msg/String",
}
FRAME_IDS = {
    "image": "camera_color_optical_frame",
    "jpeg": "camera_color_optical_frame",
    "wrist_image": "wrist_camera_optical_frame",
    "wrist_jpeg": "wrist_camera_optical_frame",
}
MAIN_HALF = (0.7, 0.525)  # world window of the scene camera (m), 4:3
WRIST_HALF_H = 0.18  # m


@dataclass
class TopicSpec:
    name: str
    kind: str  # image | jpeg | wrist_image | wrist_jpeg | joints | command | task
    rate: float  # Hz; for task: repeat rate, 0 = once per segment (at its start)
    latency: tuple[float, float] = (0.0, 0.0)  # s, log time - header stamp
    jitter: float = 0.0  # s, jitter of the header stamp around its grid
    size: tuple[int, int] = (0, 0)  # (width, height) for images
    noise: float = 0.0  # std of camera sensor noise in grey levels (0 = clean images)

    @property
    def msgtype(self) -> str:
        return MSGTYPES[self.kind]

    @property
    def latched(self) -> bool:
        return self.kind == "task"

    @property
    def sensor(self) -> bool:
        return self.kind in ("image", "jpeg", "wrist_image", "wrist_jpeg")


class Recording:
    """Segments back to back, sampled by topic, streamed in log-time order."""

    def __init__(
        self,
        topics: list[TopicSpec],
        segments: list[Segment],
        origin_ns: int,
        seed: int,
        reorder: tuple[float, float] | None = None,
    ) -> None:
        self.topics = topics
        self.segments = segments
        self.origin_ns = origin_ns
        self.seed = seed
        self.reorder = reorder  # (start, end) seconds relative to the origin
        self.renderers: dict[int, Renderer] = {}
        for ti, spec in enumerate(topics):
            if spec.kind in ("image", "jpeg"):
                self.renderers[ti] = Renderer(View(spec.size[0], spec.size[1], *MAIN_HALF))
            elif spec.kind in ("wrist_image", "wrist_jpeg"):
                w, h = spec.size
                self.renderers[ti] = Renderer(View(w, h, WRIST_HALF_H * w / h, WRIST_HALF_H))
        self._data: dict[tuple[int, int], dict] = {}
        # camera noise: a pool of precomputed fields, cycled, so noisy images stay cheap
        self.noise: dict[int, np.ndarray] = {}
        for ti, spec in enumerate(topics):
            if spec.noise > 0 and spec.size[0]:
                rng = np.random.default_rng([seed, 99, ti])
                w, h = spec.size
                self.noise[ti] = np.round(rng.normal(0.0, spec.noise, (8, h, w, 3))).astype(np.int16)

    def ns(self, t: np.ndarray) -> np.ndarray:
        return self.origin_ns + np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)

    # -- sampling -------------------------------------------------------------
    def _sample(self, si: int, ti: int) -> dict:
        seg, spec = self.segments[si], self.topics[ti]
        rng = np.random.default_rng([self.seed, si, ti, 7])
        if spec.kind == "task":
            if spec.rate > 0:
                t = seg.t0 + np.arange(0.0, seg.duration - 1e-9, 1.0 / spec.rate)
            else:
                t = np.array([seg.t0])
            log = t.copy()
        else:
            period = 1.0 / spec.rate
            phase = rng.uniform(0.2, 1.0) * period  # first sample after the segment start
            n = int(math.floor((seg.duration - phase) / period - 1e-9)) + 1
            t = seg.t0 + phase + np.arange(n) * period
            if spec.jitter:
                t = t + rng.uniform(-spec.jitter, spec.jitter, n)
            log = t + rng.uniform(spec.latency[0], spec.latency[1], n)
        d = {"t": t, "stamp_ns": self.ns(t), "log_ns": self.ns(log)}
        if spec.kind == "joints":
            d["pos"], d["vel"], d["eff"] = seg.joint_states(t, key=ti)
        elif spec.kind == "command":
            d["arm"] = seg.cmd_arm(t)
            d["grip"] = seg.cmd_grip(t)
            d["engaged"] = seg.engaged(t)
        return d

    def _message(self, w: LogWriter, si: int, ti: int, k: int):
        seg, spec, d = self.segments[si], self.topics[ti], self._data[(si, ti)]
        m = w.msgs
        stamp = int(d["stamp_ns"][k])
        if spec.kind == "task":
            return m.string(seg.task)
        if spec.kind == "joints":
            t = d["t"][k]
            if self.reorder and self.reorder[0] <= t < self.reorder[1]:
                idx = REORDER_PERM
            else:
                idx = slice(None)
            names = np.array(JOINT_NAMES)[idx].tolist()
            return m.joint_state(spec.name, stamp, names, d["pos"][k][idx], d["vel"][k][idx], d["eff"][k][idx])
        if spec.kind == "command":
            grip = float(d["grip"][k])
            engaged = bool(d["engaged"][k])
            flags = (FLAG_ENGAGED if engaged else 0) | (FLAG_GRIPPER_CLOSED if grip < 0.5 else 0)
            return m.arm_command(spec.name, stamp, d["arm"][k], grip, "teleop" if engaged else "hold", flags)
        pos7 = seg.state_pos(d["t"][k : k + 1])[0]
        r = self.renderers[ti]
        if spec.kind in ("image", "jpeg"):
            rgb = r.render(seg, pos7)
        else:
            rgb = r.render(seg, pos7, r.wrist_center(pos7))
        if ti in self.noise:
            pool = self.noise[ti]
            rgb = np.clip(rgb + pool[(si * 7919 + k) % len(pool)], 0, 255).astype(np.uint8)
        if spec.kind in ("image", "wrist_image"):
            return m.image(spec.name, stamp, FRAME_IDS[spec.kind], rgb)
        return m.compressed(spec.name, stamp, FRAME_IDS[spec.kind], encode_jpeg(rgb))

    # -- writing ----------------------------------------------------------------
    def write(self, w: LogWriter) -> None:
        for spec in self.topics:
            w.add_topic(spec.name, spec.msgtype, latched=spec.latched, sensor=spec.sensor)
        heap: list[tuple[int, int, int, int]] = []
        remaining: dict[int, int] = {}
        for si, seg in enumerate(self.segments):
            total = 0
            for ti in range(len(self.topics)):
                d = self._sample(si, ti)
                self._data[(si, ti)] = d
                total += len(d["log_ns"])
                for k, log in enumerate(d["log_ns"].tolist()):
                    heapq.heappush(heap, (log, ti, si, k))
            remaining[si] = total
            # everything of later segments is logged at or after their start
            horizon = (
                int(self.ns(self.segments[si + 1].t0)) if si + 1 < len(self.segments) else None
            )
            while heap and (horizon is None or heap[0][0] < horizon):
                log, ti, sj, k = heapq.heappop(heap)
                msg = self._message(w, sj, ti, k)
                d = self._data[(sj, ti)]
                pub = log if self.topics[ti].kind == "task" else int(d["stamp_ns"][k])
                w.write(self.topics[ti].name, log, msg, publish_ns=pub)
                remaining[sj] -= 1
                if remaining[sj] == 0:
                    for tj in range(len(self.topics)):
                        self._data.pop((sj, tj), None)
