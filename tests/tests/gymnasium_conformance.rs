//! Our tasks against traces recorded from the real Gymnasium 1.4.0 + MuJoCo 3.17.0
//! (tests/gymnasium/make_fixtures.py): obs and reward within 1e-9, flags exact.

use std::io::Write;
use std::process::{Command, Stdio};

use actor::task::{Env, EnvOptions, TASKS, find_task};
use integration_tests::{Line, bin, fixture_paths, load_fixture, max_deviation};
use protocol::config::TaskParams;

const TOLERANCE: f64 = 1e-9;

fn replay(fixture: &integration_tests::Fixture) -> Vec<Line> {
    replay_with(fixture, TaskParams::default())
}

fn replay_with(fixture: &integration_tests::Fixture, params: TaskParams) -> Vec<Line> {
    let spec = find_task(&fixture.task).expect("known task");
    let options = EnvOptions {
        zero_reset_noise: true,
        max_episode_len: Some(fixture.max_episode_len),
        params,
        ..EnvOptions::default()
    };
    let mut env = Env::new(spec, &options).expect("env");
    let reset = |env: &mut Env| Line {
        reset: true,
        obs: env.reset().to_vec(),
        reward: None,
        terminated: None,
        truncated: None,
    };
    let mut lines = vec![reset(&mut env)];
    for action in &fixture.actions {
        let step = env.step(action).expect("step");
        lines.push(Line {
            reset: false,
            obs: env.obs().to_vec(),
            reward: Some(step.reward),
            terminated: Some(step.terminated),
            truncated: Some(step.truncated),
        });
        if step.terminated || step.truncated {
            lines.push(reset(&mut env));
        }
    }
    lines
}

#[test]
fn every_task_matches_its_gymnasium_trace() {
    let fixtures: Vec<_> = fixture_paths().iter().map(|p| load_fixture(p)).collect();
    for spec in &TASKS {
        assert!(
            fixtures.iter().any(|f| f.task == spec.gym_id()),
            "no fixture for {}: run `make fixtures`",
            spec.gym_id()
        );
    }
    for fixture in fixtures {
        assert!(
            fixture.actions.len() >= 300,
            "{}: short trace",
            fixture.task
        );
        let got = replay(&fixture);
        let dev = max_deviation(&fixture.task, &fixture.transcript, &got);
        println!(
            "{}: max deviation {dev:e} over {} steps",
            fixture.task,
            fixture.actions.len()
        );
        assert!(
            dev <= TOLERANCE,
            "{}: deviation {dev:e} > {TOLERANCE:e}",
            fixture.task
        );
    }
}

/// Ant-v5 with `include_cfrc_ext_in_observation = False`: Gymnasium's `_get_obs` then leaves
/// the contact forces off the end (its obs_size drops cfrc_ext[1:]) and the reward is untouched,
/// so its trace is the recorded one with each observation cut to qpos[2:] and qvel.
#[test]
fn ant_without_contact_forces_observed_matches_the_cut_gymnasium_trace() {
    let path = fixture_paths()
        .into_iter()
        .find(|p| p.ends_with("Ant-v5.json"))
        .expect("the Ant fixture");
    let fixture = load_fixture(&path);
    let mut params = TaskParams::default();
    params.set(
        "include_cfrc_ext_in_observation",
        protocol::config::ParamValue::Bool(false),
    );
    let got = replay_with(&fixture, params);
    let cut: Vec<Line> = fixture
        .transcript
        .iter()
        .map(|l| Line {
            obs: l.obs[..27].to_vec(),
            ..l.clone()
        })
        .collect();
    assert!(got.iter().all(|l| l.obs.len() == 27), "27 numbers a step");
    let dev = max_deviation(&fixture.task, &cut, &got);
    assert!(dev <= TOLERANCE, "deviation {dev:e}");
}

/// Sizes, bounds, dt, frame skip and time limit as Gymnasium reports them for each task.
#[test]
fn every_task_has_gymnasiums_dimensions_and_time_limit() {
    for path in fixture_paths() {
        let fixture = load_fixture(&path);
        let facts = &fixture.gymnasium_facts;
        let spec = find_task(&fixture.task).expect("known task");
        let mut env = Env::new(spec, &EnvOptions::default()).expect("env");
        let name = &fixture.task;
        assert_eq!(env.reset().len(), facts.obs_dim, "{name} obs");
        assert_eq!(env.act_dim(), facts.act_dim, "{name} act");
        // Gymnasium's Box is float32: the bounds agree at that precision.
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let (low, high) = env.action_bounds();
        assert_eq!(f32s(low), f32s(&facts.action_low), "{name} action low");
        assert_eq!(f32s(high), f32s(&facts.action_high), "{name} action high");
        assert!(
            (env.dt() - facts.dt).abs() < 1e-12,
            "{name} dt {}",
            env.dt()
        );
        assert_eq!(spec.frame_skip, facts.frame_skip, "{name} frame_skip");
        assert_eq!(
            env.max_episode_len(),
            facts.max_episode_steps,
            "{name} limit"
        );
    }
}

/// The same traces through the real `actor step` binary: JSON in, JSON out, floats round-trip.
#[test]
fn actor_step_binary_reproduces_traces() {
    for path in fixture_paths() {
        let fixture = load_fixture(&path);
        let mut child = Command::new(bin("actor"))
            .args([
                "step",
                "--task",
                &fixture.task,
                "--zero-reset-noise",
                "--max-episode-len",
            ])
            .arg(fixture.max_episode_len.to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("spawn actor step");
        let mut stdin = child.stdin.take().expect("stdin");
        let input: String = fixture
            .actions
            .iter()
            .map(|a| serde_json::to_string(a).expect("json") + "\n")
            .collect();
        let writer = std::thread::spawn(move || stdin.write_all(input.as_bytes()));
        let output = child.wait_with_output().expect("actor step output");
        writer.join().expect("writer").expect("write stdin");
        assert!(
            output.status.success(),
            "{}: actor step failed",
            fixture.task
        );
        let got: Vec<Line> = String::from_utf8(output.stdout)
            .expect("utf8")
            .lines()
            .map(|l| serde_json::from_str(l).expect("json line"))
            .collect();
        let dev = max_deviation(&fixture.task, &fixture.transcript, &got);
        assert!(dev <= TOLERANCE, "{}: deviation {dev:e}", fixture.task);
    }
}
