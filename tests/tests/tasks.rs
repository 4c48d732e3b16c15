//! Task behaviour beyond the recorded traces: names, parameters, reset noise and seeding.

use actor::task::{Env, EnvError, EnvOptions, ParamValue, TaskParams, builtin, find_task};

/// Overrides of one parameter.
fn one(name: &str, value: ParamValue) -> TaskParams {
    let mut p = TaskParams::default();
    p.set(name, value);
    p
}

fn env(name: &str, seed: u64) -> Env {
    Env::new(
        find_task(name).expect("task"),
        &EnvOptions {
            seed,
            ..EnvOptions::default()
        },
    )
    .expect("env")
}

/// qpos and qvel right after a reset.
fn reset_state(env: &mut Env) -> (Vec<f64>, Vec<f64>) {
    env.reset();
    let data = env.mujoco();
    (data.qpos().to_vec(), data.qvel().to_vec())
}

#[test]
fn names_are_case_insensitive_and_accept_v5() {
    for name in ["Hopper", "hopper", "HOPPER-V5", "Hopper-v5", " hopper "] {
        assert_eq!(find_task(name).expect(name).name, "Hopper");
    }
    let err = find_task("Hopper-v4")
        .expect_err("v4 is not ours")
        .to_string();
    assert!(err.contains("unknown task 'Hopper-v4'"), "{err}");
    for t in builtin::all() {
        assert!(err.contains(&t.name), "error should list {}: {err}", t.name);
    }
}

#[test]
fn same_seed_repeats_and_different_seeds_differ() {
    for spec in builtin::all() {
        let (mut a, mut b, mut c) = (env(&spec.name, 7), env(&spec.name, 7), env(&spec.name, 8));
        for _ in 0..3 {
            let (sa, sb, sc) = (
                reset_state(&mut a),
                reset_state(&mut b),
                reset_state(&mut c),
            );
            assert_eq!(sa, sb, "{}: same seed must repeat exactly", spec.name);
            assert_ne!(sa, sc, "{}: different seeds must differ", spec.name);
        }
    }
}

#[test]
fn uniform_reset_noise_stays_within_reset_noise_scale() {
    for (name, scale) in [
        ("Hopper", 5e-3),
        ("Walker2d", 5e-3),
        ("Swimmer", 0.1),
        ("InvertedPendulum", 0.01),
        ("Humanoid", 1e-2),
        ("HumanoidStandup", 1e-2),
    ] {
        let mut e = env(name, 3);
        let qpos0 = e.mujoco().model().qpos0().to_vec();
        let mut widest: f64 = 0.0;
        for _ in 0..200 {
            let (qpos, qvel) = reset_state(&mut e);
            let offsets = qpos.iter().zip(&qpos0).map(|(q, q0)| q - q0).chain(qvel);
            for d in offsets {
                assert!(d.abs() <= scale, "{name}: offset {d} beyond ±{scale}");
                widest = widest.max(d.abs());
            }
        }
        assert!(
            widest > 0.9 * scale,
            "{name}: noise never came near ±{scale} ({widest})"
        );
    }
}

#[test]
fn normal_velocity_noise_has_reset_noise_scale_as_std() {
    for name in ["HalfCheetah", "InvertedDoublePendulum", "Ant"] {
        let mut e = env(name, 5);
        let qpos0 = e.mujoco().model().qpos0().to_vec();
        let (mut sum, mut sum_sq, mut n) = (0.0, 0.0, 0.0);
        for _ in 0..2000 {
            let (qpos, qvel) = reset_state(&mut e);
            for (q, q0) in qpos.iter().zip(&qpos0) {
                assert!((q - q0).abs() <= 0.1, "{name}: qpos offset beyond ±0.1");
            }
            for v in qvel {
                sum += v;
                sum_sq += v * v;
                n += 1.0;
            }
        }
        let mean = sum / n;
        let std = (sum_sq / n - mean * mean).sqrt();
        assert!(mean.abs() < 0.01, "{name}: qvel noise mean {mean}");
        assert!(
            (std - 0.1).abs() < 0.005,
            "{name}: qvel noise std {std}, want 0.1"
        );
    }
}

#[test]
fn reacher_draws_arm_and_goal_as_gymnasium() {
    let mut e = env("Reacher", 11);
    let qpos0 = e.mujoco().model().qpos0().to_vec();
    for _ in 0..500 {
        let (qpos, qvel) = reset_state(&mut e);
        for k in 0..2 {
            assert!((qpos[k] - qpos0[k]).abs() <= 0.1, "arm offset {}", qpos[k]);
            assert!(qvel[k].abs() <= 0.005, "arm velocity {}", qvel[k]);
        }
        assert!(
            qpos[2].hypot(qpos[3]) < 0.2,
            "goal {:?} outside the 0.2 disc",
            &qpos[2..]
        );
        assert_eq!(&qvel[2..], &[0.0, 0.0], "the goal does not move");
        // The observation carries the goal and fingertip − target.
        let obs = e.obs();
        assert_eq!(&obs[4..6], &qpos[2..4]);
    }
}

#[test]
fn zero_reset_noise_is_qpos0_and_rest() {
    for spec in builtin::all() {
        let options = EnvOptions {
            seed: 1,
            zero_reset_noise: true,
            ..EnvOptions::default()
        };
        let mut e = Env::new(spec.clone(), &options).expect("env");
        let qpos0 = e.mujoco().model().qpos0().to_vec();
        let (qpos, qvel) = reset_state(&mut e);
        assert_eq!(qpos, qpos0, "{}", spec.name);
        assert!(qvel.iter().all(|&v| v == 0.0), "{}", spec.name);
    }
}

#[test]
fn time_limit_truncates_without_terminating() {
    let options = EnvOptions {
        max_episode_len: Some(5),
        ..EnvOptions::default()
    };
    let mut e = Env::new(find_task("HalfCheetah").expect("task"), &options).expect("env");
    e.reset();
    let zero = vec![0.0; e.act_dim()];
    for t in 1..=5 {
        let step = e.step(&zero).expect("step");
        assert!(!step.terminated);
        assert_eq!(step.truncated, t == 5, "step {t}");
    }
}

#[test]
fn control_cost_uses_the_unclipped_action() {
    // MuJoCo's ctrlrange clamps the control, so physics is the same for 1 and 3; the cost is not.
    let run = |a: f64| {
        let options = EnvOptions {
            zero_reset_noise: true,
            ..EnvOptions::default()
        };
        let mut e = Env::new(find_task("HalfCheetah").expect("task"), &options).expect("env");
        e.reset();
        e.step(&[a; 6]).expect("step");
        (e.obs().to_vec(), e.reward_info().to_vec())
    };
    let (obs1, info1) = run(1.0);
    let (obs3, info3) = run(3.0);
    assert_eq!(obs1, obs3, "ctrlrange must clamp the control");
    assert_eq!(info1[1], ("reward_ctrl".to_string(), -0.1 * 6.0));
    assert_eq!(info3[1], ("reward_ctrl".to_string(), -0.1 * 54.0));
    assert_eq!(info1[0].0, "reward_forward");
}

#[test]
fn parameters_override_and_unknown_ones_are_refused() {
    use ParamValue::{Bool, Number, Range};
    let spec = find_task("Hopper").expect("task");
    let p = spec
        .resolve_params(&one("ctrl_cost_weight", Number(0.5)))
        .expect("valid override");
    assert_eq!(p.get("ctrl_cost_weight"), Some(Number(0.5)));
    assert_eq!(
        p.get("healthy_reward"),
        Some(Number(1.0)),
        "other defaults kept"
    );
    assert_eq!(p.0.len(), spec.params.0.len(), "every parameter resolved");

    let reacher = find_task("Reacher").expect("task");
    let msg = reacher
        .resolve_params(&one("healthy_z_range", Range(0.1, 0.2)))
        .expect_err("Reacher has no healthy_z_range")
        .to_string();
    assert!(
        msg.contains("healthy_z_range") && msg.contains("reward_dist_weight"),
        "{msg}"
    );
    let msg = spec
        .resolve_params(&one("healthy_z_rnge", Range(0.1, 0.2)))
        .expect_err("a misspelt name")
        .to_string();
    assert!(
        msg.contains("healthy_z_rnge") && msg.contains("healthy_z_range"),
        "{msg}"
    );

    for (name, bad) in [
        ("ctrl_cost_weight", Number(f64::NAN)),
        ("ctrl_cost_weight", Number(f64::INFINITY)),
        ("healthy_angle_range", Range(0.2, -0.2)),
        ("healthy_angle_range", Range(f64::NAN, 1.0)),
        ("reset_noise_scale", Number(-1.0)),
        // The wrong kind: a range where a number belongs, and so on.
        ("ctrl_cost_weight", Range(0.0, 1.0)),
        ("healthy_z_range", Number(1.0)),
        ("terminate_when_unhealthy", Number(1.0)),
        ("healthy_reward", Bool(true)),
        ("healthy_z_range", ParamValue::Text("high".into())),
        ("xml_file", Number(1.0)),
        ("xml_file", ParamValue::Text(" ".into())),
    ] {
        let err = spec
            .resolve_params(&one(name, bad.clone()))
            .expect_err(name);
        assert!(matches!(err, EnvError::Param(_)), "{name} = {bad}");
        assert!(err.to_string().contains(name), "{err}");
    }
}

/// Every parameter a task's parts, terms and rules read is one it declares, and every one it
/// declares is read: no built-in holds a parameter that does nothing (a task file that does is
/// refused).
#[test]
fn each_task_declares_exactly_the_parameters_it_reads() {
    for spec in builtin::all() {
        let mut declared: Vec<String> = spec.param_names().iter().map(|n| n.to_string()).collect();
        declared.sort();
        assert_eq!(spec.params_read(), declared, "{}", spec.name);
        Env::new(spec.clone(), &EnvOptions::default()).expect("every task builds");
    }
}

#[test]
fn overridden_healthy_reward_changes_the_reward() {
    let make = |healthy_reward| {
        let options = EnvOptions {
            zero_reset_noise: true,
            params: one("healthy_reward", ParamValue::Number(healthy_reward)),
            ..EnvOptions::default()
        };
        let mut e = Env::new(find_task("Hopper").expect("task"), &options).expect("env");
        e.reset();
        e.step(&[0.0; 3]).expect("step").reward
    };
    assert!((make(5.0) - make(1.0) - 4.0).abs() < 1e-12);
}

#[test]
fn pusher_places_the_object_away_from_the_goal_as_gymnasium() {
    let mut e = env("Pusher", 13);
    let qpos0 = e.mujoco().model().qpos0().to_vec();
    let mut seen_far = false;
    for _ in 0..500 {
        let (qpos, qvel) = reset_state(&mut e);
        let n = qpos.len();
        assert_eq!(&qpos[..n - 4], &qpos0[..n - 4], "the arm starts at qpos0");
        let (x, y) = (qpos[n - 4], qpos[n - 3]);
        assert!(
            (-0.3..0.0).contains(&x) && (-0.2..0.2).contains(&y),
            "object ({x}, {y})"
        );
        assert!(x.hypot(y) > 0.17, "object ({x}, {y}) too near the goal");
        seen_far |= x.hypot(y) > 0.3;
        assert_eq!(&qpos[n - 2..], &[0.0, 0.0], "the goal at the origin");
        let m = qvel.len();
        assert!(qvel[..m - 4].iter().all(|v| v.abs() <= 0.005));
        assert!(
            qvel[m - 4..].iter().all(|&v| v == 0.0),
            "object and goal at rest"
        );
    }
    assert!(seen_far, "the object's draw never reached the far corner");
}

#[test]
fn wrong_action_length_is_an_error_not_a_panic() {
    let mut e = env("Hopper", 0);
    e.reset();
    let err = e.step(&[0.0; 2]).expect_err("Hopper takes 3").to_string();
    assert!(
        err.contains("2 numbers") && err.contains("takes 3"),
        "{err}"
    );
}

#[test]
fn missing_model_file_says_to_run_setup() {
    let options = EnvOptions {
        assets: Some("/nonexistent".into()),
        ..EnvOptions::default()
    };
    let err = Env::new(find_task("Hopper").expect("task"), &options)
        .err()
        .expect("no model file");
    let msg = err.to_string();
    assert!(
        msg.contains("/nonexistent/hopper.xml") && msg.contains("scripts/setup.sh"),
        "{msg}"
    );
}

#[test]
fn an_unstable_simulation_ends_the_episode_truncated_on_finite_numbers() {
    // A reset state of ±1e8 blows the simulation up on the first step: MuJoCo flags a bad
    // qacc and resets itself (or the state overflows), which must not pass as a transition.
    for task in ["Hopper", "HalfCheetah", "InvertedDoublePendulum"] {
        let options = EnvOptions {
            seed: 3,
            params: one("reset_noise_scale", ParamValue::Number(1e8)),
            ..EnvOptions::default()
        };
        let mut e = Env::new(find_task(task).expect("task"), &options).expect("env");
        e.reset();
        let good = e.obs().to_vec();
        let step = e.step(&vec![0.5; e.act_dim()]).expect("step");
        assert!(step.unstable, "{task}: a 1e8 state is unstable");
        assert!(step.truncated && !step.terminated, "{task}: {step:?}");
        assert_eq!(step.reward, 0.0, "{task}");
        assert_eq!(e.obs(), &good[..], "{task}: the last good observation");
        assert!(e.reward_info().iter().all(|(_, v)| *v == 0.0));
        // The next episode is ordinary.
        let mut calm =
            Env::new(find_task(task).expect("task"), &EnvOptions::default()).expect("env");
        calm.reset();
        let step = calm.step(&vec![0.1; calm.act_dim()]).expect("step");
        assert!(!step.unstable && step.reward.is_finite(), "{task}");
    }
}

/// Humanoid's contact cost and HumanoidStandup's impact cost are clamped at 10 (the traces' random
/// actions never reach it, so a large weight forces it here).
#[test]
fn contact_costs_clamp_at_their_cost_range() {
    use ParamValue::{Number, Range};
    for (task, weight, range, key) in [
        (
            "Humanoid",
            "contact_cost_weight",
            "contact_cost_range",
            "reward_contact",
        ),
        (
            "HumanoidStandup",
            "impact_cost_weight",
            "impact_cost_range",
            "reward_impact",
        ),
    ] {
        let run = |unclamped: bool| {
            let mut params = one(weight, Number(1e3));
            if unclamped {
                params.set(range, Range(f64::NEG_INFINITY, f64::INFINITY));
            }
            let options = EnvOptions {
                params,
                zero_reset_noise: true,
                ..EnvOptions::default()
            };
            let mut e = Env::new(find_task(task).expect("task"), &options).expect("env");
            e.reset();
            let mut costs = Vec::new();
            for _ in 0..15 {
                let step = e.step(&vec![0.4; e.act_dim()]).expect("step");
                let (_, cost) = *e.reward_info().iter().find(|(k, _)| *k == key).expect(key);
                costs.push(cost);
                if step.terminated {
                    break;
                }
            }
            costs
        };
        let clamped = run(false);
        let free = run(true);
        assert!(clamped.iter().all(|&c| c >= -10.0), "{task}: {clamped:?}");
        assert!(
            clamped.contains(&-10.0),
            "{task}: the clamp never bound: {clamped:?}"
        );
        assert!(free.iter().any(|&c| c < -10.0), "{task}: {free:?}");
    }
}

/// docs/TASKS.md's table of the tasks has a row for every task of the table (a new task is
/// documented).
#[test]
fn docs_list_every_task() {
    let doc = std::fs::read_to_string(integration_tests::repo_root().join("docs/TASKS.md"))
        .expect("docs/TASKS.md");
    for spec in builtin::all() {
        assert!(
            doc.contains(&format!("\n| {} |", spec.name)),
            "docs/TASKS.md's task table has no row for {}",
            spec.name
        );
    }
}

/// docs/TASKS.md documents every top-level key and every kind of part, term, condition and reset
/// step of the task file format. The lists come from the parser's own "expected one of" errors,
/// so a new key or kind fails here until the reference has it.
#[test]
fn docs_document_every_task_file_key_and_kind() {
    let doc = std::fs::read_to_string(integration_tests::repo_root().join("docs/TASKS.md"))
        .expect("docs/TASKS.md");
    let base = builtin::text("Hopper").expect("built-in");
    let cases = [
        ("top-level keys", format!("bogus_key = 1\n{base}")),
        (
            "observation kinds",
            base.replacen("kind = \"qpos\"", "kind = \"bogus\"", 1),
        ),
        (
            "reward kinds",
            base.replacen("kind = \"velocity\"", "kind = \"bogus\"", 1),
        ),
        (
            "health conditions",
            base.replacen("kind = \"state_range\"", "kind = \"bogus\"", 1),
        ),
        (
            "reset steps",
            base.replacen("kind = \"noise\"", "kind = \"bogus\"", 1),
        ),
    ];
    for (what, text) in cases {
        let err = actor::task::TaskSpec::parse(&text, actor::task::Origin::Builtin)
            .expect_err(what)
            .to_string();
        let listed = err
            .split("expected one of")
            .nth(1)
            .unwrap_or_else(|| panic!("{what}: {err}"));
        let names: Vec<&str> = listed.split('`').skip(1).step_by(2).collect();
        assert!(names.len() >= 5, "{what}: {err}");
        for name in names {
            assert!(
                doc.contains(&format!("`{name}`")),
                "docs/TASKS.md does not document the {what} entry `{name}`"
            );
        }
    }
}

/// A task file is checked before anything runs: each mistake is one error naming the file, the
/// place and what exists instead.
#[test]
fn task_file_mistakes_are_errors_that_say_what_exists() {
    let dir = integration_tests::TempDir::new("task-file-errors");
    let good = integration_tests::write_hopper_task_file(dir.path());
    let text = std::fs::read_to_string(&good).expect("task file");
    let env = |text: &str| {
        let file = dir.path().join("t.toml");
        std::fs::write(&file, text).expect("write");
        actor::task::find_task(file.to_str().expect("utf8"))
            .and_then(|spec| Env::new(spec, &EnvOptions::default()))
            .map(|_| ())
    };
    env(&text).expect("the unchanged file is a task");
    let cases = [
        // (change, words the error must hold)
        (
            text.replace(
                "max_episode_steps = 1000",
                "max_episode_steps = 1000\nframe_skp = 1",
            ),
            vec!["unknown field `frame_skp`", "max_episode_steps"],
        ),
        (
            text.replace("kind = \"healthy\"", "kind = \"helthy\""),
            vec!["unknown variant `helthy`", "healthy"],
        ),
        (
            text.replace("of = { joint = \"rootx\" }", "of = { joint = \"root_x\" }"),
            vec![
                "reward[0]",
                "no joint named 'root_x'",
                "rootx, rootz, rooty",
            ],
        ),
        (
            text.replace("weight = \"ctrl_cost_weight\"", "weight = \"ctrl_weight\""),
            vec!["reward[2]", "ctrl_weight", "does not declare"],
        ),
        (
            text.replace(
                "scale = \"reset_noise_scale\"",
                "scale = \"healthy_z_range\"",
            ),
            vec!["reset[0]", "healthy_z_range", "as a number"],
        ),
        (
            text.replace("models/hopper.xml", "models/hoper.xml"),
            vec!["xml_file = \"models/hoper.xml\"", "no file"],
        ),
        (
            text.replace("start = 1", "start = 99"),
            vec!["observation[0]", "99"],
        ),
        (text.replace("clip = 10.0", "clip = -1.0"), vec!["-1"]),
        (
            text.replace(
                "ctrl_cost_weight = 1e-3",
                "ctrl_cost_weight = 1e-3\nunused = 2.0",
            ),
            vec!["unused", "no part, term or rule names it"],
        ),
    ];
    for (changed, words) in cases {
        assert_ne!(changed, text, "the change {words:?} did not apply");
        let err = env(&changed).expect_err("a mistake").to_string();
        assert!(err.contains("t.toml"), "names the file: {err}");
        for w in words {
            assert!(err.contains(w), "{w:?} missing from: {err}");
        }
    }
    std::fs::write(
        dir.path().join("models/hopper.xml"),
        "<mujoco><body></mujoco>",
    )
    .expect("write");
    let err = env(&text).expect_err("a model MuJoCo refuses").to_string();
    assert!(
        err.contains("MuJoCo refuses") && err.contains("XML"),
        "{err}"
    );
}

/// Gymnasium's keywords as task parameters are checked as Gymnasium's constructor would fail:
/// a frame_skip that is no whole number ≥ 1, an xml_file that does not exist, a main_body the
/// model lacks; each an error naming it.
#[test]
fn gymnasium_keywords_are_checked() {
    let env = |task: &str, name: &str, value: ParamValue| {
        let options = EnvOptions {
            params: one(name, value),
            ..EnvOptions::default()
        };
        Env::new(find_task(task).expect("task"), &options).map(|_| ())
    };
    for bad in [0.0, 2.5, -1.0] {
        let err = env("Hopper", "frame_skip", ParamValue::Number(bad)).expect_err("frame_skip");
        assert!(err.to_string().contains("frame_skip"), "{err}");
    }
    let err = env(
        "Hopper",
        "xml_file",
        ParamValue::Text("/no/such/hopper.xml".into()),
    )
    .expect_err("xml_file");
    assert!(err.to_string().contains("/no/such/hopper.xml"), "{err}");
    let err = env("Ant", "main_body", ParamValue::Text("thorax".into())).expect_err("main_body");
    assert!(
        err.to_string().contains("no body named 'thorax'") && err.to_string().contains("torso"),
        "{err}"
    );
    let err = env(
        "Hopper",
        "exclude_current_positions_from_observation",
        ParamValue::Number(1.0),
    )
    .expect_err("a switch");
    assert!(matches!(err, EnvError::Param(_)), "{err}");
    // Positions back in: Hopper's x, Ant's x and y.
    for (task, more) in [
        ("Hopper", 1),
        ("Ant", 2),
        ("Swimmer", 2),
        ("HalfCheetah", 1),
    ] {
        let base = Env::new(find_task(task).expect("task"), &EnvOptions::default()).expect("env");
        let options = EnvOptions {
            params: one(
                "exclude_current_positions_from_observation",
                ParamValue::Bool(false),
            ),
            ..EnvOptions::default()
        };
        let with = Env::new(find_task(task).expect("task"), &options).expect("env");
        assert_eq!(with.obs_dim(), base.obs_dim() + more, "{task}");
    }
}

/// A per-episode command: drawn at each reset in its range from the task's seeded RNG, observed,
/// and tracked as weight × exp(−(v − command)² / σ).
#[test]
fn a_commanded_velocity_is_drawn_observed_and_tracked() {
    let dir = integration_tests::TempDir::new("task-command");
    let file = integration_tests::write_hopper_task_file(dir.path());
    let mut text = std::fs::read_to_string(&file).expect("task");
    text.push_str(
        "\n[[command]]\nname = \"vx\"\nrange = [0.5, 1.5]\n\
         \n[[observation]]\nkind = \"command\"\n\
         \n[[reward]]\nkind = \"tracking\"\nname = \"track\"\nof = { joint = \"rootx\" }\n\
         command = \"vx\"\nsigma = 0.25\nweight = 2.0\n",
    );
    std::fs::write(&file, &text).expect("write");
    let spec = find_task(file.to_str().expect("utf8")).expect("a task");
    let options = |seed| EnvOptions {
        seed,
        ..EnvOptions::default()
    };
    let mut env = Env::new(spec.clone(), &options(3)).expect("env");
    let mut commands = Vec::new();
    for _ in 0..5 {
        let obs = env.reset().to_vec();
        let c = env.command()[0];
        assert!((0.5..1.5).contains(&c), "{c}");
        assert_eq!(*obs.last().expect("obs"), c, "the command is observed last");
        commands.push(c);
        let before = env.mujoco().qpos()[0];
        env.step(&[0.3, -0.2, 0.1]).expect("step");
        let v = (env.mujoco().qpos()[0] - before) / env.dt();
        let (_, track) = env
            .reward_info()
            .iter()
            .find(|(n, _)| n == "track")
            .expect("the term")
            .clone();
        let want = 2.0 * (-((v - c) * (v - c)) / 0.25).exp();
        assert!((track - want).abs() < 1e-12, "{track} vs {want}");
    }
    assert!(commands.windows(2).all(|w| w[0] != w[1]), "{commands:?}");
    let mut again = Env::new(spec, &options(3)).expect("env");
    again.reset();
    assert_eq!(
        again.command()[0],
        commands[0],
        "the seed repeats the command"
    );
    // A tracking term of a command that does not exist is refused, naming the commands.
    std::fs::write(&file, text.replace("command = \"vx\"", "command = \"vy\"")).expect("write");
    let err = find_task(file.to_str().expect("utf8"))
        .expect_err("no vy")
        .to_string();
    assert!(
        err.contains("no [[command]] named vy") && err.contains("vx"),
        "{err}"
    );
}

/// Steps `env` `n` times with actions drawn from `seed`, resetting when an episode ends; every
/// observation, reward and flag, as bits.
fn trajectory(env: &mut Env, n: usize, seed: u64) -> Vec<u64> {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let (low, high) = env.action_bounds();
    let (low, high) = (low.to_vec(), high.to_vec());
    let mut out = Vec::new();
    for _ in 0..n {
        let action: Vec<f64> = low
            .iter()
            .zip(&high)
            .map(|(l, h)| l + (h - l) * rng.random::<f64>())
            .collect();
        let step = env.step(&action).expect("step");
        out.extend(env.obs().iter().map(|o| o.to_bits()));
        out.extend([
            step.reward.to_bits(),
            step.terminated as u64,
            step.truncated as u64,
        ]);
        if step.terminated || step.truncated {
            out.extend(env.reset().iter().map(|o| o.to_bits()));
        }
    }
    out
}

#[test]
fn a_saved_episode_continues_bit_for_bit_in_another_environment() {
    let root = integration_tests::repo_root();
    let mut tasks: Vec<_> = builtin::all().to_vec();
    for file in ["cheetah_run.toml", "walker_walk.toml", "dog_forward.toml"] {
        let path = root.join("examples/tasks").join(file);
        tasks.push(find_task(path.to_str().expect("utf8")).expect("task file"));
    }
    for spec in &tasks {
        // Short episodes, so the continuation crosses resets (their noise, commands and model
        // fields come from the saved generator).
        let options = |seed| EnvOptions {
            seed,
            max_episode_len: Some(40),
            ..EnvOptions::default()
        };
        let task = spec.gym_id();
        let mut a = Env::new(spec.clone(), &options(7)).expect("env");
        a.reset();
        trajectory(&mut a, 57, 1);
        let saved = a.save_state();
        let want = trajectory(&mut a, 150, 2);
        let mut b = Env::new(spec.clone(), &options(99)).expect("env");
        b.reset();
        trajectory(&mut b, 13, 3);
        b.restore_state(&saved).expect("restore");
        assert_eq!(trajectory(&mut b, 150, 2), want, "{task}");
    }
}

/// `transform`, `scale` and `clip` on any part: each number of the part is f(x) × scale, clamped,
/// against the same task without them (hand computation on the same seeded states); a scale
/// may name a parameter, and the kind still refuses keys it does not have.
#[test]
fn every_part_takes_a_transform_a_scale_and_a_clip() {
    let dir = integration_tests::TempDir::new("part-transform");
    let plain_file = integration_tests::write_hopper_task_file(dir.path());
    let plain_text = std::fs::read_to_string(&plain_file).expect("task file");
    let qvel = "kind = \"qvel\"\nclip = 10.0";
    assert!(
        plain_text.contains(qvel),
        "the Hopper file's qvel part changed"
    );
    let load = |name: &str, text: &str| {
        let file = dir.path().join(name);
        std::fs::write(&file, text).expect("write");
        actor::task::find_task(file.to_str().expect("utf8"))
            .and_then(|spec| Env::new(spec, &EnvOptions::default()))
    };
    assert!(
        plain_text.contains("[params]\n"),
        "the Hopper file declares parameters"
    );
    type Expected = fn(f64) -> f64;
    let cases: [(&str, Expected); 2] = [
        ("transform = \"arcsinh\"\nscale = 0.5\nclip = 0.3", |x| {
            (x.asinh() * 0.5).clamp(-0.3, 0.3)
        }),
        ("transform = \"tanh\"\nscale = \"qvel_scale\"", |x| {
            x.tanh() * -2.0
        }),
    ];
    for (keys, f) in cases {
        let mut text = plain_text.replace(qvel, &format!("kind = \"qvel\"\n{keys}"));
        if keys.contains("qvel_scale") {
            text = text.replacen("[params]\n", "[params]\nqvel_scale = -2.0\n", 1);
        }
        let mut env = load("t.toml", &text).unwrap_or_else(|e| panic!("{keys}: {e}"));
        let mut plain = load("plain.toml", &plain_text).expect("the plain file");
        let (a, b) = (plain.reset().to_vec(), env.reset().to_vec());
        let mut pairs = vec![(a, b)];
        for _ in 0..50 {
            let action = [0.7, -0.4, 0.9];
            plain.step(&action).expect("step");
            env.step(&action).expect("step");
            pairs.push((plain.obs().to_vec(), env.obs().to_vec()));
        }
        // Hopper: qpos[1:] (5), then qvel (6); this file's keys replace the plain one's clip.
        for (a, b) in &pairs {
            assert_eq!(a[..5], b[..5], "{keys}: qpos untouched");
            // Where the plain file's clip at ±10 cut a number, the raw one is not known here.
            for (x, y) in a[5..].iter().zip(&b[5..]).filter(|(x, _)| x.abs() < 10.0) {
                assert_eq!(f(*x).to_bits(), y.to_bits(), "{keys}: {x} became {y}");
            }
        }
    }
    let wrong = [
        ("transform = \"arcsin\"", "unknown variant `arcsin`"),
        ("dims = 2", "unknown field `dims`"),
        ("scale = \"no_such\"", "no_such"),
    ];
    for (keys, words) in wrong {
        let text = plain_text.replace(qvel, &format!("kind = \"qvel\"\n{keys}"));
        let err = load("bad.toml", &text)
            .err()
            .unwrap_or_else(|| panic!("{keys} accepted"));
        assert!(err.to_string().contains(words), "{keys}: {err}");
    }
}

/// `act` observes actuator activations: a filter's and an integrator's after each step equal
/// Euler's update by hand (act + h·(ctrl − act)/τ, act + h·ctrl), and an actuator without
/// activation dynamics is refused by name.
#[test]
fn act_observes_activations_as_euler_integrates_them() {
    let dir = integration_tests::TempDir::new("act-kind");
    std::fs::write(
        dir.path().join("act.xml"),
        r#"<mujoco>
  <option timestep="0.01"/>
  <worldbody>
    <body name="b"><joint name="j" type="slide" axis="1 0 0"/><geom type="sphere" size="0.1" mass="1"/></body>
  </worldbody>
  <actuator>
    <motor name="m" joint="j"/>
    <general name="f" joint="j" dyntype="filter" dynprm="0.5"/>
    <general name="i" joint="j" dyntype="integrator"/>
  </actuator>
</mujoco>"#,
    )
    .expect("model");
    let task = |observe: &str| {
        format!(
            "name = \"Act\"\nmodel = \"act.xml\"\nframe_skip = 1\nmax_episode_steps = 100\n\n\
             [[observation]]\n{observe}\n\n[[reward]]\nkind = \"constant\"\nname = \"alive\"\nvalue = 1.0\n"
        )
    };
    let load = |text: String| {
        let file = dir.path().join("act.toml");
        std::fs::write(&file, text).expect("task file");
        actor::task::find_task(file.to_str().expect("utf8"))
            .and_then(|spec| Env::new(spec, &EnvOptions::default()))
    };
    let mut all = load(task("kind = \"act\"")).expect("act of all");
    let mut one = load(task("kind = \"act\"\nactuators = [\"i\"]")).expect("act of one");
    assert_eq!(all.reset(), [0.0, 0.0]);
    assert_eq!(one.reset(), [0.0]);
    let (h, tau) = (0.01, 0.5);
    let (mut f, mut i) = (0.0f64, 0.0f64);
    for k in 0..20 {
        let ctrl = [0.3, 1.0 - 0.1 * k as f64, 0.5];
        all.step(&ctrl).expect("step");
        one.step(&ctrl).expect("step");
        f += h * (ctrl[1] - f) / tau;
        i += h * ctrl[2];
        let (got_f, got_i) = (all.obs()[0], all.obs()[1]);
        assert!(
            (got_f - f).abs() < 1e-12 && (got_i - i).abs() < 1e-12,
            "step {k}: {got_f} {got_i} against {f} {i}"
        );
        assert_eq!(one.obs(), [got_i]);
    }
    let err = load(task("kind = \"act\"\nactuators = [\"m\"]"))
        .err()
        .expect("a motor has no act");
    assert!(
        err.to_string().contains("actuator 'm' has no activation"),
        "{err}"
    );
}
