//! One whole `Learner::update` against an independent numpy implementation
//! (tests/reference/ppo_update.py; regenerate with `make fixtures`): two environment streams
//! with terminations and truncations, observation normalization (one stream with older
//! statistics), reward scaling, GAE and classic advantages, per-minibatch advantage normalization,
//! advantages recomputed before each later epoch and left unnormalized (Tianshou's choices),
//! the clipped surrogate with an entropy bonus, value clipping, gradient clipping per network and
//! joint, Adam from a non-zero state, the KL stop, and the statistics update. Everything the
//! update leaves behind must agree within 1e-5 (relative to magnitudes above 1; Adam's moments
//! relative to their largest entry).

use std::collections::BTreeMap;

use integration_tests::FixtureStream;
use learner::ppo::{KlLimit, Learner};
use policy::normalizer::RunningMeanStd;
use policy::rollout::Rollout;
use protocol::config::PpoConfig;
use serde::Deserialize;

const TOLERANCE: f64 = 1e-5;

#[derive(Deserialize)]
struct Fixture {
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    name: String,
    config: serde_json::Value,
    obs_dim: usize,
    act_dim: usize,
    streams: Vec<FixtureStream>,
    state: State,
    obs_stats: Vec<Stats>,
    orders: Vec<Vec<usize>>,
    expected: Expected,
}

/// What an update reads and leaves behind, as the fixture writes it before and after.
#[derive(Deserialize)]
struct Saved {
    params: Vec<f64>,
    adam_t: u64,
    adam_m: Vec<f64>,
    adam_v: Vec<f64>,
    obs_mean: Vec<f64>,
    obs_var: Vec<f64>,
    obs_count: f64,
    return_mean: f64,
    return_var: f64,
    return_count: f64,
    /// Keyed by stream as text (JSON keys; serde's flatten reads no numbers from them).
    stream_returns: BTreeMap<String, f64>,
}

#[derive(Deserialize)]
struct State {
    #[serde(flatten)]
    saved: Saved,
    iteration: u64,
}

#[derive(Deserialize)]
struct Stats {
    mean: Vec<f64>,
    var: Vec<f64>,
}

#[derive(Deserialize)]
struct Expected {
    #[serde(flatten)]
    saved: Saved,
    lr: f64,
    std: f64,
    epochs_run: u32,
    kl_early_stop: bool,
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    approx_kl: f64,
    clip_frac: f64,
}

fn streams(text_keyed: &BTreeMap<String, f64>) -> BTreeMap<u32, f64> {
    text_keyed
        .iter()
        .map(|(k, &v)| (k.parse().expect("a stream number"), v))
        .collect()
}

fn load() -> Fixture {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/ppo/update.json");
    let text = std::fs::read_to_string(path).expect("tests/fixtures/ppo/update.json");
    serde_json::from_str(&text).expect("the fixture parses")
}

/// A learner in the case's state: parameters, Adam, running statistics, reward accumulators.
fn learner(case: &Case) -> Learner {
    let config: PpoConfig = serde_json::from_value(case.config.clone()).expect("the config");
    config.validate().expect("a valid config");
    let mut l = Learner::new(&config, case.obs_dim, case.act_dim);
    let st = &case.state.saved;
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
    assert_eq!(
        l.params.len(),
        st.params.len(),
        "{}: parameter count",
        case.name
    );
    l.params = f32s(&st.params);
    (l.adam.t, l.adam.m, l.adam.v) = (st.adam_t, f32s(&st.adam_m), f32s(&st.adam_v));
    l.obs_rms = RunningMeanStd {
        mean: st.obs_mean.clone(),
        var: st.obs_var.clone(),
        count: st.obs_count,
    };
    l.reward_scaler.return_rms = RunningMeanStd {
        mean: vec![st.return_mean],
        var: vec![st.return_var],
        count: st.return_count,
    };
    l.reward_scaler.returns = streams(&st.stream_returns);
    l.iteration = case.state.iteration;
    l
}

/// The largest |ours − reference| / max(floor, |reference|), and where.
fn deviation_over(ours: &[f64], reference: &[f64], floor: f64) -> (f64, usize) {
    assert_eq!(ours.len(), reference.len(), "lengths differ");
    ours.iter()
        .zip(reference)
        .map(|(a, b)| (a - b).abs() / b.abs().max(floor))
        .enumerate()
        .fold((0.0, 0), |(worst, at), (i, d)| {
            if d > worst || d.is_nan() {
                (d, i)
            } else {
                (worst, at)
            }
        })
}

/// [`deviation_over`] relative to magnitudes above 1.
fn deviation(ours: impl IntoIterator<Item = f64>, reference: &[f64]) -> (f64, usize) {
    let ours: Vec<f64> = ours.into_iter().collect();
    deviation_over(&ours, reference, 1.0)
}

fn check(case: &Case, threads: usize) {
    let mut l = learner(case);
    l.threads = learner::Threads::of(threads);
    let rollouts: Vec<Rollout> = case
        .streams
        .iter()
        .map(|s| s.rollout(case.obs_dim, case.act_dim, 0))
        .collect();
    let behaviour: Vec<_> = case
        .obs_stats
        .iter()
        .map(|s| learner::Behaviour {
            version: l.iteration,
            obs: RunningMeanStd {
                mean: s.mean.clone(),
                var: s.var.clone(),
                count: 1.0,
            }
            .obs_stats(true),
        })
        .collect();
    let mut gate = KlLimit(l.config.max_kl_divergence);
    let stats = l.update_in_order(&rollouts, &behaviour, &case.orders, &mut gate);
    let (e, saved) = (&case.expected, &case.expected.saved);
    let name = format!("{} ({threads} thread(s))", case.name);

    assert_eq!(stats.figures.epochs_run, e.epochs_run, "{name}: epochs run");
    assert_eq!(stats.kl_early_stop, e.kl_early_stop, "{name}: KL stop");
    assert_eq!(stats.skipped_steps, 0, "{name}: no step skipped");
    assert_eq!(l.adam.t, saved.adam_t, "{name}: Adam's step count");
    let f = stats.figures;
    let figures = [
        ("policy_loss", f.policy_loss, e.policy_loss),
        ("value_loss", f.value_loss, e.value_loss),
        ("entropy", f.entropy, e.entropy),
        ("approx_kl", f.approx_kl, e.approx_kl),
        ("clip_frac", f.clip_frac, e.clip_frac),
        ("lr", f.lr, e.lr),
        ("std", f.std, e.std),
    ];
    for (what, ours, reference) in figures {
        let (d, _) = deviation([ours], &[reference]);
        assert!(
            d <= TOLERANCE,
            "{name}: {what} {ours} vs numpy's {reference}"
        );
    }
    let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
    let vectors: [(&str, Vec<f64>, &[f64]); 5] = [
        ("params", f64s(&l.params), &saved.params),
        ("adam m", f64s(&l.adam.m), &saved.adam_m),
        ("adam v", f64s(&l.adam.v), &saved.adam_v),
        ("obs mean", l.obs_rms.mean.clone(), &saved.obs_mean),
        ("obs var", l.obs_rms.var.clone(), &saved.obs_var),
    ];
    for (what, ours, reference) in vectors {
        // Adam's moments are small numbers: measured against the vector's largest entry.
        let floor = if what.starts_with("adam") {
            reference.iter().fold(0.0f64, |m, x| m.max(x.abs()))
        } else {
            1.0
        };
        let (d, at) = deviation_over(&ours, reference, floor);
        // Printed (`cargo test -- --nocapture`) for the notes that quote it.
        eprintln!("{name}: {what} deviates from numpy by at most {d:.2e}");
        assert!(
            d <= TOLERANCE,
            "{name}: {what}[{at}] = {} vs numpy's {} (deviation {d:.2e})",
            ours[at],
            reference[at]
        );
    }
    let rs = &l.reward_scaler;
    let scalars = [
        ("obs count", l.obs_rms.count, saved.obs_count),
        ("return mean", rs.return_rms.mean[0], saved.return_mean),
        ("return var", rs.return_rms.var[0], saved.return_var),
        ("return count", rs.return_rms.count, saved.return_count),
    ];
    for (what, ours, reference) in scalars {
        let (d, _) = deviation([ours], &[reference]);
        assert!(
            d <= TOLERANCE,
            "{name}: {what} {ours} vs numpy's {reference}"
        );
    }
    let expected = streams(&saved.stream_returns);
    assert_eq!(
        rs.returns.keys().collect::<Vec<_>>(),
        expected.keys().collect::<Vec<_>>(),
        "{name}: reward accumulators' streams"
    );
    for (stream, &reference) in &expected {
        let (d, _) = deviation([rs.returns[stream]], &[reference]);
        assert!(
            d <= TOLERANCE,
            "{name}: stream {stream}'s return accumulator"
        );
    }
}

#[test]
fn one_update_matches_the_numpy_reference() {
    let fixture = load();
    assert!(fixture.cases.len() >= 3, "the fixture's cases");
    for case in &fixture.cases {
        // Data-parallel too (3 and 4 threads): the gradients' sums in another order.
        for threads in [1, 2, 3, 4] {
            check(case, threads);
        }
    }
}
