"""Records reference traces of Gymnasium 1.4.0's v5 MuJoCo tasks for the Rust conformance tests.

Run through make_fixtures.sh (a throwaway venv with the pinned gymnasium and mujoco). Each fixture
holds the actions and the transcript `actor step --zero-reset-noise` must reproduce: a reset line,
then one line per step, with a reset line after every step that terminated or truncated.
"""

import json
import pathlib
import sys

import gymnasium as gym
import mujoco
import numpy as np

assert gym.__version__ == "1.4.0", gym.__version__
assert mujoco.__version__ == "3.17.0", mujoco.__version__

STEPS = 400
# Time limits short enough that each trace crosses truncations as well as terminations.
TASKS = {
    "Hopper-v5": 18,
    "HalfCheetah-v5": 150,
    "Walker2d-v5": 18,
    "Swimmer-v5": 150,
    "Reacher-v5": 50,
    "InvertedPendulum-v5": 7,
    "InvertedDoublePendulum-v5": 6,
}


def zero_reset(env):
    """Reset to qpos0 and zero velocity exactly (Reacher has no reset_noise_scale to zero)."""
    def reset_model():
        env.set_state(env.init_qpos.copy(), np.zeros_like(env.init_qvel))
        return env._get_obs()
    env.reset_model = reset_model


def record(task_id, limit, seed):
    kwargs = {} if task_id == "Reacher-v5" else {"reset_noise_scale": 0.0}
    env = gym.make(task_id, max_episode_steps=limit, **kwargs)
    if task_id == "Reacher-v5":
        zero_reset(env.unwrapped)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    obs, _ = env.reset(seed=seed)
    transcript = [{"reset": True, "obs": obs.tolist()}]
    actions = []
    counts = {"terminated": 0, "truncated": 0, "both": 0}
    for t in range(STEPS):
        action = rng.uniform(low, high)
        if t % 10 == 7:  # out of bounds: the task must not clip (ctrlrange clamps, the cost does not)
            action = action * 1.5
        actions.append(action.tolist())
        obs, reward, terminated, truncated, _ = env.step(action)
        transcript.append({
            "obs": obs.tolist(),
            "reward": float(reward),
            "terminated": bool(terminated),
            "truncated": bool(truncated),
        })
        counts["terminated"] += bool(terminated)
        counts["truncated"] += bool(truncated)
        counts["both"] += bool(terminated and truncated)
        if terminated or truncated:
            obs, _ = env.reset()
            transcript.append({"reset": True, "obs": obs.tolist()})
    return {
        "task": task_id,
        "gymnasium": gym.__version__,
        "mujoco": mujoco.__version__,
        "max_episode_len": limit,
        "actions": actions,
        "transcript": transcript,
    }, counts


def main(out_dir):
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for i, (task_id, limit) in enumerate(TASKS.items()):
        fixture, counts = record(task_id, limit, seed=1000 + i)
        path = out_dir / f"{task_id}.json"
        path.write_text(json.dumps(fixture, separators=(",", ":")) + "\n")
        print(f"{task_id}: {STEPS} steps, {counts['terminated']} terminations, "
              f"{counts['truncated']} truncations ({counts['both']} both) -> {path}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else pathlib.Path(__file__).parent.parent / "fixtures" / "gymnasium")
