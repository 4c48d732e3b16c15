//! The task files in examples/tasks/ that state a dm_control suite task's reward, checked
//! against dm_control's own: traces recorded with dm-control 1.0.50 (tests/dm_control/
//! make_fixtures.sh: `task.get_reward` on its own physics) replayed through our interpreter from
//! the same states with the same actions. Reward and observation within 1e-9.

use actor::task::{Env, EnvOptions, find_task};
use integration_tests::repo_root;

#[derive(serde::Deserialize)]
struct Fixture {
    source: String,
    steps: Vec<Step>,
}

#[derive(serde::Deserialize)]
struct Step {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    action: Vec<f64>,
    reward: f64,
    obs: Vec<f64>,
}

fn replay(task_file: &str, fixture: &str) -> (f64, f64, (f64, f64)) {
    let root = repo_root();
    let text = std::fs::read_to_string(root.join("tests/fixtures/dm_control").join(fixture))
        .expect("fixture (tests/dm_control/make_fixtures.sh)");
    let f: Fixture = serde_json::from_str(&text).expect("fixture json");
    let spec = find_task(root.join(task_file).to_str().expect("utf8")).expect("task file");
    let mut env = Env::new(spec, &EnvOptions::default()).expect("its model (scripts/setup.sh)");
    env.reset();
    let (mut reward_dev, mut obs_dev, mut seen) = (0.0f64, 0.0f64, (f64::INFINITY, 0.0f64));
    for (t, s) in f.steps.iter().enumerate() {
        env.set_state(&s.qpos, &s.qvel)
            .expect("a state of the model");
        let step = env.step(&s.action).expect("a step");
        assert!(!step.unstable && !step.terminated, "{task_file} step {t}");
        reward_dev = reward_dev.max((step.reward - s.reward).abs());
        let (_, term) = &env.reward_info()[0];
        assert_eq!(*term, step.reward, "one term: the reward is it");
        // A fixture without observations: the task file observes otherwise than dm_control.
        if !s.obs.is_empty() {
            assert_eq!(
                env.obs().len(),
                s.obs.len(),
                "{task_file}: observation size"
            );
            for (a, b) in env.obs().iter().zip(&s.obs) {
                obs_dev = obs_dev.max((a - b).abs());
            }
        }
        seen = (seen.0.min(s.reward), seen.1.max(s.reward));
    }
    assert!(!f.source.is_empty());
    (reward_dev, obs_dev, seen)
}

#[test]
fn cheetah_run_rewards_as_dm_control_does() {
    let (reward, obs, seen) = replay("examples/tasks/cheetah_run.toml", "cheetah_run.json");
    println!("cheetah_run: max reward deviation {reward:e}, max observation deviation {obs:e}");
    assert!(reward <= 1e-9, "reward deviates by {reward:e}");
    assert!(obs <= 1e-9, "observation deviates by {obs:e}");
    // The trace crosses the shaped region and both of its flat ends.
    assert!(seen.0 == 0.0 && seen.1 == 1.0, "rewards seen {seen:?}");
}

/// walker-walk's product of shaped factors (standing height, uprightness, forward speed), over
/// ten physics steps a step.
#[test]
fn walker_walk_rewards_as_dm_control_does() {
    let (reward, _, seen) = replay("examples/tasks/walker_walk.toml", "walker_walk.json");
    println!("walker_walk: max reward deviation {reward:e}");
    assert!(reward <= 1e-9, "reward deviates by {reward:e}");
    assert!(seen.0 < 0.05 && seen.1 > 0.5, "rewards seen {seen:?}");
}
