"""The simulated robot cell: which MetaWorld tasks, how an episode is seeded, the control rate
and the two fixed cameras both the recorder and the evaluator see."""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

# Headless rendering on the CPU (Mesa's llvmpipe through EGL) unless the caller chose otherwise.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

warnings.filterwarnings("ignore", module="gymnasium")
# MetaWorld's experts warn about their own gains at import; the environment clips actions anyway.
warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
from metaworld.env_dict import ALL_V3_ENVIRONMENTS  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402

# The prompt each task is logged and evaluated with.
TASKS: dict[str, str] = {
    "reach-v3": "reach the red goal",
    "push-v3": "push the puck to the green goal",
    "button-press-topdown-v3": "press the button from the top",
}

# The policy acts every ACTION_REPEAT physics steps (MetaWorld steps at 80 Hz, so 20 Hz), as a
# robot's control loop runs slower than its simulator; each command is held in between.
ACTION_REPEAT = 4
IMAGE_SIDE = 64


@dataclass(frozen=True)
class Camera:
    """A fixed free camera (MuJoCo's lookat/distance/azimuth/elevation)."""

    name: str
    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float


# Facing the robot across the table, and from its left: two views so the goal's height shows.
CAMERAS = (
    Camera("scene", (0.0, 0.75, 0.1), 0.8, -90.0, -40.0),
    Camera("side", (0.0, 0.75, 0.12), 0.8, 0.0, -25.0),
)


class Cell:
    """One MetaWorld task with its scripted expert and the cameras, seeded per episode."""

    def __init__(self, task: str, *, image_side: int = IMAGE_SIDE) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
        self.task = task
        self.prompt = TASKS[task]
        env = ALL_V3_ENVIRONMENTS[task]()
        # The expert reads the goal from the full observation; the logged state never has it.
        env._partially_observable = False
        del env.sawyer_observation_space
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        self.env = env
        self.expert = ENV_POLICY_MAP[task]()
        self.max_env_steps = int(env.max_path_length)
        self.max_control_steps = self.max_env_steps // ACTION_REPEAT
        self.control_dt = float(env.dt) * ACTION_REPEAT
        self._renderer = mujoco.Renderer(env.model, image_side, image_side)
        self._cams = []
        for c in CAMERAS:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            cam.lookat[:] = c.lookat
            cam.distance = c.distance
            cam.azimuth = c.azimuth
            cam.elevation = c.elevation
            self._cams.append((c.name, cam))
        self.obs: np.ndarray | None = None
        self.env_steps = 0

    def reset(self, seed: int) -> None:
        """Object and goal positions drawn from the task's ranges by `seed`."""
        self.env.seed(int(seed))
        self.obs, _ = self.env.reset()
        self.env_steps = 0

    def state(self) -> np.ndarray:
        """Proprioception only: end-effector xyz and gripper opening (no object, no goal)."""
        assert self.obs is not None
        return np.asarray(self.obs[:4], dtype=np.float64)

    def images(self) -> dict[str, np.ndarray]:
        """Each camera as an upright HWC uint8 RGB image."""
        out = {}
        r = self._renderer
        for name, cam in self._cams:
            r.update_scene(self.env.data, camera=cam)
            # Shadows and reflections cost 4x the render time on llvmpipe and add nothing at 64 px.
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            out[name] = r.render().copy()
        return out

    def expert_action(self) -> np.ndarray:
        assert self.obs is not None
        return np.clip(np.asarray(self.expert.get_action(self.obs), dtype=np.float64), -1.0, 1.0)

    def act(self, action: np.ndarray) -> bool:
        """Holds `action` for one control step; True once MetaWorld reports success."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:4], -1.0, 1.0)
        success = False
        for _ in range(ACTION_REPEAT):
            self.obs, _, _, _, info = self.env.step(a)
            self.env_steps += 1
            success = success or bool(info["success"] > 0.5)
            if self.env_steps >= self.max_env_steps:
                break
        return success

    def out_of_time(self) -> bool:
        return self.env_steps >= self.max_env_steps

    def close(self) -> None:
        self._renderer.close()
        self.env.close()
