"""Stable-Baselines3's VecEnv over a :class:`ppo_iox.TaskVectorEnv`: SB3 2.x takes Gymnasium
single environments but not Gymnasium's vector envs, so this thin adapter gives it the Rust-
stepped ones, with SB3's conventions (same-step autoreset, ``terminal_observation`` and
``TimeLimit.truncated`` in each ended environment's info).

    from stable_baselines3 import PPO
    from ppo_iox.sb3 import make_sb3_vec
    model = PPO("MlpPolicy", make_sb3_vec("Hopper", num_envs=8), seed=0)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from . import TaskVectorEnv


class SB3VecEnv(VecEnv):
    def __init__(self, envs: TaskVectorEnv):
        self.envs = envs
        super().__init__(envs.num_envs, envs.single_observation_space, envs.single_action_space)
        self._actions = None
        self._seed = None

    def reset(self):
        obs, _ = self.envs.reset(seed=self._seed)
        self._seed = None
        return obs

    def step_async(self, actions) -> None:
        self._actions = actions

    def step_wait(self):
        obs, rewards, terminated, truncated, info = self.envs.step(self._actions)
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for k in np.flatnonzero(dones):
            infos[k]["terminal_observation"] = obs[k].copy()
            infos[k]["TimeLimit.truncated"] = bool(truncated[k] and not terminated[k])
        if dones.any():
            self.envs._core.reset_ended(self.envs._obs)
            obs = self.envs._out(self.envs._obs)
        return obs, rewards.astype(np.float32), dones, infos

    def seed(self, seed=None):
        self._seed = seed
        return [None if seed is None else seed + k for k in range(self.num_envs)]

    def close(self) -> None:
        self.envs.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.envs, attr_name) for _ in self._indices(indices)]

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self.envs, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        raise NotImplementedError("the environments live in Rust: no per-environment methods")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._indices(indices)]

    def _indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else indices


def make_sb3_vec(task: str, num_envs: int = 1, **kwargs: Any) -> SB3VecEnv:
    """An :class:`SB3VecEnv` of ``num_envs`` environments of ``task``."""
    return SB3VecEnv(TaskVectorEnv(task, num_envs, **kwargs))
