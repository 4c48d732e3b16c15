"""Env-steps per second from Python: ppo_iox.make_vec against gymnasium.make_vec (sync and
async) and EnvPool, on the same tasks and numbers of environments, uniform random actions made
beforehand (so only stepping is timed), autoreset included. Run by scripts/python-bench.sh.

    python python-bench.py [--tasks Hopper Humanoid] [--envs 1 8 64] [--seconds 3]
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np

import ppo_iox


def makers(task):
    yield "ppo_iox", lambda n: ppo_iox.make_vec(task, n)
    yield "gymnasium sync", lambda n: gym.make_vec(f"{task}-v5", n, vectorization_mode="sync")
    yield "gymnasium async", lambda n: gym.make_vec(f"{task}-v5", n, vectorization_mode="async")
    try:
        import envpool

        # Its own C++ threads, one per core; seeded at make.
        yield "envpool", lambda n: envpool.make(
            f"{task}-v5", env_type="gymnasium", num_envs=n, seed=0
        )
    except ImportError:
        pass


def rate(envs, n, seconds):
    rng = np.random.default_rng(0)
    space = envs.single_action_space if hasattr(envs, "single_action_space") else envs.action_space
    low, high = space.low, space.high
    actions = rng.uniform(low, high, (64, n) + low.shape).astype(np.float32)
    try:
        envs.reset(seed=0)
    except TypeError:
        envs.reset()
    for k in range(20):
        envs.step(actions[k % 64])
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for k in range(64):
            envs.step(actions[k])
        steps += 64 * n
    return steps / (time.perf_counter() - start)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="+", default=["Hopper", "Humanoid"])
    p.add_argument("--envs", nargs="+", type=int, default=[1, 8, 64])
    p.add_argument("--seconds", type=float, default=3.0)
    args = p.parse_args()
    for task in args.tasks:
        for n in args.envs:
            for name, make in makers(task):
                envs = make(n)
                try:
                    r = rate(envs, n, args.seconds)
                finally:
                    envs.close()
                print(json.dumps({"task": task, "num_envs": n, "impl": name, "steps_per_s": r}),
                      flush=True)


if __name__ == "__main__":
    main()
