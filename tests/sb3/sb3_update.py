"""Stable-Baselines3 2.9.2's own PPO update, recorded for tests/tests/sb3_update.rs.

Run through make_fixture.sh (SB3 and CPU torch in a throwaway venv). For each case an
rl-baselines3-zoo 2.9.2 MuJoCo entry (the real one, with narrower networks so the fixture stays
small) trains SB3's PPO on Gymnasium 1.4.0's v5 task, VecNormalize wrapped as rl-zoo wraps it,
for a few rollouts; the last rollout and the update SB3 makes from it are written down:

  - the entry as our `up --zoo` reads it (YAML, merge keys resolved),
  - the parameters and Adam's state before the update (SB3's state_dict laid out as our flat
    vector: [policy MLP | log_std | value MLP], each layer W column-major then b),
  - VecNormalize's reward statistics and per-environment return accumulators before the rollout,
  - each environment's steps: the observations SB3 stored (normalized by VecNormalize), the
    actions before clipping, their log-probs, the raw rewards, terminated / truncated, the
    normalized final observation of every truncated step, and the observation after the cut,
  - the minibatch order of every epoch (SB3's permutations of the env-major flattened buffer),
  - everything the update leaves behind: parameters, Adam's moments and step, reward statistics.

    python sb3_update.py PPO_YML OUT_DIR
"""

import json
import pathlib
import sys

import gymnasium as gym  # noqa: F401 (registers the v5 tasks)
import numpy as np
import torch
import yaml
from stable_baselines3 import PPO
from stable_baselines3.common import buffers
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn  # noqa: F401 (policy_kwargs names nn.ReLU)

# (task, zoo entry, what the fixture changes in it, the rollout recorded (1-based)).
# HalfCheetah: the time limit truncates step 1000, inside rollout 2 of 512 steps.
# Hopper: terminations throughout. Swimmer: four environments (the env-major order), truncated
# at step 1000 inside rollout 4 of 256 steps each.
NARROW = "dict(log_std_init=-2, ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[32, 32], vf=[32, 32]))"
CASES = [
    ("HalfCheetah", "HalfCheetah-v4", {"policy_kwargs": NARROW}, 2),
    ("Hopper", "Hopper-v4", {"policy_kwargs": NARROW}, 2),
    ("Swimmer", "Swimmer-v4", {"n_steps": 256, "policy_kwargs": "dict(net_arch=[32, 32])"}, 4),
]


def f32s(a):
    """float32 values as the shortest decimals that read back as the same float32."""
    return [float(np.format_float_positional(np.float32(x), unique=True)) for x in np.ravel(a)]


def schedule(v):
    if isinstance(v, str) and v.startswith("lin_"):
        raise SystemExit("the fixture's entries use constant schedules")
    return float(v)


def linears(seq):
    return [m for m in seq if isinstance(m, nn.Linear)]


def layout(policy):
    """The policy's parameters in our flat order."""
    pi = linears(policy.mlp_extractor.policy_net) + [policy.action_net]
    vf = linears(policy.mlp_extractor.value_net) + [policy.value_net]
    return pi, vf


def flat(policy, of=lambda p: p.detach()):
    """Our flat vector of `of(parameter)` for every SB3 parameter."""
    pi, vf = layout(policy)

    def layers(ls):
        out = []
        for lin in ls:
            out.append(of(lin.weight).numpy().flatten(order="F"))
            out.append(of(lin.bias).numpy())
        return out

    return np.concatenate(layers(pi) + [of(policy.log_std).numpy()] + layers(vf))


def adam_state(model):
    opt = model.policy.optimizer
    assert len(opt.param_groups) == 1, "one optimizer over every parameter"
    state = lambda key: lambda p: opt.state[p][key] if p in opt.state else torch.zeros_like(p)
    steps = {int(s["step"]) for s in opt.state.values()} or {0}
    assert len(steps) == 1, "every parameter stepped alike"
    return {
        "adam_t": steps.pop(),
        "adam_m": f32s(flat(model.policy, state("exp_avg"))),
        "adam_v": f32s(flat(model.policy, state("exp_avg_sq"))),
    }


def reward_state(env):
    return {
        "return_mean": float(env.ret_rms.mean),
        "return_var": float(env.ret_rms.var),
        "return_count": float(env.ret_rms.count),
        "stream_returns": {str(i): float(r) for i, r in enumerate(env.returns)},
    }


class Recorder(BaseCallback):
    """The recorded rollout's raw rewards, ends and final observations, and the state before it."""

    def __init__(self, rollout):
        super().__init__()
        self.rollout, self.index = rollout, 0
        self.steps = []

    def _on_rollout_start(self):
        self.index += 1
        if self.index == self.rollout:
            self.before = {
                "params": f32s(flat(self.model.policy)),
                **adam_state(self.model),
                **reward_state(self.training_env),
            }

    def _on_step(self):
        if self.index == self.rollout:
            infos, dones = self.locals["infos"], self.locals["dones"]
            self.steps.append({
                "raw_rewards": self.training_env.get_original_reward().copy(),
                "dones": dones.copy(),
                "truncated": [bool(d and i.get("TimeLimit.truncated", False)) for d, i in zip(dones, infos)],
                "final_obs": [i.get("terminal_observation") if d and i.get("TimeLimit.truncated", False) else None
                              for d, i in zip(dones, infos)],
            })
        return True

    def _on_rollout_end(self):
        if self.index == self.rollout:
            self.next_obs = self.locals["new_obs"].copy()


def run_case(zoo, task, entry_name, changes, rollout):
    entry = dict(zoo[entry_name])
    entry.update(changes)
    n_envs = int(entry.get("n_envs", 1))
    kwargs = {k: v for k, v in entry.items() if k not in ("n_envs", "n_timesteps", "policy", "normalize")}
    kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"])
    for k in ("learning_rate", "clip_range"):
        if k in kwargs:
            kwargs[k] = schedule(kwargs[k])
    env = make_vec_env(f"{task}-v5", n_envs=n_envs, seed=7)
    assert entry.get("normalize") is True, "the cases use VecNormalize as rl-zoo does"
    env = VecNormalize(env, gamma=kwargs.get("gamma", 0.99))
    model = PPO(entry.get("policy", "MlpPolicy"), env, seed=7, device="cpu", verbose=0, **kwargs)
    model.set_logger(Logger(folder=None, output_formats=[]))
    n_steps, n_epochs = model.n_steps, model.n_epochs

    orders = []
    permutation = np.random.permutation

    def recorded(n):
        p = permutation(n)
        orders.append([int(i) for i in p])
        return p

    buffers.np.random.permutation = recorded
    recorder = Recorder(rollout)
    model.learn(rollout * n_steps * n_envs, callback=recorder)
    buffers.np.random.permutation = permutation
    assert len(orders) == rollout * n_epochs, "one permutation per epoch"

    buf = model.rollout_buffer  # flattened env-major by the update: index = env * n_steps + step
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    obs = buf.observations.reshape(n_envs, n_steps, obs_dim)
    actions = buf.actions.reshape(n_envs, n_steps, act_dim)
    log_probs = buf.log_probs.reshape(n_envs, n_steps)
    streams = []
    for e in range(n_envs):
        steps = recorder.steps
        truncated = [s["truncated"][e] for s in steps]
        terminated = [bool(s["dones"][e]) and not t for s, t in zip(steps, truncated)]
        finals = [s["final_obs"][e] for s in steps if s["final_obs"][e] is not None]
        streams.append({
            "actor": e,
            "obs": f32s(obs[e]),
            "actions": f32s(actions[e]),
            "log_probs": f32s(log_probs[e]),
            "rewards": f32s([s["raw_rewards"][e] for s in steps]),
            "terminated": terminated,
            "truncated": truncated,
            "final_obs": f32s(np.concatenate(finals)) if finals else [],
            "next_obs": f32s(recorder.next_obs[e]),
        })
    after = {
        "params": f32s(flat(model.policy)),
        **adam_state(model),
        **reward_state(env),
    }
    name = f"{task} ({entry_name}, rollout {rollout})"
    ends = [sum(sum(s[k]) for s in streams) for k in ("terminated", "truncated")]
    print(f"{name}: {n_envs}×{n_steps} steps, {ends[0]} terminated, {ends[1]} truncated, "
          f"{len(after['params'])} parameters")
    return {
        "name": name,
        "task": task,
        "entry": yaml.safe_dump({entry_name: entry}, sort_keys=True),
        "obs_dim": int(obs_dim),
        "act_dim": int(act_dim),
        "iteration": rollout - 1,
        "state": recorder.before,
        "streams": streams,
        "orders": orders[-n_epochs:],
        "expected": after,
    }


def main():
    zoo_path, out = sys.argv[1], pathlib.Path(sys.argv[2])
    torch.set_num_threads(1)
    with open(zoo_path) as f:
        zoo = yaml.safe_load(f)
    cases = [run_case(zoo, *c) for c in CASES]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "update.json", "w") as f:
        json.dump({"sb3": "2.9.2", "torch": torch.__version__, "cases": cases}, f, separators=(",", ":"))
        f.write("\n")


if __name__ == "__main__":
    main()
