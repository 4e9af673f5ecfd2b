"""The synthetic teleoperation scene: a planar arm above a table with three blocks.

World frame: metres, x to the right, y away from the robot base (the base sits
at the origin); cameras look straight down. The arm has six joints and a
parallel gripper:

* joint_1..joint_3 are the planar shoulder, elbow and wrist; their forward
  kinematics put the gripper where the images show it;
* joint_4..joint_6 are wrist joints the top-down cameras cannot see; their
  goal is a fixed function of the goal position, so still learnable;
* gripper is the finger opening in metres (0 .. GRIP_MAX); the command uses
  0 (closed) .. 1 (open).

A segment (one episode, or one task in a long benchmark log) has a task prompt,
block positions, a start configuration and a goal configuration. The
teleoperation command follows a minimum-jerk path from start to goal after a
reaction delay, plus a small hand tremor; the measured state follows the
command with a lag (and a little sensor noise). Everything is a function of
time, so any topic can be sampled at any rate, vectorized with numpy.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image as PILImage

JOINT_NAMES = ["joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6", "gripper"]
LINKS = (0.35, 0.30, 0.10)
GRIP_MAX = 0.04  # m, finger opening at command 1.0

BLOCK_COLORS = {
    "red": (200, 40, 40),
    "green": (40, 160, 70),
    "blue": (40, 70, 200),
}
BLOCK_SIZE = 0.07  # m (square side)
# Where each block may lie: (radius range in m, angle range in degrees from the x axis). The
# sectors do not overlap (at least 0.2 m between two blocks), so a block's colour tells a
# policy trained on a handful of episodes roughly where it is, and its image the rest: with
# blocks anywhere, twenty episodes cannot teach a small model the map from pixels to joint
# targets (DESIGN §11, "the fixture task").
BLOCK_SECTORS = {
    "red": ((0.40, 0.54), (128.0, 148.0)),
    "blue": ((0.40, 0.54), (80.0, 100.0)),
    "green": ((0.40, 0.54), (32.0, 52.0)),
}

TASKS = [
    "move to the red block",
    "move to the blue block",
    "move to the green block",
    "open the gripper",
    "close the gripper",
]

ARM_LAG = 0.08  # s, state follows the command this much later
GRIP_LAG = 0.12
EFFORT_GAIN = np.array([40.0, 40.0, 25.0, 8.0, 6.0, 4.0])
GRAVITY = np.array([0.0, 3.0, 1.5, 0.3, 0.1, 0.05])


def min_jerk(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def fk_points(q: np.ndarray) -> np.ndarray:
    """Planar FK of joints 1..3. q: (..., >=3) -> (..., 4, 2): base, elbow, wrist, tip."""
    q = np.asarray(q, dtype=np.float64)
    th1 = math.pi / 2 + q[..., 0]
    th2 = th1 + q[..., 1]
    th3 = th2 + q[..., 2]
    pts = np.zeros(q.shape[:-1] + (4, 2))
    for i, (th, ln) in enumerate(((th1, LINKS[0]), (th2, LINKS[1]), (th3, LINKS[2]))):
        pts[..., i + 1, 0] = pts[..., i, 0] + ln * np.cos(th)
        pts[..., i + 1, 1] = pts[..., i, 1] + ln * np.sin(th)
    return pts


def ik(target: tuple[float, float]) -> np.ndarray:
    """Joints 1..3 that put the tip on target, the last link pointing radially out."""
    bx, by = target
    phi = math.atan2(by, bx)
    wx, wy = bx - LINKS[2] * math.cos(phi), by - LINKS[2] * math.sin(phi)
    l1, l2 = LINKS[0], LINKS[1]
    d2 = wx * wx + wy * wy
    c2 = max(-1.0, min(1.0, (d2 - l1 * l1 - l2 * l2) / (2 * l1 * l2)))
    q2 = math.acos(c2)  # one elbow branch throughout, so paths are smooth
    th1 = math.atan2(wy, wx) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    q1 = th1 - math.pi / 2
    q3 = phi - (th1 + q2)
    q3 = (q3 + math.pi) % (2 * math.pi) - math.pi
    return np.array([q1, q2, q3])


def hidden_goal(target: tuple[float, float]) -> np.ndarray:
    """Goal of the wrist joints 4..6 the cameras do not see: a function of the goal."""
    bx, by = target
    return np.array([1.2 * bx, -1.0 * (by - 0.45), 0.5 * math.atan2(by, bx) - 0.8])


def sample_point(rng: np.random.Generator, r: tuple[float, float], ang_deg: tuple[float, float]):
    rr = rng.uniform(*r)
    a = math.radians(rng.uniform(*ang_deg))
    return (rr * math.cos(a), rr * math.sin(a))


@dataclass
class Tremor:
    """Small smooth hand tremor on the command, a function of absolute time."""

    amp: np.ndarray  # (2, 6)
    freq: np.ndarray  # (2, 6) Hz
    phase: np.ndarray  # (2, 6)

    @classmethod
    def make(cls, rng: np.random.Generator) -> Tremor:
        return cls(
            amp=rng.uniform(0.002, 0.006, size=(2, 6)),
            freq=rng.uniform(0.3, 1.5, size=(2, 6)),
            phase=rng.uniform(0, 2 * math.pi, size=(2, 6)),
        )

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)[:, None, None]
        return np.sum(self.amp * np.sin(2 * math.pi * self.freq * t + self.phase), axis=1)


@dataclass
class Segment:
    """One task: times in seconds relative to the recording origin."""

    index: int
    t0: float
    duration: float
    task: str
    blocks: dict[str, tuple[float, float]]
    q0: np.ndarray  # (6,) start command
    qg: np.ndarray  # (6,) goal command
    g0: float  # start gripper command 0..1
    gg: float  # goal gripper command
    td: float  # arm motion start (absolute s)
    tm: float  # arm motion duration
    tgd: float  # gripper motion start
    tgm: float  # gripper motion duration
    tremor: Tremor
    noise_seed: int

    @property
    def t1(self) -> float:
        return self.t0 + self.duration

    # -- the command and the state, vectorized over times --------------------
    def cmd_arm(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        s = min_jerk((t - self.td) / self.tm)[:, None]
        return self.q0 + (self.qg - self.q0) * s + self.tremor(t)

    def cmd_grip(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        return self.g0 + (self.gg - self.g0) * min_jerk((t - self.tgd) / self.tgm)

    def engaged(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        arm = (t >= self.td) & (t <= self.td + self.tm)
        grip = (t >= self.tgd) & (t <= self.tgd + self.tgm) & (self.g0 != self.gg)
        return arm | grip

    def state_pos(self, t: np.ndarray) -> np.ndarray:
        """(n, 7) joint positions without sensor noise (gripper in metres)."""
        t = np.asarray(t, dtype=np.float64)
        out = np.empty((t.shape[0], 7))
        out[:, :6] = self.cmd_arm(t - ARM_LAG)
        out[:, 6] = GRIP_MAX * self.cmd_grip(t - GRIP_LAG)
        return out

    def joint_states(self, t: np.ndarray, key: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (with noise), velocities, efforts at times t, each (n, 7)."""
        t = np.asarray(t, dtype=np.float64)
        h = 1e-3
        pos = self.state_pos(t)
        vel = (self.state_pos(t + h) - self.state_pos(t - h)) / (2 * h)
        rng = np.random.default_rng([self.noise_seed, key])
        noise = rng.normal(0.0, 2e-4, size=pos.shape)
        noise[:, 6] *= 0.05
        pos = pos + noise
        eff = np.empty_like(pos)
        err = self.cmd_arm(t) - pos[:, :6]
        th1 = math.pi / 2 + pos[:, 0]
        th2 = th1 + pos[:, 1]
        grav = GRAVITY * np.stack(
            [np.zeros_like(th1), np.cos(th1), np.cos(th2), np.ones_like(th1), np.ones_like(th1), np.ones_like(th1)],
            axis=1,
        )
        eff[:, :6] = EFFORT_GAIN * err + grav - 0.5 * vel[:, :6]
        grip_err = GRIP_MAX * self.cmd_grip(t) - pos[:, 6]
        squeeze = np.where(self.cmd_grip(t) < 0.05, -8.0, 0.0)
        eff[:, 6] = 200.0 * grip_err + squeeze
        return pos, vel, eff


def plan_segment(
    rng: np.random.Generator,
    index: int,
    t0: float,
    duration: float,
    task: str,
    tremor: Tremor,
    q_start: np.ndarray | None = None,
    g_start: float | None = None,
) -> Segment:
    """Random blocks and start, the goal the task asks for, the motion timing."""
    # Each block somewhere in its own sector of the table (BLOCK_SECTORS): the prompt tells a
    # policy roughly where to go, the images exactly where.
    blocks = {color: sample_point(rng, *BLOCK_SECTORS[color]) for color in BLOCK_COLORS}
    if q_start is None:
        start = sample_point(rng, (0.30, 0.50), (60.0, 120.0))
        q0 = np.concatenate([ik(start), hidden_goal(start) + rng.normal(0, 0.05, 3)])
    else:
        q0 = np.array(q_start, dtype=np.float64)
    td = t0 + rng.uniform(0.25, 0.6)
    tm = rng.uniform(1.4, 2.2)
    tgd = t0 + rng.uniform(0.3, 0.8)
    tgm = rng.uniform(0.5, 0.8)
    if task.startswith("move to the "):
        color = task.split()[3]
        goal = blocks[color]
        qg = np.concatenate([ik(goal), hidden_goal(goal)])
        g0 = 1.0 if g_start is None else g_start
        gg = 1.0
        tgd = td
    elif task == "open the gripper":
        qg = q0.copy()
        g0 = 0.0 if g_start is None or g_start > 0.5 else g_start
        gg = 1.0
        td = tgd
    elif task == "close the gripper":
        qg = q0.copy()
        g0 = 1.0 if g_start is None or g_start < 0.5 else g_start
        gg = 0.0
        td = tgd
    else:
        raise ValueError(f"unknown task {task!r}")
    return Segment(
        index=index,
        t0=t0,
        duration=duration,
        task=task,
        blocks=blocks,
        q0=q0,
        qg=qg,
        g0=float(g0),
        gg=float(gg),
        td=td,
        tm=tm,
        tgd=tgd,
        tgm=tgm,
        tremor=tremor,
        noise_seed=int(rng.integers(0, 2**31)),
    )


# ---------------------------------------------------------------------------
# rendering


@dataclass
class View:
    """A top-down camera: a world window mapped onto a width x height image."""

    width: int
    height: int
    half_w: float  # m
    half_h: float  # m

    def scale(self) -> tuple[float, float]:
        return self.width / (2 * self.half_w), self.height / (2 * self.half_h)


TABLE = np.array([214, 208, 196], dtype=np.uint8)
GRID = np.array([200, 194, 182], dtype=np.uint8)
LINK_COLOR = np.array([70, 70, 82], dtype=np.uint8)
JOINT_COLOR = np.array([25, 25, 30], dtype=np.uint8)
FINGER_COLOR = np.array([240, 196, 40], dtype=np.uint8)


class Renderer:
    """Draws the scene into uint8 RGB arrays, with numpy only."""

    def __init__(self, view: View) -> None:
        self.view = view
        self._static_key = None
        self._static: np.ndarray | None = None

    def _pixel_world(self, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
        v = self.view
        sx, sy = v.scale()
        xs = cx - v.half_w + (np.arange(v.width) + 0.5) / sx
        ys = cy + v.half_h - (np.arange(v.height) + 0.5) / sy
        return xs, ys

    def _background(self, cx: float, cy: float, blocks: dict) -> np.ndarray:
        v = self.view
        sx, sy = v.scale()
        img = np.empty((v.height, v.width, 3), dtype=np.uint8)
        img[:] = TABLE
        # grid lines every 0.2 m: a pixel is on a line when its extent crosses one
        x0 = cx - v.half_w + np.arange(v.width) / sx
        y0 = cy + v.half_h - np.arange(v.height) / sy
        gx = np.floor(x0 * 5) != np.floor((x0 + 1 / sx) * 5)
        gy = np.floor(y0 * 5) != np.floor((y0 - 1 / sy) * 5)
        img[:, gx] = GRID
        img[gy, :] = GRID
        for color, (bx, by) in blocks.items():
            c0 = int(round((bx - BLOCK_SIZE / 2 - (cx - v.half_w)) * sx))
            c1 = int(round((bx + BLOCK_SIZE / 2 - (cx - v.half_w)) * sx))
            r0 = int(round(((cy + v.half_h) - (by + BLOCK_SIZE / 2)) * sy))
            r1 = int(round(((cy + v.half_h) - (by - BLOCK_SIZE / 2)) * sy))
            c0, c1 = max(c0, 0), min(max(c1, c0 + 1), v.width)
            r0, r1 = max(r0, 0), min(max(r1, r0 + 1), v.height)
            if c0 < c1 and r0 < r1:
                img[r0:r1, c0:c1] = BLOCK_COLORS[color]
        return img

    def _capsule(self, img, cx, cy, p, q, radius, color) -> None:
        """Fill the pixels within radius (m) of segment p-q."""
        v = self.view
        sx, sy = v.scale()
        r = max(radius, 0.5 / min(sx, sy))
        lo_x, hi_x = min(p[0], q[0]) - r, max(p[0], q[0]) + r
        lo_y, hi_y = min(p[1], q[1]) - r, max(p[1], q[1]) + r
        c0 = max(int(math.floor((lo_x - (cx - v.half_w)) * sx)), 0)
        c1 = min(int(math.ceil((hi_x - (cx - v.half_w)) * sx)) + 1, v.width)
        r0 = max(int(math.floor(((cy + v.half_h) - hi_y) * sy)), 0)
        r1 = min(int(math.ceil(((cy + v.half_h) - lo_y) * sy)) + 1, v.height)
        if c0 >= c1 or r0 >= r1:
            return
        xs = cx - v.half_w + (np.arange(c0, c1) + 0.5) / sx
        ys = cy + v.half_h - (np.arange(r0, r1) + 0.5) / sy
        dx, dy = q[0] - p[0], q[1] - p[1]
        ll = dx * dx + dy * dy
        px = xs[None, :] - p[0]
        py = ys[:, None] - p[1]
        if ll > 0:
            u = np.clip((px * dx + py * dy) / ll, 0.0, 1.0)
        else:
            u = np.zeros((ys.size, xs.size))
        ex = px - u * dx
        ey = py - u * dy
        mask = ex * ex + ey * ey <= r * r
        img[r0:r1, c0:c1][mask] = color

    def render(self, seg: Segment, pos7: np.ndarray, center: tuple[float, float] | None = None) -> np.ndarray:
        """Image of the scene with the arm at joint positions pos7 (7,)."""
        pts = fk_points(pos7[:3])
        if center is None:
            cx, cy = 0.0, self.view.half_h - 0.1
            key = (seg.t0, tuple(seg.blocks.items()), cx, cy)
            if self._static_key != key:
                self._static = self._background(cx, cy, seg.blocks)
                self._static_key = key
            img = self._static.copy()
        else:
            cx, cy = center
            img = self._background(cx, cy, seg.blocks)
        self._capsule(img, cx, cy, (0.0, 0.0), (0.0, 0.0), 0.045, JOINT_COLOR)
        for i in range(3):
            self._capsule(img, cx, cy, pts[i], pts[i + 1], 0.014, LINK_COLOR)
        for i in (1, 2):
            self._capsule(img, cx, cy, pts[i], pts[i], 0.02, JOINT_COLOR)
        tip, wrist = pts[3], pts[2]
        d = tip - wrist
        d = d / (np.linalg.norm(d) + 1e-12)
        n = np.array([-d[1], d[0]])
        half_open = 0.012 + 0.5 * 0.07 * (pos7[6] / GRIP_MAX)
        for sgn in (-1.0, 1.0):
            base = tip + sgn * n * half_open
            self._capsule(img, cx, cy, base - d * 0.01, base + d * 0.02, 0.008, FINGER_COLOR)
        return img

    def wrist_center(self, pos7: np.ndarray) -> tuple[float, float]:
        pts = fk_points(pos7[:3])
        tip, wrist = pts[3], pts[2]
        d = tip - wrist
        d = d / (np.linalg.norm(d) + 1e-12)
        c = tip + 0.05 * d
        return float(c[0]), float(c[1])


def encode_jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    buf = io.BytesIO()
    PILImage.fromarray(rgb, "RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
