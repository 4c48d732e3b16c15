//! One PPO update against Stable-Baselines3 2.9.2 itself (tests/sb3/sb3_update.py; regenerate
//! with `make fixtures`): rl-zoo entries (HalfCheetah, Hopper, Swimmer, with narrower networks)
//! trained by SB3 for a few rollouts under VecNormalize, and the update SB3 made from the last one.
//! Each entry is resolved by our `up --zoo` (so the mapping is under test too), the learner is put
//! in SB3's state (parameters, Adam, VecNormalize's reward statistics), fed the same steps (raw
//! rewards, observations as VecNormalize normalized them) in SB3's minibatch order, and must land
//! where SB3 did: the step every parameter took, Adam's moments and the reward statistics.

use std::collections::BTreeMap;
use std::process::Command;

use integration_tests::{FixtureStream, TempDir, bin};
use learner::ppo::{Behaviour, KlLimit, Learner};
use policy::normalizer::ObsStats;
use policy::rollout::Rollout;
use protocol::config::{AdvantageStd, PpoConfig, RewardNormOrder};
use serde::Deserialize;

/// Largest deviation of our update from SB3's, relative to the largest entry of each vector (of
/// the parameters: of the step SB3 took). Two float32 implementations summing in other orders.
const TOLERANCE: f64 = 1e-4;

#[derive(Deserialize)]
struct Fixture {
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    name: String,
    task: String,
    /// The zoo entry as a ppo.yml of one entry.
    entry: String,
    obs_dim: usize,
    act_dim: usize,
    iteration: u64,
    state: Saved,
    streams: Vec<FixtureStream>,
    orders: Vec<Vec<usize>>,
    expected: Saved,
}

#[derive(Deserialize)]
struct Saved {
    params: Vec<f64>,
    adam_t: u64,
    adam_m: Vec<f64>,
    adam_v: Vec<f64>,
    return_mean: f64,
    return_var: f64,
    return_count: f64,
    stream_returns: BTreeMap<String, f64>,
}

fn load() -> Fixture {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/sb3/update.json");
    let text = std::fs::read_to_string(path).expect("tests/fixtures/sb3/update.json");
    serde_json::from_str(&text).expect("the fixture parses")
}

/// The case's entry as `up --zoo … --dry-run` resolves it.
fn config(case: &Case, dir: &TempDir) -> PpoConfig {
    let zoo = dir.path().join("ppo.yml");
    std::fs::write(&zoo, &case.entry).expect("write the entry");
    let out = Command::new(bin("orchestrator"))
        .args(["up", "--zoo"])
        .arg(&zoo)
        .args(["--task", &case.task, "--dry-run"])
        .output()
        .expect("run orchestrator");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}: {}",
        case.name,
        String::from_utf8_lossy(&out.stderr)
    );
    let mut config = PpoConfig::from_toml(&text).expect("the resolved config");
    assert!(
        config.normalize_obs && config.normalize_reward,
        "{}: the entry normalizes (VecNormalize)",
        case.name
    );
    // The steps carry the observations VecNormalize normalized (with statistics it updates at
    // every step, where ours hold for a rollout), so they go in as they are; rewards go in raw.
    config.normalize_obs = false;
    config
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// A learner in SB3's state before the update.
fn learner(case: &Case, config: &PpoConfig) -> Learner {
    let mut l = Learner::new(config, case.obs_dim, case.act_dim);
    let s = &case.state;
    assert_eq!(
        l.params.len(),
        s.params.len(),
        "{}: parameter count",
        case.name
    );
    l.params = f32s(&s.params);
    (l.adam.t, l.adam.m, l.adam.v) = (s.adam_t, f32s(&s.adam_m), f32s(&s.adam_v));
    let rs = &mut l.reward_scaler;
    rs.return_rms.mean = vec![s.return_mean];
    rs.return_rms.var = vec![s.return_var];
    rs.return_rms.count = s.return_count;
    rs.returns = s
        .stream_returns
        .iter()
        .map(|(k, &v)| (k.parse().expect("a stream number"), v))
        .collect();
    l.iteration = case.iteration;
    l
}

/// max |ours − sb3| / max |sb3|, and where.
fn deviation(ours: &[f64], sb3: &[f64]) -> (f64, usize) {
    assert_eq!(ours.len(), sb3.len(), "lengths differ");
    let scale = sb3.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    ours.iter()
        .zip(sb3)
        .map(|(a, b)| (a - b).abs() / scale)
        .enumerate()
        .fold((0.0, 0), |(worst, at), (i, d)| {
            if d > worst || d.is_nan() {
                (d, i)
            } else {
                (worst, at)
            }
        })
}

/// Our update of the case with its resolved config (then `alter`ed): each vector's name, its
/// deviation from SB3's, and where it is largest with both values.
fn deviations(case: &Case, alter: impl Fn(&mut PpoConfig)) -> Vec<(&'static str, f64, f64, f64)> {
    static DIRS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = DIRS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = TempDir::new(&format!("sb3-update-{n}"));
    let mut config = config(case, &dir);
    alter(&mut config);
    let mut l = learner(case, &config);
    let rollouts: Vec<Rollout> = case
        .streams
        .iter()
        .map(|s| s.rollout(case.obs_dim, case.act_dim, case.iteration))
        .collect();
    let identity = ObsStats {
        enabled: false,
        mean: vec![0.0; case.obs_dim],
        inv_std: vec![1.0; case.obs_dim],
    };
    let behaviour = vec![
        Behaviour {
            version: case.iteration,
            obs: identity,
        };
        rollouts.len()
    ];
    let mut gate = KlLimit(l.config.max_kl_divergence);
    let stats = l.update_in_order(&rollouts, &behaviour, &case.orders, &mut gate);
    let name = &case.name;
    assert_eq!(stats.skipped_steps, 0, "{name}: no step skipped");
    assert_eq!(l.adam.t, case.expected.adam_t, "{name}: Adam's step count");

    let (before, e) = (&case.state, &case.expected);
    let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
    let step = |after: &[f64]| -> Vec<f64> {
        after
            .iter()
            .zip(&before.params)
            .map(|(a, b)| a - b)
            .collect()
    };
    let rs = &l.reward_scaler;
    let returns: Vec<f64> = rs.returns.values().copied().collect();
    let expected_returns: Vec<f64> = e.stream_returns.values().copied().collect();
    let vectors: [(&str, Vec<f64>, Vec<f64>); 5] = [
        ("parameter step", step(&f64s(&l.params)), step(&e.params)),
        ("adam m", f64s(&l.adam.m), e.adam_m.clone()),
        ("adam v", f64s(&l.adam.v), e.adam_v.clone()),
        (
            "return statistics",
            vec![
                rs.return_rms.mean[0],
                rs.return_rms.var[0],
                rs.return_rms.count,
            ],
            vec![e.return_mean, e.return_var, e.return_count],
        ),
        ("return accumulators", returns, expected_returns),
    ];
    vectors
        .into_iter()
        .map(|(what, ours, sb3)| {
            let (d, at) = deviation(&ours, &sb3);
            (what, d, ours[at], sb3[at])
        })
        .collect()
}

#[test]
fn one_update_matches_stable_baselines3() {
    let fixture = load();
    assert_eq!(fixture.cases.len(), 3, "the fixture's cases");
    // One thread, the policy/value split and data-parallel on 3 and 4 (another order of sums).
    for threads in [1, 2, 3, 4] {
        for case in &fixture.cases {
            let name = format!("{} ({threads} thread(s))", case.name);
            for (what, d, ours, sb3) in deviations(case, |c| c.learner_threads = threads) {
                println!("{name}: {what}: deviation {d:.2e}");
                assert!(
                    d <= TOLERANCE,
                    "{name}: {what} = {ours} vs SB3's {sb3} where they differ most (deviation \
                     {d:.2e} of the largest)"
                );
            }
        }
    }
}

/// The test tells SB3's choices from ours: the population std of the advantages (at batch 64)
/// and the streams' rewards scaled one after the other (four environments) each move the update
/// well past the tolerance.
#[test]
fn ours_where_sb3_differs_is_told_apart() {
    let fixture = load();
    let case = |task: &str| {
        fixture
            .cases
            .iter()
            .find(|c| c.task == task)
            .expect("the case")
    };
    let step = |case: &Case, alter: fn(&mut PpoConfig)| deviations(case, alter)[0].1;
    let population = step(case("HalfCheetah"), |c| {
        c.advantage_std = AdvantageStd::Population
    });
    let by_stream = step(case("Swimmer"), |c| {
        c.reward_norm_order = RewardNormOrder::Stream
    });
    println!("population std: {population:.2e}; stream by stream: {by_stream:.2e}");
    assert!(
        population > 10.0 * TOLERANCE,
        "population std: {population:.2e}"
    );
    assert!(
        by_stream > 10.0 * TOLERANCE,
        "stream by stream: {by_stream:.2e}"
    );
}
