"""Records dm_control's own tasks stepping random actions, for the task files in examples/tasks/
that state a suite task's reward: each step's state, action, dm_control's reward
(task.get_reward, as env.step returns it) and observation. tests/tests/dm_control.rs replays them
through our interpreter. Run by make_fixtures.sh in a throwaway venv.

The chain of states starts from a settled state put in with reset_context (so MuJoCo's solver
warm start is zero, as after our reset) and is kicked now and then (a random root velocity,
then physics.forward()), so the reward's shaped region and its flat ends are both crossed."""
import json
import pathlib
import sys

import numpy as np
from dm_control import suite

# (file, domain, task, observation keys in our order or None when ours differs, how far to kick
# the root's x velocity)
TASKS = [
    ("cheetah_run.json", "cheetah", "run", ["position", "velocity"], 25.0),
    ("walker_walk.json", "walker", "walk", None, 4.0),
]
STEPS = 400
KICK_EVERY = 40
# The root's x velocity in qvel (walker's first root joint is rootz).
ROOT_X = {"cheetah": 0, "walker": 1}


def record(domain, task, keys, kick, seed):
    env = suite.load(domain, task, task_kwargs={"random": seed})
    env.reset()
    physics = env.physics
    start = (physics.data.qpos.copy(), physics.data.qvel.copy())
    with physics.reset_context():
        physics.data.qpos[:] = start[0]
        physics.data.qvel[:] = start[1]
    rng = np.random.default_rng(seed)
    spec = env.action_spec()
    steps = []
    for t in range(STEPS):
        if t > 0 and t % KICK_EVERY == 0:
            physics.data.qvel[ROOT_X[domain]] = rng.uniform(-kick, kick)
            physics.forward()
        qpos, qvel = physics.data.qpos.copy(), physics.data.qvel.copy()
        action = rng.uniform(spec.minimum, spec.maximum)
        ts = env.step(action)
        obs = np.concatenate([np.ravel(ts.observation[k]) for k in keys]) if keys else np.zeros(0)
        steps.append({
            "qpos": qpos.tolist(),
            "qvel": qvel.tolist(),
            "action": action.tolist(),
            "reward": float(ts.reward),
            "obs": obs.tolist(),
        })
    rewards = [s["reward"] for s in steps]
    return {
        "source": f"dm_control 1.0.50 suite.load({domain!r}, {task!r}), mujoco 3.17.0",
        "domain": domain,
        "task": task,
        "reward_range_seen": [min(rewards), max(rewards)],
        "steps": steps,
    }


def main(out_dir):
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, domain, task, keys, kick in TASKS:
        fixture = record(domain, task, keys, kick, seed=0)
        (out / name).write_text(json.dumps(fixture, separators=(",", ":")) + "\n")
        lo, hi = fixture["reward_range_seen"]
        print(f"{name}: {len(fixture['steps'])} steps, rewards {lo:.3f}..{hi:.3f}")


if __name__ == "__main__":
    main(sys.argv[1])
