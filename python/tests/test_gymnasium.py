"""ppo_iox from Python, as Gymnasium's users meet it: spaces and Gymnasium's own environment
checker for every built-in and example, Gymnasium's recorded numbers through the Python layer,
seeds, and the vector env against Gymnasium's own SyncVectorEnv. Run by tests/tests/python.rs
(the wheel installed into a fresh venv), from the repository's root."""

import json
import pathlib

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ppo_iox

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures" / "gymnasium"
EXAMPLES = sorted((ROOT / "examples" / "tasks").glob("*.toml"))


@pytest.mark.parametrize("task", ppo_iox.builtins())
def test_every_built_in_passes_gymnasiums_checker_with_its_spaces(task):
    env = ppo_iox.make(task)
    assert isinstance(env, gym.Env)
    check_env(env, skip_render_check=True)
    assert env.observation_space.dtype == np.float64
    assert env.action_space.dtype == np.float32
    facts = json.loads((FIXTURES / f"{task}.json").read_text())["gymnasium_facts"]
    assert env.observation_space.shape == (facts["obs_dim"],)
    assert env.action_space.low.tolist() == pytest.approx(facts["action_low"])
    assert env.action_space.high.tolist() == pytest.approx(facts["action_high"])
    assert env.metadata["render_fps"] == facts["render_fps"]


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_every_example_task_file_passes_the_checker_by_path_and_by_text(path):
    check_env(ppo_iox.make(str(path)), skip_render_check=True)
    env = gym.make("ppo_iox/TaskFile-v0", task=str(path))
    env.reset(seed=0)
    env.step(env.action_space.sample())


def test_registered_with_gymnasium_and_made_by_its_make_and_make_vec():
    import subprocess
    import sys

    # A fresh interpreter: Gymnasium imports the package named before the colon.
    fresh = "import gymnasium as g; e = g.make('ppo_iox:ppo_iox/Hopper-v5'); print(e.reset(seed=1)[0].shape)"
    out = subprocess.run([sys.executable, "-c", fresh], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "(11,)"
    env = gym.make("ppo_iox/Hopper-v5", ctrl_cost_weight=0.01)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (11,)
    envs = gym.make_vec("ppo_iox/Hopper-v5", num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(envs, gym.vector.VectorEnv)
    obs, _ = envs.reset(seed=3)
    assert obs.shape == (3, 11)


def replay(fixture, **kwargs):
    """Gymnasium's recorded transcript, stepped through ppo_iox.make: every reset at qpos0 with
    zero velocity, as the recording's was; each line's observation, reward and flags."""
    env = ppo_iox.make(fixture["task"], max_episode_steps=fixture["max_episode_len"], **kwargs)
    qpos0, nv = env.task["qpos0"], env.task["nv"]
    actions = iter(fixture["actions"])
    for line in fixture["transcript"]:
        if line.get("reset"):
            obs, _ = env.reset(seed=0, options={"qpos": qpos0, "qvel": [0.0] * nv})
            yield line, obs, None, None, None
        else:
            obs, reward, terminated, truncated, info = env.step(np.asarray(next(actions)))
            assert set(info["reward_terms"]) == set(env.task["reward_terms"])
            yield line, obs, reward, terminated, truncated


def check(lines):
    """Observations and flags exactly as Gymnasium recorded them; rewards within 1e-12 (the
    terms are the same numbers, summed in another order than Gymnasium's)."""
    for line, obs, reward, terminated, truncated in lines:
        assert obs.tolist() == line["obs"]
        if reward is not None:
            assert reward == pytest.approx(line["reward"], rel=0, abs=1e-12)
            assert (terminated, truncated) == (line["terminated"], line["truncated"])


@pytest.mark.parametrize("task", ppo_iox.builtins())
def test_gymnasiums_recorded_numbers(task):
    fixture = json.loads((FIXTURES / f"{task}.json").read_text())
    check(replay(fixture))


@pytest.mark.parametrize("path", sorted((FIXTURES / "keywords").glob("*.json")), ids=lambda p: p.stem)
def test_gymnasiums_keyword_arguments_and_a_changed_model(path, tmp_path):
    fixture = json.loads(path.read_text())
    kwargs = dict(fixture["kwargs"])
    if "model_edit" in fixture:
        edit = fixture["model_edit"]
        text = (ROOT / "third_party" / "assets" / edit["file"]).read_text()
        changed = tmp_path / edit["file"]
        changed.write_text(text.replace(edit["from"], edit["to"], 1))
        kwargs["xml_file"] = str(changed)
    check(replay(fixture, **kwargs))


def episode(env, seed, steps=200):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        out.append(np.append(obs, reward))
        if terminated or truncated:
            out.append(env.reset()[0])
    return np.concatenate(out)


def test_the_same_seed_gives_the_same_episodes_and_another_seed_others():
    a, b = ppo_iox.make("Hopper"), ppo_iox.make("Hopper")
    assert np.array_equal(episode(a, 7), episode(b, 7))
    assert not np.array_equal(episode(a, 7), episode(a, 8))
    # Unseeded environments start from fresh entropy, as Gymnasium's do.
    assert not np.array_equal(ppo_iox.make("Hopper").reset()[0], ppo_iox.make("Hopper").reset()[0])


@pytest.mark.parametrize("task,num_envs", [("Hopper", 1), ("Hopper", 5), ("Reacher", 4)])
def test_the_vector_env_steps_as_gymnasiums_sync_vector_env_of_the_same_envs(task, num_envs):
    ours = ppo_iox.make_vec(task, num_envs, max_episode_steps=30, threads=2)
    assert ours.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    theirs = gym.vector.SyncVectorEnv(
        [lambda: ppo_iox.make(task, max_episode_steps=30) for _ in range(num_envs)]
    )
    a, _ = ours.reset(seed=11)
    b, _ = theirs.reset(seed=11)
    assert np.array_equal(a, b)
    ours.action_space.seed(0)
    for _ in range(100):
        action = ours.action_space.sample()
        x, y = ours.step(action), theirs.step(action)
        for mine, gyms in zip(x[:4], y[:4]):
            assert np.array_equal(mine, gyms)
        assert set(x[4]["reward_terms"]) == set(ours.task["reward_terms"])


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="Hoper"):
        ppo_iox.make("Hoper")
    with pytest.raises(ValueError, match="no_such_parameter"):
        ppo_iox.make("Hopper", no_such_parameter=1.0)
    with pytest.raises(TypeError, match="ctrl_cost_weight"):
        ppo_iox.make("Hopper", ctrl_cost_weight=object())
    env = ppo_iox.make("Hopper")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(2))
    with pytest.raises(gym.error.Error, match="rgb_array"):
        ppo_iox.make("Hopper", render_mode="human")
    with pytest.raises(ValueError, match="num_envs"):
        ppo_iox.make_vec("Hopper", 0)


def egl_present():
    import ctypes

    try:
        ctypes.CDLL("libEGL.so.1")
        return True
    except OSError:
        return False


@pytest.mark.parametrize("task", ["Hopper", "Ant"])
def test_render_gives_rgb_frames_of_the_current_state(task):
    env = ppo_iox.make(task, render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    if not egl_present():
        with pytest.raises(RuntimeError, match="EGL"):
            env.render()
        return
    first = env.render()
    assert first.shape == (48, 64, 3) and first.dtype == np.uint8
    assert first.std() > 0, "a blank frame"
    for _ in range(20):
        env.step(env.action_space.high)
    assert not np.array_equal(env.render(), first), "the frame does not follow the state"
    check_env(env)
    env.close()
