//! Task behaviour beyond the recorded traces: names, parameters, reset noise and seeding.

use actor::task::{Env, EnvError, EnvOptions, TASKS, TaskParams, find_task};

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
    for t in &TASKS {
        assert!(err.contains(t.name), "error should list {}: {err}", t.name);
    }
}

#[test]
fn dimensions_and_time_limits_are_gymnasiums() {
    // (obs, act, dt, max_episode_steps, action bound) from Gymnasium 1.4.0's v5 tasks.
    let expected = [
        ("Hopper", 11, 3, 0.008, 1000, 1.0),
        ("HalfCheetah", 17, 6, 0.05, 1000, 1.0),
        ("Walker2d", 17, 6, 0.008, 1000, 1.0),
        ("Swimmer", 8, 2, 0.04, 1000, 1.0),
        ("Reacher", 10, 2, 0.02, 50, 1.0),
        ("InvertedPendulum", 4, 1, 0.04, 1000, 3.0),
        ("InvertedDoublePendulum", 9, 1, 0.05, 1000, 1.0),
    ];
    for (name, obs, act, dt, limit, bound) in expected {
        let mut e = env(name, 0);
        assert_eq!(e.reset().len(), obs, "{name} obs");
        assert_eq!(e.act_dim(), act, "{name} act");
        assert!((e.dt() - dt).abs() < 1e-12, "{name} dt {}", e.dt());
        assert_eq!(e.max_episode_len(), limit, "{name} limit");
        let (low, high) = e.action_bounds();
        assert!(
            low.iter().all(|&l| l == -bound) && high.iter().all(|&h| h == bound),
            "{name}"
        );
    }
}

#[test]
fn same_seed_repeats_and_different_seeds_differ() {
    for spec in &TASKS {
        let (mut a, mut b, mut c) = (env(spec.name, 7), env(spec.name, 7), env(spec.name, 8));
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
    for name in ["HalfCheetah", "InvertedDoublePendulum"] {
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
    for spec in &TASKS {
        let options = EnvOptions {
            seed: 1,
            zero_reset_noise: true,
            ..EnvOptions::default()
        };
        let mut e = Env::new(spec, &options).expect("env");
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
    assert_eq!(info1[1], ("reward_ctrl", -0.1 * 6.0));
    assert_eq!(info3[1], ("reward_ctrl", -0.1 * 54.0));
    assert_eq!(info1[0].0, "reward_forward");
}

#[test]
fn parameters_override_and_unknown_ones_are_refused() {
    let spec = find_task("Hopper").expect("task");
    let overrides = TaskParams {
        ctrl_cost_weight: Some(0.5),
        ..TaskParams::default()
    };
    let p = spec.resolve_params(&overrides).expect("valid override");
    assert_eq!(p.ctrl_cost_weight, Some(0.5));
    assert_eq!(p.healthy_reward, Some(1.0), "other defaults kept");

    let reacher = find_task("Reacher").expect("task");
    let bad = TaskParams {
        healthy_z_range: Some((0.1, 0.2)),
        ..TaskParams::default()
    };
    let err = reacher
        .resolve_params(&bad)
        .expect_err("Reacher has no healthy_z_range");
    let msg = err.to_string();
    assert!(
        msg.contains("healthy_z_range") && msg.contains("reward_dist_weight"),
        "{msg}"
    );

    let nan = TaskParams {
        ctrl_cost_weight: Some(f64::NAN),
        ..TaskParams::default()
    };
    assert!(matches!(spec.resolve_params(&nan), Err(EnvError::Param(_))));
    let inverted = TaskParams {
        healthy_angle_range: Some((0.2, -0.2)),
        ..TaskParams::default()
    };
    assert!(matches!(
        spec.resolve_params(&inverted),
        Err(EnvError::Param(_))
    ));
    let negative = TaskParams {
        reset_noise_scale: Some(-1.0),
        ..TaskParams::default()
    };
    assert!(matches!(
        spec.resolve_params(&negative),
        Err(EnvError::Param(_))
    ));
}

#[test]
fn overridden_healthy_reward_changes_the_reward() {
    let make = |healthy_reward| {
        let params = TaskParams {
            healthy_reward: Some(healthy_reward),
            ..TaskParams::default()
        };
        let options = EnvOptions {
            zero_reset_noise: true,
            params,
            ..EnvOptions::default()
        };
        let mut e = Env::new(find_task("Hopper").expect("task"), &options).expect("env");
        e.reset();
        e.step(&[0.0; 3]).expect("step").reward
    };
    assert!((make(5.0) - make(1.0) - 4.0).abs() < 1e-12);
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
        let params = TaskParams {
            reset_noise_scale: Some(1e8),
            ..TaskParams::default()
        };
        let options = EnvOptions {
            seed: 3,
            params,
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
