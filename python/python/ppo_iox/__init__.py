"""MuJoCo task files and Gymnasium's v5 MuJoCo tasks as Gymnasium environments, stepped in Rust.

    import ppo_iox
    env = ppo_iox.make("Hopper")                          # a built-in, Gymnasium's Hopper-v5
    env = ppo_iox.make("my_robot.toml", ctrl_cost=0.1)    # a task file, with its parameters
    envs = ppo_iox.make_vec("Humanoid", num_envs=64)      # stepped in Rust threads

The built-ins equal Gymnasium's v5 tasks bit for bit; their keyword arguments are Gymnasium's.
Also registered with Gymnasium once imported (``gymnasium.make("ppo_iox:ppo_iox/Hopper-v5")``
imports it): ``gymnasium.make("ppo_iox/Hopper-v5")``,
``gymnasium.make("ppo_iox/TaskFile-v0", task="my_robot.toml")`` and
``gymnasium.make_vec("ppo_iox/Hopper-v5", num_envs=8, vectorization_mode="vector_entry_point")``.

Seeds: ``reset(seed=s)`` restarts the task's reset generator (PCG64, not NumPy's) at ``s``, so
the same seed gives the same episodes, on any machine; environment ``k`` of a vector env seeded
``s`` is seeded ``s + k``. A first reset without a seed draws one from ``np_random``, as
Gymnasium's own environments start from fresh entropy.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any, Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _core

__all__ = ["TaskEnv", "TaskVectorEnv", "make", "make_vec", "builtins", "register_envs"]

_ASSETS = pathlib.Path(__file__).parent / "assets"


def _assets() -> Optional[str]:
    """Gymnasium's model files: $PPO_ASSETS_DIR, else the wheel's copy, else the build tree's."""
    if os.environ.get("PPO_ASSETS_DIR"):
        return os.environ["PPO_ASSETS_DIR"]
    return str(_ASSETS) if _ASSETS.is_dir() else None


def builtins() -> list[str]:
    """The built-in tasks' Gymnasium ids."""
    return list(_core.builtins())


def _spaces(d: dict) -> tuple[spaces.Box, spaces.Box]:
    obs = spaces.Box(-np.inf, np.inf, (d["obs_dim"],), np.float64)
    low = np.asarray(d["action_low"], np.float32)
    high = np.asarray(d["action_high"], np.float32)
    return obs, spaces.Box(low, high, dtype=np.float32)


class TaskEnv(gym.Env):
    """One environment of a task: a built-in's name, a task file's path, or a task file's text.

    Keyword arguments are the task's parameters (Gymnasium's keyword arguments for a built-in);
    ``render_mode="rgb_array"`` (``width``, ``height``) makes ``render()`` return frames.
    ``info["reward_terms"]`` holds each step's reward terms by name. ``reset(options={"qpos":
    …, "qvel": …})`` starts the episode in that state instead of the task's reset.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        task: str,
        render_mode: Optional[str] = None,
        max_episode_steps: Optional[int] = None,
        width: int = 480,
        height: int = 480,
        **params: Any,
    ):
        if render_mode not in (None, "rgb_array"):
            raise gym.error.Error(
                f"render_mode={render_mode!r}: ppo_iox renders 'rgb_array' frames only"
            )
        self._core = _core.Core(task, params, _assets(), 0, max_episode_steps)
        self.task = self._core.describe()
        self.observation_space, self.action_space = _spaces(self.task)
        fps = int(round(1.0 / self.task["dt"]))
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": fps}
        self.render_mode = render_mode
        self._size = (width, height)
        self._renderer = None
        self._seeded = False

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if seed is None and not self._seeded:
            seed = int(self.np_random.integers(2**63))
        self._seeded |= seed is not None
        if options and ("qpos" in options or "qvel" in options):
            state = [list(options.get(k, [])) for k in ("qpos", "qvel")]
            return self._core.reset(seed, *state), {}
        return self._core.reset(seed), {}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        obs, reward, terminated, truncated, terms = self._core.step(action)
        return obs, reward, terminated, truncated, {"reward_terms": terms}

    def set_state(self, qpos, qvel) -> np.ndarray:
        """Puts the simulation in (qpos, qvel) as a reset leaves it; the observation there."""
        return self._core.set_state(list(qpos), list(qvel))

    def render(self):
        """The current state as an RGB image, (height, width, 3) uint8, from the task's
        Gymnasium camera (MuJoCo's offscreen renderer through EGL; a clear error where EGL is
        missing). With ``render_mode=None`` it returns None, as Gymnasium's environments do."""
        if self.render_mode is None:
            gym.logger.warn("render() without render_mode='rgb_array' returns None")
            return None
        if self._renderer is None:
            self._renderer = _core.Renderer(*self._size)
        return self._renderer.render(self._core)

    def close(self):
        self._renderer = None


class TaskVectorEnv(VectorEnv):
    """``num_envs`` environments of a task stepped in Rust threads with the GIL released, into
    arrays made once; Gymnasium's next-step autoreset. ``copy=False`` returns the observation
    buffer itself (overwritten by the next step) instead of a copy.
    """

    def __init__(
        self,
        task: str,
        num_envs: int,
        max_episode_steps: Optional[int] = None,
        threads: Optional[int] = None,
        copy: bool = True,
        render_mode: Optional[str] = None,
        **params: Any,
    ):
        if render_mode is not None:
            raise gym.error.Error(f"render_mode={render_mode!r}: this build does not render")
        self._core = _core.VecCore(
            task, num_envs, params, _assets(), 0, max_episode_steps, threads
        )
        self.task = self._core.describe()
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(self.task)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = {
            "autoreset_mode": AutoresetMode.NEXT_STEP,
            "render_fps": int(round(1.0 / self.task["dt"])),
        }
        self.render_mode = None
        self._copy = copy
        n, terms = num_envs, len(self.task["reward_terms"])
        self._obs = np.zeros((n, self.task["obs_dim"]), np.float64)
        self._rewards = np.zeros(n, np.float64)
        self._terminated = np.zeros(n, np.bool_)
        self._truncated = np.zeros(n, np.bool_)
        self._terms = np.zeros((n, terms), np.float64)
        self._actions = np.zeros((n, self.task["act_dim"]), np.float64)
        self._all = np.ones(n, np.bool_)
        self._seeded = False

    def reset(self, *, seed=None, options=None):
        if isinstance(seed, (list, tuple)):
            if list(seed) != [seed[0] + k for k in range(self.num_envs)]:
                raise ValueError("seeds for the environments must be s, s + 1, …, s + num_envs - 1")
            seed = seed[0]
        super().reset(seed=seed)
        if seed is None and not self._seeded:
            seed = int(self.np_random.integers(2**63 - self.num_envs))
        self._seeded |= seed is not None
        self._core.reset(self._obs, seed)
        return self._out(self._obs), {}

    def step(self, actions):
        np.copyto(self._actions, np.asarray(actions).reshape(self._actions.shape))
        self._core.step(
            self._actions, self._obs, self._rewards, self._terminated, self._truncated, self._terms
        )
        terms = {name: self._terms[:, i].copy() for i, name in enumerate(self.task["reward_terms"])}
        info = {"reward_terms": terms, "_reward_terms": self._all}
        return (
            self._out(self._obs),
            self._rewards.copy(),
            self._terminated.copy(),
            self._truncated.copy(),
            info,
        )

    def _out(self, a: np.ndarray) -> np.ndarray:
        return a.copy() if self._copy else a


def make(task: str, **kwargs: Any) -> TaskEnv:
    """A :class:`TaskEnv`: ``task`` a built-in (``"Hopper"``, ``"Hopper-v5"``), a task file's path
    or a task file's text; keyword arguments the task's parameters, ``max_episode_steps``."""
    return TaskEnv(task, **kwargs)


def make_vec(task: str, num_envs: int = 1, **kwargs: Any) -> TaskVectorEnv:
    """A :class:`TaskVectorEnv` of ``num_envs`` environments (``threads=`` Rust threads, by
    default one per core)."""
    return TaskVectorEnv(task, num_envs, **kwargs)


def register_envs() -> None:
    """Registers ``ppo_iox/<Task>-v5`` for every built-in and ``ppo_iox/TaskFile-v0`` (with
    ``task=``) with Gymnasium; importing the package does it."""
    for gym_id in _core.builtins():
        name = f"ppo_iox/{gym_id}"
        if name not in gym.registry:
            gym.register(
                id=name,
                entry_point="ppo_iox:TaskEnv",
                vector_entry_point="ppo_iox:TaskVectorEnv",
                kwargs={"task": gym_id},
            )
    if "ppo_iox/TaskFile-v0" not in gym.registry:
        gym.register(
            id="ppo_iox/TaskFile-v0",
            entry_point="ppo_iox:TaskEnv",
            vector_entry_point="ppo_iox:TaskVectorEnv",
        )


register_envs()
