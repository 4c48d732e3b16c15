//! Our tasks against traces recorded from the real Gymnasium 1.4.0 + MuJoCo 3.17.0
//! (tests/gymnasium/make_fixtures.py): obs and reward within 1e-9, flags exact.

use std::io::Write;
use std::process::{Command, Stdio};

use actor::task::{Env, EnvOptions, find_task};
use integration_tests::{Line, bin, fixture_paths, load_fixture, max_deviation};

const TOLERANCE: f64 = 1e-9;

fn replay(fixture: &integration_tests::Fixture) -> Vec<Line> {
    let spec = find_task(&fixture.task).expect("known task");
    let options = EnvOptions {
        zero_reset_noise: true,
        max_episode_len: Some(fixture.max_episode_len),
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
fn all_seven_tasks_match_gymnasium_traces() {
    let paths = fixture_paths();
    let tasks: Vec<String> = paths.iter().map(|p| load_fixture(p).task).collect();
    for name in [
        "Hopper-v5",
        "HalfCheetah-v5",
        "Walker2d-v5",
        "Swimmer-v5",
        "Reacher-v5",
        "InvertedPendulum-v5",
        "InvertedDoublePendulum-v5",
    ] {
        assert!(tasks.iter().any(|t| t == name), "no fixture for {name}");
    }
    for path in paths {
        let fixture = load_fixture(&path);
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
