"""Stable-Baselines3's PPO with an rl-baselines3-zoo entry, on Gymnasium's v5 task: the peer that
`up --zoo` is measured against (scripts/sb3-zoo.sh runs it; see that file).

    python sb3_zoo.py PPO_YML TASK SEED STEPS OUT_JSON

The entry is read as rl-zoo reads it (YAML merge keys, policy_kwargs evaluated with torch.nn as
`nn`, lin_ schedules, normalize → VecNormalize with the entry's gamma), trained for STEPS on
n_envs copies of `<TASK>-v5`, then scored over 10 deterministic episodes with the statistics
frozen. OUT_JSON gets the steps taken (SB3 runs whole rollouts past STEPS), the last 100
training episodes' mean return (as our summary.json's final_episode_return_mean), the
evaluation, the wall time, and the learning curve (that mean after every rollout, with the
update's approx_kl, clip fraction and std). SB3_OBS_STATS=rollout runs VecNormalize with our
actors' timing (statistics fixed through a rollout, updated at its end) to tell whether that
difference matters.

With SB3_WALL_S=S the run stops at its first step past S seconds (the same wall budget as our
max_wall_s) instead of at STEPS, and with SB3_RUN_DIR=D it also writes D/config.toml (the task)
and D/metrics.csv (iteration, global_step, wall_s, episode_return_mean, episodes after every
rollout), a run dir `orchestrator plot --x wall` and `results --thresholds` read beside ours.
"""
import json
import os
import sys
import time

began = time.time()  # the wall budget and the curve's wall_s count the whole process, as ours

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn  # noqa: F401 (policy_kwargs names nn.ReLU)

path, task, seed, steps, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
# SB3_OBS_STATS=rollout: VecNormalize with our actors' timing instead of its own (a diagnosis).
obs_stats = os.environ.get("SB3_OBS_STATS", "step")
if obs_stats not in ("step", "rollout"):
    sys.exit(f"SB3_OBS_STATS={obs_stats}: step (VecNormalize's own) or rollout (ours)")
torch.set_num_threads(1)
with open(path) as f:
    zoo = yaml.safe_load(f)
entry_name = next(n for n in (f"{task}-v5", f"{task}-v4", f"{task}-v3", f"{task}-v2", task) if n in zoo)
entry = dict(zoo[entry_name])


def schedule(v):
    if isinstance(v, str) and v.startswith("lin_"):
        x = float(v[4:])
        return lambda progress_remaining: progress_remaining * x
    return float(v)


n_envs = int(entry.pop("n_envs", 1))
entry.pop("n_timesteps", None)
policy = entry.pop("policy", "MlpPolicy")
normalize = entry.pop("normalize", False)
kwargs = {k: v for k, v in entry.items()}
if "policy_kwargs" in kwargs:
    kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"])
for k in ("learning_rate", "clip_range"):
    if k in kwargs:
        kwargs[k] = schedule(kwargs[k])
env_id = f"{task}-v5"
env = make_vec_env(env_id, n_envs=n_envs, seed=seed)
if normalize:
    norm = normalize if isinstance(normalize, dict) else {}
    if isinstance(normalize, str):
        norm = eval(normalize)
    env = VecNormalize(env, gamma=kwargs.get("gamma", 0.99), **norm)


class RolloutStats(RunningMeanStd):
    """Our actors' timing: the observation statistics stay fixed through a rollout (the first
    one is collected with the identity), and its observations join them when it ends. SB3's
    VecNormalize updates them at every step instead."""

    def __init__(self, shape):
        super().__init__(shape=shape)
        self.pending = []

    def update(self, x):
        self.pending.append(np.array(x, dtype=np.float64))

    def flush(self):
        if self.pending:
            super().update(np.concatenate(self.pending))
            self.pending = []


if normalize and obs_stats == "rollout":
    env.obs_rms = RolloutStats(env.observation_space.shape)
model = PPO(policy, env, seed=seed, device="cpu", verbose=0, **kwargs)
# No output formats: SB3's default logger would leave a folder in the temp dir behind.
model.set_logger(Logger(folder=None, output_formats=[]))


wall_budget = float(os.environ.get("SB3_WALL_S", "inf"))
run_dir = os.environ.get("SB3_RUN_DIR")
if run_dir:
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.toml"), "w") as f:
        f.write(f'task = "{task}"\nseed = {seed}\n')
    metrics = open(os.path.join(run_dir, "metrics.csv"), "w")
    metrics.write("iteration,global_step,wall_s,episode_return_mean,episodes\n")


class Curve(BaseCallback):
    """After every rollout: steps, the mean of the last 100 training episodes, and the previous
    update's approx_kl, clip_fraction and std (our metrics.csv's global_step,
    episode_return_mean, approx_kl, clip_frac, std; nan before the first update)."""

    def __init__(self):
        super().__init__()
        self.points = []
        self.episodes = 0

    def _on_step(self):
        self.episodes += sum("episode" in i for i in self.locals.get("infos", []))
        return time.time() - began <= wall_budget

    def _on_rollout_end(self):
        if isinstance(getattr(self.training_env, "obs_rms", None), RolloutStats):
            self.training_env.obs_rms.flush()
        recent = [e["r"] for e in self.model.ep_info_buffer]
        # The last update's figures: logged by train(), not yet dumped when the next rollout ends.
        logged = self.model.logger.name_to_value
        update = [float(logged.get(k, float("nan"))) for k in ("train/approx_kl", "train/clip_fraction", "train/std")]
        mean = float(np.mean(recent)) if recent else float("nan")
        self.points.append([self.num_timesteps, mean] + update)
        if run_dir:
            metrics.write(f"{len(self.points)},{self.num_timesteps},{time.time() - began:.3f},{mean},{self.episodes}\n")
            metrics.flush()


curve = Curve()
start = time.time()
model.learn(steps, callback=curve)
wall = time.time() - start
recent = [e["r"] for e in list(model.ep_info_buffer)]

eval_env = make_vec_env(env_id, n_envs=1, seed=seed + 10_000)
if normalize:
    eval_env = VecNormalize(eval_env, training=False, norm_reward=False, gamma=kwargs.get("gamma", 0.99))
    eval_env.obs_rms = env.obs_rms
returns = []
obs = eval_env.reset()
while len(returns) < 10:
    action, _ = model.predict(obs, deterministic=True)
    obs, _, done, info = eval_env.step(action)
    if done[0]:  # the Monitor inside reports the raw episode return
        returns.append(float(info[0]["episode"]["r"]))
json.dump({
    "task": env_id, "entry": entry_name, "seed": seed, "obs_stats": obs_stats, "steps": model.num_timesteps, "wall_s": wall,
    "final_episode_return_mean": float(np.mean(recent)) if recent else float("nan"),
    "eval_return_mean": float(np.mean(returns)), "eval_return_std": float(np.std(returns)),
    "curve": curve.points,
}, open(out, "w"), indent=2)
print(json.dumps({"task": env_id, "seed": seed, "wall_s": wall, "eval_return_mean": float(np.mean(returns))}))
