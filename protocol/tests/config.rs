//! Every validation rule of PpoConfig, the file + --set resolution, and the shipped configs.

use std::path::Path;

use protocol::config::ParamValue::Number;
use protocol::config::{AdvantageCalc, ConfigError, PpoConfig};

fn invalid(sets: &[&str]) -> String {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    match PpoConfig::load(None, &sets) {
        Ok(c) => panic!("{sets:?} was accepted: {c:?}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn each_out_of_range_value_is_rejected_naming_its_key() {
    let cases: &[(&[&str], &str)] = &[
        (&["batch_size=0"], "batch_size"),
        (&["policy_hidden=[]"], "policy_hidden"),
        (&["policy_hidden=[64, 0]"], "policy_hidden"),
        (
            &["value_hidden=[1, 1, 1, 1, 1, 1, 1, 1, 1]"],
            "value_hidden",
        ),
        (&["value_hidden=[5000]"], "value_hidden"),
        (&["batch_size=4096", "rollout_len=2048"], "batch_size"),
        (&["gamma=0"], "gamma"),
        (&["gamma=1.01"], "gamma"),
        (&["gamma=nan"], "gamma"),
        (&["gae_lambda=-0.1"], "gae_lambda"),
        (&["gae_lambda=1.5"], "gae_lambda"),
        (&["clip=0"], "clip"),
        (&["clip=-0.2"], "clip"),
        (&["lr=0"], "lr"),
        (&["lr=-1e-3"], "lr"),
        (&["lr=nan"], "lr"),
        (&["lr=1e-4", "min_lr=1e-3"], "min_lr"),
        (&["min_lr=-1"], "min_lr"),
        (&["std_start=0"], "std_start"),
        (&["std_start=inf"], "std_start"),
        (&["std_end=-0.1"], "std_end"),
        (&["max_grad=0"], "max_grad"),
        (&["max_kl_divergence=0"], "max_kl_divergence"),
        (&["max_kl_divergence=nan"], "max_kl_divergence"),
        (&["ent_coeff=-0.01"], "ent_coeff"),
        (&["ent_coeff=nan"], "ent_coeff"),
        (&["n_updates_per_iteration=0"], "n_updates_per_iteration"),
        (&["rollout_len=0"], "rollout_len"),
        (
            &["total_timesteps=100", "rollout_len=2048"],
            "total_timesteps",
        ),
        (&["max_episode_len=0"], "max_episode_len"),
        (&["task=\"\""], "task"),
    ];
    for (sets, key) in cases {
        let msg = invalid(sets);
        assert!(msg.starts_with(&format!("{key} = ")), "{sets:?}: {msg}");
        assert!(
            msg.contains("must"),
            "{sets:?}: message should say what is allowed: {msg}"
        );
    }
}

#[test]
fn unknown_keys_wrong_types_and_unknown_advantage_calc_are_rejected() {
    let msg = invalid(&["learning_rate=1e-3"]);
    assert!(msg.contains("learning_rate"), "{msg}");
    let msg = invalid(&["rollout_len=\"long\""]);
    assert!(
        msg.contains("rollout_len") || msg.contains("integer"),
        "{msg}"
    );
    let msg = invalid(&["advantage_calc=td"]);
    assert!(
        msg.contains("td") && msg.contains("classic") && msg.contains("gae"),
        "{msg}"
    );
    let msg = invalid(&["reward_norm_reset=\"truncation\""]);
    assert!(
        msg.contains("truncation") && msg.contains("episode") && msg.contains("termination"),
        "{msg}"
    );
    let msg = invalid(&["lease_s=0.1"]);
    assert!(msg.contains("lease_s"), "{msg}");
    let ok = PpoConfig::load(None, &["reward_norm_reset=\"termination\"".into()]).expect("valid");
    assert_eq!(
        ok.reward_norm_reset,
        protocol::config::RewardNormReset::Termination
    );
    // Task parameter names, and which kind each takes, are the task's to check
    // (tests/tests/tasks.rs); a value that is none of the kinds is refused here.
    let msg = invalid(&["task_params.healthy_z_range={ low = 1 }"]);
    assert!(
        msg.contains("a number, true/false, a range [low, high] or a string"),
        "{msg}"
    );
    let text = PpoConfig::load(None, &["task_params.xml_file=\"my.xml\"".into()]).expect("valid");
    assert_eq!(
        text.task_params.get("xml_file"),
        Some(protocol::config::ParamValue::Text("my.xml".into()))
    );
    let msg = invalid(&["task_params.healthy_z_range=[1, 2, 3]"]);
    assert!(msg.contains("two numbers"), "{msg}");
    assert!(matches!(
        PpoConfig::load(None, &["lr".into()]),
        Err(ConfigError::SetSyntax(_))
    ));
}

#[test]
fn batch_size_is_free_when_batchify_is_off() {
    let c = PpoConfig::load(None, &["batchify=false".into(), "batch_size=999999".into()])
        .expect("valid");
    assert!(!c.batchify);
}

#[test]
fn sets_override_the_file_and_reach_tables() {
    let dir = std::env::temp_dir().join(format!("ppo-config-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let file = dir.join("c.toml");
    std::fs::write(
        &file,
        "lr = 1e-3\nrollout_len = 1024\n[task_params]\nctrl_cost_weight = 0.5\n",
    )
    .expect("write");
    let sets = vec![
        "lr=2e-3".to_string(),
        "task=Walker2d".to_string(),
        "advantage_calc=\"classic\"".to_string(),
        "task_params.healthy_reward=2".to_string(),
        "max_kl_divergence=inf".to_string(),
    ];
    let c = PpoConfig::load(Some(&file), &sets).expect("valid");
    assert_eq!(
        (c.lr, c.rollout_len, c.task.as_str()),
        (2e-3, 1024, "Walker2d")
    );
    assert_eq!(c.advantage_calc, AdvantageCalc::Classic);
    assert_eq!(c.task_params.get("ctrl_cost_weight"), Some(Number(0.5)));
    assert_eq!(c.task_params.get("healthy_reward"), Some(Number(2.0)));
    assert!(c.max_kl_divergence.is_infinite());
    // The resolved config round-trips through TOML (it is written to the run dir).
    assert_eq!(PpoConfig::from_toml(&c.to_toml()).expect("round trip"), c);
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn missing_and_broken_files_are_clear_errors() {
    let msg = PpoConfig::load(Some(Path::new("/nonexistent/c.toml")), &[])
        .expect_err("missing")
        .to_string();
    assert!(msg.contains("/nonexistent/c.toml"), "{msg}");
    let dir = std::env::temp_dir().join(format!("ppo-config-broken-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let file = dir.join("broken.toml");
    std::fs::write(&file, "lr = = 3\n").expect("write");
    let msg = PpoConfig::load(Some(&file), &[])
        .expect_err("broken")
        .to_string();
    assert!(msg.contains("broken.toml"), "{msg}");
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn shipped_configs_load_and_say_what_the_report_says() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let load = |name: &str| {
        PpoConfig::load(Some(&root.join(name)), &[]).unwrap_or_else(|e| panic!("{name}: {e}"))
    };
    // The file's keys are the built-in defaults (seen through a task without a table of its own;
    // the file's own task, Hopper, has one).
    let reacher = ["task=Reacher".to_string()];
    let default = PpoConfig::load(Some(&root.join("default.toml")), &reacher).expect("default");
    assert_eq!(
        default,
        PpoConfig {
            task: "Reacher".into(),
            ..PpoConfig::default()
        },
        "configs/default.toml must equal the built-in defaults"
    );
    let hopper = load("default.toml");
    assert_eq!(
        (hopper.gamma, hopper.gae_lambda),
        (0.995, 0.97),
        "Hopper's table"
    );
    // Its per-task tables are part of the built-in default too.
    for task in [
        "Hopper",
        "Swimmer",
        "HalfCheetah",
        "InvertedDoublePendulum",
        "Walker2d",
    ] {
        let sets = [format!("task={task}")];
        let from_file = PpoConfig::load(Some(&root.join("default.toml")), &sets).expect(task);
        assert_eq!(
            PpoConfig::load(None, &sets).expect(task),
            from_file,
            "{task}"
        );
    }
    let swimmer = PpoConfig::load(None, &["task=Swimmer".to_string()]).expect("swimmer");
    assert_eq!(swimmer.gamma, 0.9999);
    let paper = load("paper.toml");
    assert_eq!(
        (
            paper.rollout_len,
            paper.lr,
            paper.min_lr,
            paper.n_updates_per_iteration
        ),
        (2048, 3e-4, 3e-4, 10)
    );
    assert_eq!(
        (
            paper.batchify,
            paper.batch_size,
            paper.gamma,
            paper.gae_lambda
        ),
        (true, 64, 0.99, 0.95)
    );
    assert_eq!(
        (paper.learn_std, paper.tanh_acts, paper.clip),
        (true, true, 0.2)
    );
    let opt = load("optimized.toml");
    assert_eq!(
        (
            opt.rollout_len,
            opt.lr,
            opt.min_lr,
            opt.n_updates_per_iteration
        ),
        (4096, 5e-3, 1e-4, 10)
    );
    assert_eq!(
        (opt.batchify, opt.gamma, opt.gae_lambda),
        (false, 0.99, 0.98)
    );
    assert_eq!(
        (
            opt.learn_std,
            opt.std_start,
            opt.std_end,
            opt.tanh_acts,
            opt.clip
        ),
        (false, 0.25, 0.01, false, 0.2)
    );
}

#[test]
fn schedules_run_linearly_from_start_to_end() {
    let c = PpoConfig::load(
        None,
        &[
            "total_timesteps=10240".into(),
            "rollout_len=1024".into(),
            "lr=1e-3".into(),
            "min_lr=1e-4".into(),
            "learn_std=false".into(),
            "std_start=0.5".into(),
            "std_end=0.1".into(),
        ],
    )
    .expect("valid");
    assert_eq!(c.iterations(), 10);
    // Iteration i of 10 gets start + (end − start) · i / 10.
    assert!((c.lr_at(0) - 1e-3).abs() < 1e-12 && (c.lr_at(9) - (1e-3 - 9e-4 * 0.9)).abs() < 1e-12);
    assert!((c.std_at(0) - 0.5).abs() < 1e-12 && (c.std_at(9) - (0.5 - 0.4 * 0.9)).abs() < 1e-12);
    assert!((c.lr_at(3) - (1e-3 + (1e-4 - 1e-3) * 0.3)).abs() < 1e-12);
    assert!(
        (c.lr_at(10) - 1e-4).abs() < 1e-12,
        "reached when the run ends"
    );
}

#[test]
fn per_task_tables_apply_to_their_task_only_and_sets_still_win() {
    let dir = std::env::temp_dir().join(format!("ppo-config-per-task-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let file = dir.join("c.toml");
    std::fs::write(
        &file,
        "lr = 1e-3\n[task_params]\nctrl_cost_weight = 0.5\n\
         [per_task.Swimmer]\ngamma = 0.9999\nlr = 2e-3\n\
         [per_task.Swimmer.task_params]\nforward_reward_weight = 2.0\n\
         [per_task.hopper-v5]\nclip = 0.1\n",
    )
    .expect("write");
    let load = |sets: &[&str]| {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        PpoConfig::load(Some(&file), &sets)
    };
    let swimmer = load(&["task=swimmer-v5"]).expect("valid");
    assert_eq!(
        (swimmer.gamma, swimmer.lr, swimmer.clip),
        (0.9999, 2e-3, 0.2)
    );
    // Tables merge key by key: the file's ctrl_cost_weight stays.
    assert_eq!(
        swimmer.task_params.get("ctrl_cost_weight"),
        Some(Number(0.5))
    );
    assert_eq!(
        swimmer.task_params.get("forward_reward_weight"),
        Some(Number(2.0))
    );
    let hopper = load(&["task=Hopper"]).expect("valid");
    assert_eq!((hopper.gamma, hopper.lr, hopper.clip), (0.99, 1e-3, 0.1));
    let walker = load(&["task=Walker2d"]).expect("valid");
    assert_eq!((walker.gamma, walker.lr, walker.clip), (0.99, 1e-3, 0.2));
    assert_eq!(walker.task_params.get("forward_reward_weight"), None);
    let set_wins = load(&["task=Swimmer", "gamma=0.98"]).expect("valid");
    assert_eq!((set_wins.gamma, set_wins.lr), (0.98, 2e-3));
    let names = std::cell::RefCell::new(Vec::new());
    PpoConfig::load_checking_tasks(Some(&file), &[], &|name, config| {
        names.borrow_mut().push(format!("{name} {}", config.gamma));
        Ok(())
    })
    .expect("valid");
    // Each table is checked with the config it resolves to.
    assert_eq!(names.into_inner(), ["Swimmer 0.9999", "hopper-v5 0.99"]);
    let refused = PpoConfig::load_checking_tasks(Some(&file), &[], &|name, _| {
        if name == "Swimmer" {
            Err("names no task: no such task".into())
        } else {
            Ok(())
        }
    })
    .expect_err("a table naming no task")
    .to_string();
    assert!(
        refused.contains("[per_task.Swimmer] names no task: no such task"),
        "{refused}"
    );
    // The written config has no per_task table: it is the resolved config of one run.
    assert!(!swimmer.to_toml().contains("per_task"));
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn every_per_task_table_is_checked_even_for_other_tasks() {
    let dir = std::env::temp_dir().join(format!("ppo-config-per-task-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let check = |body: &str, want: &str| {
        let file = dir.join("bad.toml");
        std::fs::write(&file, body).expect("write");
        let msg = PpoConfig::load(Some(&file), &["task=Hopper".to_string()])
            .expect_err(body)
            .to_string();
        assert!(msg.contains(want), "{body:?}: {msg}");
    };
    check("[per_task.Swimmer]\nlerning_rate = 1\n", "per_task.Swimmer");
    check("[per_task.Swimmer]\ngamma = 2.0\n", "gamma");
    check("[per_task.Swimmer]\ngamma = \"high\"\n", "per_task.Swimmer");
    check("per_task = 3\n", "[per_task.Swimmer]");
    check("[per_task]\nSwimmer = 3\n", "per_task.Swimmer");
    check(
        "[per_task.Swimmer]\ntask = \"Hopper\"\n",
        "may not set `task`",
    );
    std::fs::remove_dir_all(&dir).expect("cleanup");
}

#[test]
fn the_adaptive_lr_divides_multiplies_or_keeps_within_its_bounds() {
    let c = PpoConfig::load(None, &["target_kl=0.01".into(), "min_lr=1e-5".into()]).expect("valid");
    assert_eq!(c.adapt_lr(3e-4, 0.021), 3e-4 / 1.5);
    assert_eq!(c.adapt_lr(3e-4, 0.0049), 3e-4 * 1.5);
    assert_eq!(c.adapt_lr(3e-4, 0.01), 3e-4);
    assert_eq!(
        c.adapt_lr(3e-4, f64::NAN),
        3e-4,
        "an iteration without a KL keeps it"
    );
    assert_eq!(c.adapt_lr(1.2e-5, 1.0), 1e-5, "min_lr is the floor");
    assert_eq!(c.adapt_lr(9e-3, 0.0), 1e-2, "1e-2 is the ceiling");
    let d = PpoConfig::default();
    assert_eq!(d.adapt_lr(1.2e-6, 1.0), 1e-6, "1e-6 without min_lr");
    for bad in [
        "target_kl=0",
        "target_kl=inf",
        "max_wall_s=0",
        "obs_norm_window=0.5",
        "score_thresholds=[1, inf]",
        "lr_schedule=\"cosine\"",
    ] {
        assert!(PpoConfig::load(None, &[bad.into()]).is_err(), "{bad}");
    }
}
