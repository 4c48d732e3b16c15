"""Stable-Baselines3 on ppo_iox: SB3's own environment checker, and its PPO trained a few
thousand steps on a task file through make and on the Rust-stepped vector env through
ppo_iox.sb3. Needs SB3 and torch (a large download): scripts/python-sb3.sh runs it; make test's
venv has neither, and there it is skipped."""

import pathlib

import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3")

import ppo_iox  # noqa: E402
from ppo_iox.sb3 import make_sb3_vec  # noqa: E402

CHEETAH = pathlib.Path(__file__).resolve().parents[2] / "examples" / "tasks" / "cheetah_run.toml"


@pytest.mark.parametrize("task", ["Hopper", str(CHEETAH)])
def test_sb3s_checker_passes(task):
    from stable_baselines3.common.env_checker import check_env

    check_env(ppo_iox.make(task), warn=True)


def test_sb3_ppo_trains_on_a_task_file_through_make():
    model = sb3.PPO("MlpPolicy", ppo_iox.make(str(CHEETAH)), n_steps=512, batch_size=64, seed=0)
    model.learn(2048)
    assert model.num_timesteps >= 2048


def test_sb3_ppo_trains_on_the_rust_vector_env():
    envs = make_sb3_vec("Hopper", num_envs=4, max_episode_steps=100)
    model = sb3.PPO("MlpPolicy", envs, n_steps=256, batch_size=64, seed=0)
    model.learn(4096)
    assert model.num_timesteps >= 4096
    # Episodes ended and were reset within the step, with SB3's infos.
    obs = envs.reset()
    ended = False
    for _ in range(200):
        obs, rewards, dones, infos = envs.step(np.zeros((4, 3), np.float32))
        for k in np.flatnonzero(dones):
            ended = True
            assert "terminal_observation" in infos[k]
            assert not np.array_equal(obs[k], infos[k]["terminal_observation"])
    assert ended
