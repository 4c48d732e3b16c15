//! `learner bench`: the PPO update alone on synthetic data of Hopper's shape, against the f32
//! matrix-multiply peak nalgebra reaches on this machine, measured in the same run.

use std::time::Instant;

use nalgebra::DMatrix;
use policy::linalg::{Operand, gemm, gemm_flops};
use policy::mlp::MlpShape;
use policy::rollout::Rollout;
use protocol::config::PpoConfig;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;
use serde_json::json;

use crate::ppo::{KlLimit, Learner, Threads};

/// Figures of one benchmark case.
#[derive(Debug, Clone, Copy)]
pub struct Case {
    pub update_ms: f64,
    pub samples_epochs_per_s: f64,
    pub gflops: f64,
}

/// A rollout of `len` steps with Hopper's dimensions, random observations and actions, episodes
/// of 200 steps alternating termination and truncation.
pub fn synthetic_rollout(len: usize, obs_dim: usize, act_dim: usize, seed: u64) -> Rollout {
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut normal =
        |n: usize| -> Vec<f32> { (0..n).map(|_| rng.sample(StandardNormal)).collect() };
    let mut r = Rollout::new(0, 0, obs_dim, act_dim);
    r.obs = normal(len * obs_dim);
    r.actions = normal(len * act_dim);
    r.log_probs = r
        .actions
        .chunks_exact(act_dim)
        .map(|a| policy::gaussian::log_prob(&vec![0.0; act_dim], &vec![0.0; act_dim], a))
        .collect();
    r.rewards = normal(len);
    r.terminated = (0..len).map(|t| t % 400 == 199).collect();
    r.truncated = (0..len).map(|t| t % 400 == 399).collect();
    let n_trunc = r.truncated.iter().filter(|&&x| x).count();
    r.final_obs = normal(n_trunc * obs_dim);
    r.next_obs = normal(obs_dim);
    r
}

/// Matrix-multiply FLOPs of one update: per epoch, forward and backward of both networks over
/// every sample, plus the policy forward of the KL check; plus the value passes before the epochs.
pub fn update_flops(
    config: &PpoConfig,
    obs_dim: usize,
    act_dim: usize,
    samples: usize,
    epochs: usize,
) -> f64 {
    let mlp = |shape: &MlpShape, backward: bool| -> f64 {
        shape
            .layers()
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let fwd = gemm_flops(l.outputs, samples, l.inputs);
                // Backward: dW for every layer, dX for all but the first.
                if backward {
                    fwd + if i > 0 { 2.0 * fwd } else { fwd }
                } else {
                    fwd
                }
            })
            .sum()
    };
    let layout = Learner::new(config, obs_dim, act_dim).layout;
    let (p, v) = (layout.policy_shape(), layout.value_shape());
    let per_epoch = mlp(&p, true) + mlp(&v, true) + mlp(&p, false);
    per_epoch * epochs as f64 + mlp(&v, false)
}

/// Times the update on a fresh learner with the config's learner_threads; best of `reps`.
pub fn time_update(config: &PpoConfig, rollout: &Rollout, reps: usize) -> Case {
    time_update_on(config, rollout, reps, Threads::of(config.learner_threads))
}

/// [`time_update`] with the epochs on `threads`.
pub fn time_update_on(
    config: &PpoConfig,
    rollout: &Rollout,
    reps: usize,
    threads: Threads,
) -> Case {
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let mut learner = Learner::new(config, rollout.obs_dim, rollout.act_dim);
        learner.threads = threads;
        let start = Instant::now();
        let stats = learner.update(std::slice::from_ref(rollout), &mut KlLimit(f64::INFINITY));
        best = best.min(start.elapsed().as_secs_f64());
        assert_eq!(
            stats.figures.epochs_run as usize,
            config.n_updates_per_iteration
        );
    }
    let epochs = config.n_updates_per_iteration;
    let flops = update_flops(
        config,
        rollout.obs_dim,
        rollout.act_dim,
        rollout.len(),
        epochs,
    );
    Case {
        update_ms: best * 1e3,
        samples_epochs_per_s: (rollout.len() * epochs) as f64 / best,
        gflops: flops / best / 1e9,
    }
}

/// The best f32 GFLOP/s of the networks' gemm (matrixmultiply, nalgebra's kernel) on square
/// `n × n` matrices, with `threads` threads each multiplying their own (the update runs its two
/// networks on two threads, so its peak is the two-thread one).
pub fn peak_gflops(n: usize, reps: usize, threads: usize) -> f64 {
    let a = DMatrix::<f32>::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 11) as f32 * 0.1);
    let b = DMatrix::<f32>::from_fn(n, n, |i, j| ((i * 5 + j) % 13) as f32 * 0.1);
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let start = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| {
                    let mut c = DMatrix::<f32>::zeros(n, n);
                    for _ in 0..4 {
                        gemm(1.0, Operand::of(&a), Operand::of(&b), 0.0, c.as_mut_slice());
                    }
                    std::hint::black_box(&c);
                });
            }
        });
        best = best.min(start.elapsed().as_secs_f64());
    }
    4.0 * threads as f64 * gemm_flops(n, n, n) / best / 1e9
}

/// Runs both cases and prints a human summary and, last, one JSON line.
pub fn run(reps: usize) {
    let (obs_dim, act_dim, rollout_len) = (11, 3, 2048);
    let rollout = synthetic_rollout(rollout_len, obs_dim, act_dim, 7);
    let [batch64, full, wide, joint] = bench_configs(rollout_len);
    let peak_one = peak_gflops(512, 5, 1);
    let peak = peak_gflops(512, 5, 2);
    let mb = time_update(&batch64, &rollout, reps);
    let fb = time_update(&full, &rollout, reps);
    let wb = time_update(&wide, &rollout, reps);
    let jb = time_update(&joint, &rollout, reps);
    let fraction = mb.gflops / peak;
    println!(
        "PPO update, Hopper shape (obs {obs_dim}, act {act_dim}), rollout {rollout_len}, 10 epochs:\n  \
         batch 64:   {:.1} ms/update, {:.0} samples·epochs/s, {:.2} GFLOP/s ({:.0}% of peak)\n  \
         full batch: {:.1} ms/update, {:.0} samples·epochs/s, {:.2} GFLOP/s ({:.0}% of peak)\n  \
         2×256, batch 64: {:.1} ms/update, {:.2} GFLOP/s ({:.0}% of peak)\n  \
         2×256, batch 64, joint clipping (rl-zoo's): {:.1} ms/update ({:.0}% of peak)\n  \
         peak: the same f32 gemm on 512³, two threads {:.2} GFLOP/s (one thread {:.2})",
        mb.update_ms,
        mb.samples_epochs_per_s,
        mb.gflops,
        100.0 * fraction,
        fb.update_ms,
        fb.samples_epochs_per_s,
        fb.gflops,
        100.0 * fb.gflops / peak,
        wb.update_ms,
        wb.gflops,
        100.0 * wb.gflops / peak,
        jb.update_ms,
        100.0 * jb.gflops / peak,
        peak,
        peak_one
    );
    let (modes, per_thread, meeting) = thread_figures(&[&batch64, &joint], &rollout, reps);
    println!(
        "{}",
        json!({
            "gflops": mb.gflops,
            "peak_gflops": peak,
            "peak_gflops_one_thread": peak_one,
            "fraction_of_peak": fraction,
            "update_ms": mb.update_ms,
            "samples_epochs_per_s": mb.samples_epochs_per_s,
            "full_batch_gflops": fb.gflops,
            "full_batch_fraction_of_peak": fb.gflops / peak,
            "full_batch_update_ms": fb.update_ms,
            "wide_2x256_update_ms": wb.update_ms,
            "wide_2x256_fraction_of_peak": wb.gflops / peak,
            "wide_2x256_joint_update_ms": jb.update_ms,
            "threads": modes,
            "one_thread_step_us": per_thread,
            "crew_meeting_us": meeting,
        })
    );
}

/// The benchmark's updates: 2×64 with minibatches of 64, full batch, 2×256, and 2×256 with joint
/// clipping (rl-zoo's).
fn bench_configs(rollout_len: usize) -> [PpoConfig; 4] {
    let base = PpoConfig {
        rollout_len,
        n_updates_per_iteration: 10,
        tanh_acts: std::env::var("BENCH_RELU").is_err(),
        ..PpoConfig::default()
    };
    let batch64 = PpoConfig {
        batchify: true,
        batch_size: 64,
        ..base.clone()
    };
    let wide = PpoConfig {
        policy_hidden: vec![256, 256],
        value_hidden: vec![256, 256],
        ..batch64.clone()
    };
    // rl-zoo's tuned recipes: one norm over both networks' gradients.
    let joint = PpoConfig {
        grad_clip: protocol::config::GradClip::Joint,
        ..wide.clone()
    };
    let full = PpoConfig {
        batchify: false,
        ..base
    };
    [batch64, full, wide, joint]
}

/// The learner_threads modes and the one-thread minibatch steps, printed; returned as the JSON
/// line's `threads` and `one_thread_step_us`, with a crew meeting's µs.
fn thread_figures(
    configs: &[&PpoConfig],
    rollout: &Rollout,
    reps: usize,
) -> (Vec<serde_json::Value>, Vec<serde_json::Value>, f64) {
    let modes = thread_modes(configs, rollout, reps);
    println!("  threads (learner_threads), ms/update: 2×64 batch 64 | 2×256 joint, batch 64");
    for (name, cases) in &modes {
        println!(
            "    {name:<20} {:>7.1} | {:>7.1}",
            cases[0].update_ms, cases[1].update_ms
        );
    }
    let per_thread = per_thread_figures(configs, rollout, reps);
    let meeting = meeting_us(20_000);
    println!(
        "  one thread per minibatch step (KL pass included), µs: 2×64 | 2×256 joint; \
         a crew meeting of 2 threads: {meeting:.2} µs"
    );
    for (b, us) in &per_thread {
        println!(
            "    minibatch {b:>3}            {:>7.1} | {:>7.1}",
            us[0], us[1]
        );
    }
    let per_thread = per_thread
        .iter()
        .map(|(b, us)| json!({"minibatch": b, "step_us": us[0], "wide_2x256_joint_step_us": us[1]}))
        .collect();
    let modes = modes
        .iter()
        .map(|(name, c)| {
            json!({
                "threads": name,
                "update_ms": c[0].update_ms,
                "wide_2x256_joint_update_ms": c[1].update_ms,
            })
        })
        .collect();
    (modes, per_thread, meeting)
}

/// Each way the epochs can use this machine's cores, timed on each of `configs`: one thread, the
/// policy/value split, and data-parallel on 1 up to the cores (at most 16; 2 is not a
/// learner_threads setting, 2 means the split there, but it shows which of the two is faster).
fn thread_modes(
    configs: &[&PpoConfig],
    rollout: &Rollout,
    reps: usize,
) -> Vec<(String, Vec<Case>)> {
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    let mut modes = vec![
        ("1".to_string(), Threads::One),
        ("2 (split)".to_string(), Threads::Split),
    ];
    // 1 data-parallel: the crew's own overhead, beside one thread.
    for n in 1..=cores.clamp(2, 16) {
        modes.push((format!("{n} (data-parallel)"), Threads::Data(n)));
    }
    modes
        .into_iter()
        .map(|(name, threads)| {
            let cases = configs
                .iter()
                .map(|c| time_update_on(c, rollout, reps, threads))
                .collect();
            (name, cases)
        })
        .collect()
}

/// What one thread takes per minibatch step at minibatches of 64, 32, 16 and 8 samples (the
/// shards a crew of 1, 2, 4 and 8 cuts a minibatch of 64 into), on each of `configs`: the
/// measured figures behind docs/PERFORMANCE.md's estimate for larger learner hosts.
fn per_thread_figures(
    configs: &[&PpoConfig],
    rollout: &Rollout,
    reps: usize,
) -> Vec<(usize, Vec<f64>)> {
    [64, 32, 16, 8]
        .into_iter()
        .map(|b| {
            let us = configs
                .iter()
                .map(|c| {
                    let config = PpoConfig {
                        batch_size: b,
                        ..(*c).clone()
                    };
                    let case = time_update_on(&config, rollout, reps, Threads::One);
                    let steps = config.n_updates_per_iteration * rollout.len().div_ceil(b);
                    case.update_ms * 1e3 / steps as f64
                })
                .collect();
            (b, us)
        })
        .collect()
}

/// Microseconds per meeting of a crew of two (the leader hands out a task, both do nothing,
/// the leader waits): what each of a data-parallel step's three meetings costs at the least.
pub fn meeting_us(meetings: usize) -> f64 {
    let crew = crate::crew::Crew::<()>::default();
    std::thread::scope(|s| {
        s.spawn(|| {
            let mut me = crew.join();
            while me.next_task().is_some() {
                me.done();
            }
        });
        let _dismiss = crew.lead();
        let start = Instant::now();
        for _ in 0..meetings {
            crew.hand_out(());
            if crew.wait(1).is_err() {
                break;
            }
        }
        start.elapsed().as_secs_f64() * 1e6 / meetings as f64
    })
}
