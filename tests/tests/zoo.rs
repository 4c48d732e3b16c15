//! `up --zoo`: rl-baselines3-zoo 2.9.2's own hyperparams/ppo.yml (its wheel from PyPI, pinned by
//! hash) read for every MuJoCo entry it has, each resolved config checked key by key against what
//! SB3's PPO runs with that entry (the entry's values, SB3's defaults for the rest); and what the
//! mapping cannot honour is refused by name.

use std::path::{Path, PathBuf};
use std::process::Command;

use integration_tests::{TempDir, bin, repo_root};

/// The zoo's ppo.yml, extracted from its pinned wheel once under target/.
fn zoo_file() -> PathBuf {
    static FETCHING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = FETCHING.lock().unwrap_or_else(|e| e.into_inner());
    let dir = repo_root().join("target/test-venvs/zoo");
    let yml = dir.join("ppo.yml");
    if yml.is_file() {
        return yml;
    }
    std::fs::create_dir_all(&dir).expect("dir");
    let out = Command::new("python3")
        .args([
            "-m",
            "pip",
            "download",
            "--quiet",
            "--no-deps",
            "--require-hashes",
            "-r",
        ])
        .arg(repo_root().join("tests/zoo/requirements.txt"))
        .arg("-d")
        .arg(&dir)
        .output()
        .expect("pip download");
    assert!(
        out.status.success(),
        "pip download rl_zoo3 (is PyPI reachable?): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = Command::new("python3")
        .arg("-c")
        .arg(
            "import sys, zipfile, glob; d = sys.argv[1]; \
             z = zipfile.ZipFile(glob.glob(d + '/rl_zoo3-2.9.2-*.whl')[0]); \
             open(d + '/ppo.yml.tmp', 'wb').write(z.read('rl_zoo3/hyperparams/ppo.yml'))",
        )
        .arg(&dir)
        .output()
        .expect("unzip");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::rename(dir.join("ppo.yml.tmp"), &yml).expect("rename");
    yml
}

fn dry_run(zoo: &Path, task: &str, extra: &[&str]) -> std::process::Output {
    Command::new(bin("orchestrator"))
        .args(["up", "--zoo"])
        .arg(zoo)
        .args(["--task", task, "--dry-run"])
        .args(extra)
        .output()
        .expect("run orchestrator")
}

/// The resolved config.toml of a dry run, and its actor count.
fn resolved(zoo: &Path, task: &str, extra: &[&str]) -> (toml::Table, u64) {
    let out = dry_run(zoo, task, extra);
    assert!(
        out.status.success(),
        "{task}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).expect("utf8");
    let actors = text
        .lines()
        .find_map(|l| l.strip_prefix("# actors = "))
        .expect("the actor count")
        .parse()
        .expect("a number");
    (text.parse().expect("config.toml"), actors)
}

/// What SB3 runs for one entry: (n_envs, n_steps, batch_size, n_epochs, gamma, gae_lambda, lr,
/// clip, ent_coef, vf_coef, max_grad_norm, hidden widths, ReLU, log_std_init, ortho_init).
struct Sb3 {
    task: &'static str,
    n_envs: u64,
    n_steps: u64,
    batch: u64,
    epochs: u64,
    gamma: f64,
    lambda: f64,
    lr: f64,
    clip: f64,
    ent: f64,
    vf: f64,
    max_grad: f64,
    hidden: [i64; 2],
    relu: bool,
    log_std_init: f64,
    ortho: bool,
    steps: u64,
}

/// Every MuJoCo entry of rl_zoo3 2.9.2's ppo.yml, as read off the file: the tuned ones with the
/// ReLU 256×256 policy_kwargs, Ant-v4 (the mujoco-defaults anchor alone) and Swimmer-v4 (the
/// anchor merged with its own keys): every value not in the entry is SB3 PPO's default
/// (n_envs 1, n_steps 2048, batch 64, 10 epochs, γ 0.99, λ 0.95, lr 3e-4, clip 0.2, ent 0, vf 0.5,
/// max_grad_norm 0.5, 64×64 Tanh, log_std_init 0, ortho_init True).
fn entries() -> Vec<Sb3> {
    let tuned =
        |task, n_steps, batch, epochs, gamma, lambda, lr, clip, ent, vf, max_grad, steps| Sb3 {
            task,
            n_envs: 1,
            n_steps,
            batch,
            epochs,
            gamma,
            lambda,
            lr,
            clip,
            ent,
            vf,
            max_grad,
            hidden: [256, 256],
            relu: true,
            log_std_init: -2.0,
            ortho: false,
            steps,
        };
    let plain =
        |task, n_steps, batch, epochs, gamma, lambda, lr, clip, ent, vf, max_grad, steps| Sb3 {
            hidden: [64, 64],
            relu: false,
            log_std_init: 0.0,
            ortho: true,
            ..tuned(
                task, n_steps, batch, epochs, gamma, lambda, lr, clip, ent, vf, max_grad, steps,
            )
        };
    vec![
        plain(
            "Ant", 2048, 64, 10, 0.99, 0.95, 3e-4, 0.2, 0.0, 0.5, 0.5, 1_000_000,
        ),
        Sb3 {
            n_envs: 4,
            ..plain(
                "Swimmer", 1024, 256, 10, 0.9999, 0.98, 6e-4, 0.2, 0.0, 0.5, 0.5, 1_000_000,
            )
        },
        tuned(
            "HalfCheetah",
            512,
            64,
            20,
            0.98,
            0.92,
            2.0633e-05,
            0.1,
            0.000401762,
            0.58096,
            0.8,
            1_000_000,
        ),
        tuned(
            "Hopper",
            512,
            32,
            5,
            0.999,
            0.99,
            9.80828e-05,
            0.2,
            0.00229519,
            0.835671,
            0.7,
            1_000_000,
        ),
        tuned(
            "HumanoidStandup",
            512,
            32,
            20,
            0.99,
            0.9,
            2.55673e-05,
            0.3,
            3.62109e-06,
            0.430793,
            0.7,
            10_000_000,
        ),
        tuned(
            "Humanoid",
            512,
            256,
            5,
            0.95,
            0.9,
            3.56987e-05,
            0.3,
            0.00238306,
            0.431892,
            2.0,
            10_000_000,
        ),
        plain(
            "InvertedDoublePendulum",
            128,
            512,
            10,
            0.98,
            0.8,
            0.000155454,
            0.4,
            1.05057e-06,
            0.695929,
            0.5,
            1_000_000,
        ),
        plain(
            "InvertedPendulum",
            32,
            64,
            5,
            0.999,
            0.9,
            0.000222425,
            0.4,
            1.37976e-07,
            0.19816,
            0.3,
            1_000_000,
        ),
        plain(
            "Reacher",
            512,
            32,
            5,
            0.9,
            1.0,
            0.000104019,
            0.3,
            7.52585e-08,
            0.950368,
            0.9,
            1_000_000,
        ),
        plain(
            "Walker2d",
            512,
            32,
            20,
            0.99,
            0.95,
            5.05041e-05,
            0.1,
            0.000585045,
            0.871923,
            1.0,
            1_000_000,
        ),
    ]
}

#[test]
fn every_mujoco_entry_of_the_zoo_file_resolves_to_what_sb3_runs() {
    let zoo = zoo_file();
    for e in entries() {
        let (c, actors) = resolved(&zoo, e.task, &[]);
        let t = e.task;
        let f = |k: &str| {
            c[k].as_float()
                .unwrap_or_else(|| panic!("{t}: {k} = {:?}", c.get(k)))
        };
        let i = |k: &str| {
            c[k].as_integer()
                .unwrap_or_else(|| panic!("{t}: {k} = {:?}", c.get(k))) as u64
        };
        let b = |k: &str| {
            c[k].as_bool()
                .unwrap_or_else(|| panic!("{t}: {k} = {:?}", c.get(k)))
        };
        let s = |k: &str| {
            c[k].as_str()
                .unwrap_or_else(|| panic!("{t}: {k} = {:?}", c.get(k)))
                .to_string()
        };
        let rollout = e.n_steps * e.n_envs;
        assert_eq!(actors, e.n_envs, "{t}: n_envs");
        assert_eq!(i("rollout_len"), rollout, "{t}: n_steps × n_envs");
        // SB3 cuts minibatches of batch_size from the rollout; a larger one is the whole rollout.
        assert_eq!(i("batch_size"), e.batch.min(rollout), "{t}: batch_size");
        assert!(b("batchify"), "{t}");
        assert_eq!(i("n_updates_per_iteration"), e.epochs, "{t}: n_epochs");
        assert_eq!(
            (f("gamma"), f("gae_lambda")),
            (e.gamma, e.lambda),
            "{t}: gamma, gae_lambda"
        );
        assert_eq!(s("advantage_calc"), "gae", "{t}");
        assert_eq!(
            (f("lr"), f("min_lr")),
            (e.lr, e.lr),
            "{t}: a constant learning_rate"
        );
        assert_eq!(f("clip"), e.clip, "{t}: clip_range");
        assert!(!b("anneal_clip"), "{t}: a constant clip_range");
        assert_eq!(f("ent_coeff"), e.ent, "{t}: ent_coef");
        // SB3's loss has vf_coef · MSE, ours vf_coef · ½·MSE.
        assert_eq!(f("vf_coef"), 2.0 * e.vf, "{t}: vf_coef");
        assert!(
            b("clip_grad") && s("grad_clip") == "joint",
            "{t}: one norm over all parameters"
        );
        assert_eq!(f("max_grad"), e.max_grad, "{t}: max_grad_norm");
        assert!(
            !b("clip_vloss") && f("max_kl_divergence").is_infinite(),
            "{t}: no clip_range_vf, no target_kl"
        );
        assert!(
            b("normalize_advantages") && !b("recompute_advantages"),
            "{t}"
        );
        assert_eq!(s("advantage_std"), "sample", "{t}: PyTorch's std()");
        // normalize: true is VecNormalize on observations and rewards, reset with each episode.
        assert!(
            b("normalize_obs") && b("normalize_reward") && !b("normalize_value"),
            "{t}"
        );
        assert_eq!(s("reward_norm_reset"), "episode", "{t}");
        assert_eq!(
            s("reward_norm_order"),
            "lockstep",
            "{t}: VecNormalize steps them at once"
        );
        assert!(
            i("max_policy_lag") == 0 && !b("pipelined"),
            "{t}: SB3 collects and updates in turn"
        );
        for net in ["policy_hidden", "value_hidden"] {
            let w: Vec<i64> = c[net]
                .as_array()
                .expect(net)
                .iter()
                .map(|x| x.as_integer().expect("width"))
                .collect();
            assert_eq!(w, e.hidden, "{t}: net_arch {net}");
        }
        assert_eq!(b("tanh_acts"), !e.relu, "{t}: activation_fn");
        assert!(b("learn_std"), "{t}");
        assert!(
            (f("std_start") - e.log_std_init.exp()).abs() < 1e-15,
            "{t}: log_std_init"
        );
        assert_eq!(b("ortho_init"), e.ortho, "{t}: ortho_init");
        assert_eq!(i("total_timesteps"), e.steps, "{t}: n_timesteps");
    }
}

#[test]
fn set_and_actors_apply_after_the_zoo_entry() {
    let zoo = zoo_file();
    let (c, actors) = resolved(
        &zoo,
        "HalfCheetah",
        &["--set", "gamma=0.97", "--actors", "3", "--seed", "7"],
    );
    assert_eq!(c["gamma"].as_float(), Some(0.97));
    assert_eq!(c["seed"].as_integer(), Some(7));
    assert_eq!(actors, 3);
    assert_eq!(
        c["clip"].as_float(),
        Some(0.1),
        "the rest of the entry stays"
    );
}

#[test]
fn lin_schedules_anneal_to_zero_as_sb3s() {
    let tmp = TempDir::new("zoo-lin");
    let file = tmp.path().join("lin.yml");
    let entry = "Hopper-v4:\n  learning_rate: lin_3e-4\n  clip_range: lin_0.2\n";
    std::fs::write(&file, entry).expect("write");
    let (c, _) = resolved(&file, "Hopper", &[]);
    assert_eq!(
        (c["lr"].as_float(), c["min_lr"].as_float()),
        (Some(3e-4), Some(0.0))
    );
    assert_eq!(
        (c["clip"].as_float(), c["anneal_clip"].as_bool()),
        (Some(0.2), Some(true))
    );
    let config = protocol::config::PpoConfig::from_toml(&toml::to_string(&c).expect("toml"))
        .expect("a valid config");
    let n = config.iterations();
    assert_eq!(config.clip_at(0), 0.2);
    assert!((config.clip_at(n / 2) - 0.1).abs() < 0.2 / n as f64 + 1e-12);
}

#[test]
fn what_the_mapping_cannot_honour_is_refused_by_name() {
    let zoo = zoo_file();
    let tmp = TempDir::new("zoo-bad");
    let cases = [
        (
            "policy_kwargs: \"dict(activation_fn=nn.GELU)\"",
            "activation_fn = nn.GELU",
        ),
        ("policy_kwargs: \"dict(use_sde=True)\"", "use_sde"),
        ("clip_range_vf: 0.2", "clip_range_vf"),
        ("frame_stack: 4", "frame_stack"),
        ("policy: 'CnnPolicy'", "MlpPolicy"),
    ];
    for (line, named) in cases {
        let file = tmp.path().join("bad.yml");
        std::fs::write(&file, format!("Hopper-v4:\n  normalize: true\n  {line}\n")).expect("write");
        let out = dry_run(&file, "Hopper", &[]);
        assert_eq!(out.status.code(), Some(2), "{line}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(named) && err.contains("Hopper-v4"),
            "{line}: {err}"
        );
    }
    // A task the file has no entry for: the entries it has are listed.
    let out = dry_run(&zoo, "Pusher", &[]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no entry for Pusher") && err.contains("HalfCheetah-v4"),
        "{err}"
    );
}
