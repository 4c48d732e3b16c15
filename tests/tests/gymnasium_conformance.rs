//! Our tasks against traces recorded from the real Gymnasium 1.4.0 + MuJoCo 3.17.0
//! (tests/gymnasium/make_fixtures.py): obs and reward within 1e-9, flags exact.

use std::io::Write;
use std::ops::Range;
use std::process::{Command, Stdio};

use actor::task::{Env, EnvOptions, builtin, find_task};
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
    for spec in builtin::all() {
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

/// Gymnasium's `include_*_in_observation = False` drops that part from `_get_obs` and leaves
/// the rewards untouched, so its trace is the recorded one with those numbers cut out. Each
/// switch is tried off alone, then all of them off together.
fn switched_off_parts_match_the_cut_gymnasium_trace(file: &str, parts: &[(&str, Range<usize>)]) {
    let path = fixture_paths()
        .into_iter()
        .find(|p| p.ends_with(file))
        .expect("the fixture");
    let fixture = load_fixture(&path);
    let alone = parts.iter().map(std::slice::from_ref);
    for off in alone.chain([parts]) {
        let mut params = TaskParams::default();
        for (switch, _) in off {
            params.set(switch, protocol::config::ParamValue::Bool(false));
        }
        let kept = |i: &usize| !off.iter().any(|(_, r)| r.contains(i));
        let cut: Vec<Line> = fixture
            .transcript
            .iter()
            .map(|l| Line {
                obs: (0..l.obs.len()).filter(kept).map(|i| l.obs[i]).collect(),
                ..l.clone()
            })
            .collect();
        let got = replay_with(&fixture, params);
        let names: Vec<&str> = off.iter().map(|(s, _)| *s).collect();
        let want = cut[0].obs.len();
        assert!(
            got.iter().all(|l| l.obs.len() == want),
            "{file} without {names:?}: {want} numbers a step"
        );
        let dev = max_deviation(&fixture.task, &cut, &got);
        assert!(
            dev <= TOLERANCE,
            "{file} without {names:?}: deviation {dev:e}"
        );
    }
}

/// Ant-v5's 105 numbers end with cfrc_ext[1:] (13 bodies × 6).
#[test]
fn ant_without_contact_forces_observed_matches_the_cut_gymnasium_trace() {
    switched_off_parts_match_the_cut_gymnasium_trace(
        "Ant-v5.json",
        &[("include_cfrc_ext_in_observation", 27..105)],
    );
}

/// Humanoid's and HumanoidStandup's 348 numbers: qpos[2:] and qvel (45), cinert[1:] (13 × 10),
/// cvel[1:] (13 × 6), qfrc_actuator[6:] (17), cfrc_ext[1:] (13 × 6).
const HUMANOID_PARTS: [(&str, Range<usize>); 4] = [
    ("include_cinert_in_observation", 45..175),
    ("include_cvel_in_observation", 175..253),
    ("include_qfrc_actuator_in_observation", 253..270),
    ("include_cfrc_ext_in_observation", 270..348),
];

#[test]
fn humanoid_with_parts_switched_off_matches_the_cut_gymnasium_trace() {
    switched_off_parts_match_the_cut_gymnasium_trace("Humanoid-v5.json", &HUMANOID_PARTS);
}

#[test]
fn humanoid_standup_with_parts_switched_off_matches_the_cut_gymnasium_trace() {
    switched_off_parts_match_the_cut_gymnasium_trace("HumanoidStandup-v5.json", &HUMANOID_PARTS);
}

/// Sizes, bounds, dt, frame skip and time limit as Gymnasium reports them for each task.
#[test]
fn every_task_has_gymnasiums_dimensions_and_time_limit() {
    for path in fixture_paths() {
        let fixture = load_fixture(&path);
        let facts = &fixture.gymnasium_facts;
        let spec = find_task(&fixture.task).expect("known task");
        let mut env = Env::new(spec.clone(), &EnvOptions::default()).expect("env");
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
        assert_eq!(env.frame_skip(), facts.frame_skip, "{name} frame_skip");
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

/// Gymnasium's constructor keywords on the built-ins, as `gym.make` takes them: `xml_file` (a
/// model that differs from the default), `frame_skip`, `main_body`,
/// `exclude_current_positions_from_observation`, against traces Gymnasium recorded with them.
#[test]
fn gymnasium_keywords_work_on_the_built_ins_as_in_gymnasium() {
    use protocol::config::ParamValue;
    let dir = integration_tests::repo_root().join("tests/fixtures/gymnasium/keywords");
    let mut paths: Vec<_> = std::fs::read_dir(&dir)
        .expect("tests/fixtures/gymnasium/keywords (make fixtures)")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    paths.sort();
    assert!(paths.len() >= 4, "{paths:?}");
    let tmp = integration_tests::TempDir::new("gymnasium-keywords");
    for path in paths {
        let fixture = load_fixture(&path);
        let raw: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).expect("read")).expect("json");
        let mut params = TaskParams::default();
        for (k, v) in raw["kwargs"].as_object().expect("kwargs") {
            let value = match v {
                serde_json::Value::Bool(b) => ParamValue::Bool(*b),
                serde_json::Value::Number(n) => ParamValue::Number(n.as_f64().expect("f64")),
                serde_json::Value::String(s) => ParamValue::Text(s.clone()),
                other => panic!("{}: kwarg {k} = {other}", path.display()),
            };
            params.set(k, value);
        }
        // The changed model, made from our copy of Gymnasium's file by the recorded edit.
        if let Some(edit) = raw.get("model_edit") {
            let file = edit["file"].as_str().expect("file");
            let (from, to) = (
                edit["from"].as_str().expect("from"),
                edit["to"].as_str().expect("to"),
            );
            let text = std::fs::read_to_string(actor::task::assets_dir(None).join(file))
                .expect("Gymnasium's model (scripts/setup.sh)");
            assert!(text.contains(from), "{file} has no {from}");
            let changed = tmp.path().join(file.replace(".xml", "_changed.xml"));
            std::fs::write(&changed, text.replacen(from, to, 1)).expect("write");
            params.set("xml_file", ParamValue::Text(changed.display().to_string()));
        }
        let name = path
            .file_stem()
            .expect("stem")
            .to_string_lossy()
            .into_owned();
        let got = replay_with(&fixture, params.clone());
        let deviation = max_deviation(&name, &fixture.transcript, &got);
        println!("{name}: max deviation {deviation:e}");
        assert!(deviation <= TOLERANCE, "{name}: deviation {deviation:e}");
        let options = EnvOptions {
            params,
            ..EnvOptions::default()
        };
        let env = Env::new(find_task(&fixture.task).expect("task"), &options).expect("env");
        let facts = &fixture.gymnasium_facts;
        assert_eq!(env.obs_dim(), facts.obs_dim, "{name} obs");
        assert_eq!(env.frame_skip(), facts.frame_skip, "{name} frame_skip");
        assert!((env.dt() - facts.dt).abs() < 1e-12, "{name} dt");
    }
}
