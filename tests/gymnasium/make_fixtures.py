"""Records reference traces of Gymnasium 1.4.0's v5 MuJoCo tasks for the Rust conformance tests.

Run through make_fixtures.sh (a throwaway venv with the pinned gymnasium and mujoco), which passes
the task names `actor tasks --names` prints. Each fixture holds Gymnasium's facts of the task
(sizes, bounds, dt, time limit), the actions, and the transcript `actor step --zero-reset-noise`
must reproduce: a reset line, then one line per step, with a reset line after every step that
terminated or truncated.
"""

import json
import pathlib
import sys
import tempfile

import gymnasium as gym
import mujoco
import numpy as np

assert gym.__version__ == "1.4.0", gym.__version__
assert mujoco.__version__ == "3.17.0", mujoco.__version__

STEPS = 400
# Time limits short enough that each trace crosses truncations as well as terminations (a test
# setting, not a task fact); a task not listed gets DEFAULT_LIMIT.
LIMITS = {
    "Hopper-v5": 18,
    "HalfCheetah-v5": 150,
    "Walker2d-v5": 18,
    "Swimmer-v5": 150,
    "Reacher-v5": 50,
    "InvertedPendulum-v5": 7,
    "InvertedDoublePendulum-v5": 6,
    "Ant-v5": 60,
    "Humanoid-v5": 18,
    "HumanoidStandup-v5": 80,
    "Pusher-v5": 40,
}
DEFAULT_LIMIT = 50
# Tasks whose reset has no reset_noise_scale: their reset is replaced by an exact qpos0, rest.
NO_NOISE_SCALE = {"Reacher-v5", "Pusher-v5"}


def zero_reset(env):
    """Reset to qpos0 and zero velocity exactly (Reacher has no reset_noise_scale to zero)."""
    def reset_model():
        env.set_state(env.init_qpos.copy(), np.zeros_like(env.init_qvel))
        return env._get_obs()
    env.reset_model = reset_model


def gymnasium_facts(task_id, kwargs):
    """The task as Gymnasium defines it (with `kwargs`), with its own time limit."""
    env = gym.make(task_id, **kwargs)
    u = env.unwrapped
    facts = {
        "obs_dim": int(env.observation_space.shape[0]),
        "act_dim": int(env.action_space.shape[0]),
        "action_low": env.action_space.low.astype(np.float64).tolist(),
        "action_high": env.action_space.high.astype(np.float64).tolist(),
        "dt": float(u.dt),
        "frame_skip": int(u.frame_skip),
        "max_episode_steps": int(env.spec.max_episode_steps),
        "render_fps": int(u.metadata["render_fps"]),
    }
    env.close()
    return facts


def record(task_id, limit, seed, extra=None):
    kwargs = {} if task_id in NO_NOISE_SCALE else {"reset_noise_scale": 0.0}
    kwargs.update(extra or {})
    facts = gymnasium_facts(task_id, extra or {})
    env = gym.make(task_id, max_episode_steps=limit, **kwargs)
    if task_id in NO_NOISE_SCALE:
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
        "gymnasium_facts": facts,
        "actions": actions,
        "transcript": transcript,
    }, counts


# Gymnasium's constructor keywords on models that differ from the default (written beside the
# fixtures from the wheel's own files): (fixture, task, model file or None, edit, keywords).
KEYWORDS = [
    ("Hopper-v5-keywords", "Hopper-v5", "hopper.xml",
     ('name="torso_geom" size="0.05 ', 'name="torso_geom" size="0.08 '),
     {"frame_skip": 5, "exclude_current_positions_from_observation": False}),
    ("Ant-v5-keywords", "Ant-v5", "ant.xml",
     ('name="torso_geom" pos="0 0 0" size="0.25"', 'name="torso_geom" pos="0 0 0" size="0.32"'),
     {"frame_skip": 4, "main_body": "front_left_leg",
      "exclude_current_positions_from_observation": False,
      "include_cfrc_ext_in_observation": False}),
    ("Swimmer-v5-keywords", "Swimmer-v5", None, None,
     {"frame_skip": 3, "exclude_current_positions_from_observation": False}),
    ("Humanoid-v5-keywords", "Humanoid-v5", None, None,
     {"frame_skip": 3, "exclude_current_positions_from_observation": False}),
]


def record_keywords(out_dir, first_seed):
    """Fixtures of gym.make(task, xml_file=..., **keywords). The changed model is made from the
    wheel's own file by one text edit, which the fixture stores (`model_edit`) so that the
    replay makes the same file from our copy of the assets; nothing of Gymnasium's is committed."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    assets = pathlib.Path(gym.__file__).parent / "envs" / "mujoco" / "assets"
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, task_id, xml, edit, keywords) in enumerate(KEYWORDS):
            kwargs = dict(keywords)
            fixture_extra = {"kwargs": dict(keywords)}
            if xml is not None:
                text = (assets / xml).read_text()
                assert edit[0] in text, (xml, edit[0])
                changed = pathlib.Path(tmp) / xml.replace(".xml", "_changed.xml")
                changed.write_text(text.replace(edit[0], edit[1], 1))
                kwargs["xml_file"] = str(changed)
                fixture_extra["model_edit"] = {"file": xml, "from": edit[0], "to": edit[1]}
            fixture, counts = record(task_id, LIMITS.get(task_id, DEFAULT_LIMIT),
                                     seed=first_seed + i, extra=kwargs)
            fixture.update(fixture_extra)
            path = out_dir / f"{name}.json"
            path.write_text(json.dumps(fixture, separators=(",", ":")) + "\n")
            print(f"{name}: {STEPS} steps, {counts['terminated']} terminations, "
                  f"{counts['truncated']} truncations -> {path}")


def main(out_dir, names):
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        task_id = f"{name}-v5"
        fixture, counts = record(task_id, LIMITS.get(task_id, DEFAULT_LIMIT), seed=1000 + i)
        path = out_dir / f"{task_id}.json"
        path.write_text(json.dumps(fixture, separators=(",", ":")) + "\n")
        print(f"{task_id}: {STEPS} steps, {counts['terminated']} terminations, "
              f"{counts['truncated']} truncations ({counts['both']} both) -> {path}")
    record_keywords(out_dir / "keywords", 2000)


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit("usage: make_fixtures.py OUT_DIR TASK... (make_fixtures.sh passes `actor tasks --names`)")
    main(sys.argv[1], sys.argv[2:])
