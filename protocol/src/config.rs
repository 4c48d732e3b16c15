//! The run configuration: every hyperparameter of the reproduction report under its own name, plus
//! the task and normalization switches. The orchestrator resolves it once (file, then `--set`
//! overrides) and every process of a run reads the same resolved copy.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

/// How advantages are estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AdvantageCalc {
    /// Discounted rewards-to-go minus V (bootstrapped at truncations and at the rollout's cut).
    Classic,
    /// Generalized Advantage Estimation with λ = `gae_lambda`.
    Gae,
}

/// How gradients are clipped to `max_grad`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GradClip {
    /// Each network's gradient to its own norm, as two optimizers would (ours; the report's
    /// separate actor and critic).
    PerNetwork,
    /// One norm over both networks' gradients (CleanRL, SB3).
    Joint,
}

/// How Adam's learning rate moves over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// From lr linearly toward min_lr over the run (CleanRL's anneal; constant when equal).
    Linear,
    /// Set by the policy's movement: after each iteration divided by 1.5 when its approx KL
    /// passed 2 × target_kl, multiplied by 1.5 when it stayed under target_kl / 2, kept within
    /// [max(min_lr, 1e-6), 1e-2] (rl_games' adaptive schedule, per iteration).
    Adaptive,
}

/// What the clipped surrogate of a sample collected with an older policy version (max_policy_lag
/// > 0) is taken against; samples of the current version are the same under both.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LagObjective {
    /// The ratio to the behaviour policy, clipped around it (APPO's PPO without V-trace, Sample
    /// Factory's default).
    Behaviour,
    /// The decoupled objective (Hilton et al. 2021, "Batch size-invariance for policy
    /// optimization"): the ratio to the policy at the start of the update, clipped around it, each
    /// sample weighted by π_that / π_behaviour.
    Decoupled,
}

/// When the discounted-return accumulator of reward scaling starts over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardNormReset {
    /// At every episode end, termination or truncation (SB3's VecNormalize).
    Episode,
    /// At terminations only (Gymnasium's NormalizeReward wrapper, which CleanRL uses).
    Termination,
}

/// The std advantages are normalized by (normalize_advantages).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AdvantageStd {
    /// √(Σ(A − Ā)² / n) (ours).
    Population,
    /// √(Σ(A − Ā)² / (n − 1)), Bessel-corrected: PyTorch's `std()`, as SB3 and CleanRL take it.
    Sample,
}

/// In which order reward scaling takes the steps of a round's streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardNormOrder {
    /// Stream by stream: each step's return joins the statistics, then that step is scaled.
    Stream,
    /// Step t of every stream together: their returns join the statistics as one batch, then
    /// each is scaled (SB3's VecNormalize, which steps its environments at once).
    Lockstep,
}

/// One task parameter's value: a weight or scale, a switch, a `[low, high]` range, or a text
/// (a model file's path, a body's name).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum ParamValue {
    Bool(bool),
    Number(f64),
    Range(f64, f64),
    Text(String),
}

impl ParamValue {
    /// What kind of value this is, as a message names it.
    pub fn kind(&self) -> &'static str {
        match self {
            ParamValue::Bool(_) => "true or false",
            ParamValue::Number(_) => "a number",
            ParamValue::Range(..) => "a range [low, high]",
            ParamValue::Text(_) => "a string",
        }
    }
}

impl std::fmt::Display for ParamValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParamValue::Bool(b) => write!(f, "{b}"),
            ParamValue::Number(x) => write!(f, "{x}"),
            ParamValue::Range(lo, hi) => write!(f, "[{lo}, {hi}]"),
            ParamValue::Text(t) => write!(f, "{t:?}"),
        }
    }
}

impl<'de> Deserialize<'de> for ParamValue {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<ParamValue, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = ParamValue;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number, true/false, a range [low, high] or a string")
            }
            fn visit_str<E>(self, t: &str) -> Result<ParamValue, E> {
                Ok(ParamValue::Text(t.to_string()))
            }
            fn visit_bool<E>(self, b: bool) -> Result<ParamValue, E> {
                Ok(ParamValue::Bool(b))
            }
            fn visit_f64<E>(self, x: f64) -> Result<ParamValue, E> {
                Ok(ParamValue::Number(x))
            }
            fn visit_i64<E>(self, x: i64) -> Result<ParamValue, E> {
                Ok(ParamValue::Number(x as f64))
            }
            fn visit_u64<E>(self, x: u64) -> Result<ParamValue, E> {
                Ok(ParamValue::Number(x as f64))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<ParamValue, A::Error> {
                use serde::de::Error;
                let bad = || A::Error::custom("a range is two numbers, [low, high]");
                let lo: f64 = seq.next_element()?.ok_or_else(bad)?;
                let hi: f64 = seq.next_element()?.ok_or_else(bad)?;
                if seq.next_element::<f64>()?.is_some() {
                    return Err(bad());
                }
                Ok(ParamValue::Range(lo, hi))
            }
        }
        d.deserialize_any(Visitor)
    }
}

/// Task parameter overrides under Gymnasium's keyword names (e.g. `ctrl_cost_weight`). Which
/// names a task has, their kinds and ranges, are the task table's to know (actor::task); it
/// validates these against that table.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct TaskParams(pub BTreeMap<String, ParamValue>);

impl TaskParams {
    pub fn get(&self, name: &str) -> Option<ParamValue> {
        self.0.get(name).cloned()
    }

    pub fn set(&mut self, name: &str, value: ParamValue) {
        self.0.insert(name.to_string(), value);
    }
}

/// PPO run configuration. Every key has a default (ours, see configs/default.toml); a TOML file
/// and `--set key=value` override them. Unknown keys are errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Task name, as `actor tasks` lists them ("-v5" accepted), or a task file's path (.toml).
    pub task: String,
    /// Seed of every RNG of the run (environments, initialization, sampling, minibatches).
    pub seed: u64,
    /// Environment steps of the whole run.
    pub total_timesteps: u64,
    /// Environment steps collected per iteration (per update).
    pub rollout_len: usize,
    /// Time limit of an episode in steps; absent = the task's Gymnasium limit (1000, Reacher 50).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_episode_len: Option<usize>,
    /// Discount factor, in (0, 1].
    pub gamma: f64,
    /// GAE λ, in [0, 1] (used when advantage_calc = "gae").
    pub gae_lambda: f64,
    /// PPO epochs over each rollout.
    pub n_updates_per_iteration: usize,
    /// Clip range ε of the surrogate objective, > 0.
    pub clip: f64,
    /// Anneal the clip range linearly from `clip` toward 0 over the run, as the lr is annealed
    /// (SB3's `clip_range: lin_x`); false = constant.
    pub anneal_clip: bool,
    /// Initial learning rate of Adam, > 0.
    pub lr: f64,
    /// Final learning rate: decays linearly from lr toward min_lr over the run (min_lr = lr:
    /// constant).
    pub min_lr: f64,
    /// "linear" (lr → min_lr over the run) or "adaptive" (set by the approx KL, see target_kl).
    pub lr_schedule: LrSchedule,
    /// The approx KL per iteration the adaptive schedule steers toward, > 0 (rl_games: 0.008).
    pub target_kl: f64,
    /// Split each epoch into minibatches of batch_size; false = one full-rollout batch.
    pub batchify: bool,
    /// Minibatch size when batchify, in [1, rollout_len].
    pub batch_size: usize,
    /// Clip gradients to a global L2 norm of max_grad (each network's, or both together: see
    /// grad_clip).
    pub clip_grad: bool,
    /// Gradient norm limit when clip_grad, > 0.
    pub max_grad: f64,
    /// "per_network" (each network's gradient clipped apart, as two optimizers would) or "joint"
    /// (one norm over both, CleanRL's clip_grad_norm_ of the whole model).
    pub grad_clip: GradClip,
    /// Stop an iteration's epochs once the approximate KL after an epoch exceeds this (> 0; inf =
    /// never).
    pub max_kl_divergence: f64,
    /// Hidden-layer widths of the policy network, 1 to 8 layers (the report's [64, 64]; rl-zoo
    /// uses [256, 256] on some tasks).
    pub policy_hidden: Vec<usize>,
    /// Hidden-layer widths of the value network.
    pub value_hidden: Vec<usize>,
    /// Entropy bonus coefficient in the policy loss, ≥ 0.
    pub ent_coeff: f64,
    /// Weight of the value loss (½·MSE) in the total loss, > 0. 1 keeps ours: the networks share
    /// nothing and are clipped apart, so it only matters with grad_clip = "joint" (CleanRL: 0.5).
    pub vf_coef: f64,
    /// Clip the value loss as CleanRL's clip_vloss does: V may move at most vf_clip from the value
    /// the rollout was valued with.
    pub clip_vloss: bool,
    /// The value clip range when clip_vloss, > 0 (CleanRL uses the surrogate's clip, 0.2).
    pub vf_clip: f64,
    /// "gae" or "classic".
    pub advantage_calc: AdvantageCalc,
    /// Normalize advantages per minibatch (mean 0, std 1; CleanRL, SB3); false = as estimated
    /// (Tianshou's MuJoCo PPO).
    pub normalize_advantages: bool,
    /// The std of that normalization: "population" (÷n) or "sample" (÷(n − 1), PyTorch's
    /// `std()` as SB3 and CleanRL use it).
    pub advantage_std: AdvantageStd,
    /// Value the states anew before each later epoch and recompute advantages and returns from
    /// the same scaled rewards (Tianshou; "What Matters in On-Policy RL", Andrychowicz et al.
    /// 2021); false = once per rollout.
    pub recompute_advantages: bool,
    /// true: state-independent log-std is learned (initialized to ln std_start); false: fixed std
    /// decayed linearly from std_start to std_end over the run.
    pub learn_std: bool,
    /// Initial standard deviation of the Gaussian policy, > 0.
    pub std_start: f64,
    /// Final standard deviation when learn_std = false, > 0.
    pub std_end: f64,
    /// tanh activations in both networks; false = ReLU.
    pub tanh_acts: bool,
    /// Orthogonal weights (gains √2 / 0.01 / 1, zero biases; SB3's ortho_init); false =
    /// PyTorch's nn.Linear default, U(±1/√fan_in) for weights and biases (SB3's
    /// ortho_init = False, as rl-zoo's tuned recipes use).
    pub ortho_init: bool,
    /// Normalize observations by running mean/variance (clipped to ±10).
    pub normalize_obs: bool,
    /// The observation statistics weigh at most this many steps: their count is capped at it
    /// after each rollout joins them, so they keep following the observations of a long run
    /// (an exponential average over about this many steps) instead of freezing at the mean of
    /// everything seen; inf = every step weighs the same (Gymnasium's and SB3's running mean).
    pub obs_norm_window: f64,
    /// Divide rewards by the running std of the discounted return (clipped to ±10).
    pub normalize_reward: bool,
    /// The value network learns returns divided by the running std of the returns, and its
    /// values are multiplied back before advantages are estimated, so advantages stay in the
    /// rewards' units (Tianshou's rew_norm, OpenAI Baselines' value normalization without the
    /// mean); usually with normalize_reward = false.
    pub normalize_value: bool,
    /// When reward scaling's return accumulator starts over: "episode" (termination or
    /// truncation, SB3) or "termination" (Gymnasium's NormalizeReward, CleanRL).
    pub reward_norm_reset: RewardNormReset,
    /// In which order the streams of a round are scaled: "stream" (one after the other) or
    /// "lockstep" (step t of every stream at once, as VecNormalize steps its environments).
    pub reward_norm_order: RewardNormOrder,
    /// Threads of the learner's update: 1; 2 (the value network on the second, the same numbers
    /// as 1); more: each minibatch's columns split among them (at most one per 8 columns), whose
    /// numbers depend on the count; 0 = the learner host's cores. Part of what makes a run
    /// reproducible: set it to reproduce a run on a host with another core count.
    pub learner_threads: usize,
    /// Steps per trajectory chunk an actor publishes (distributed runtime).
    pub chunk_len: usize,
    /// Chunks collected with a policy older than this many versions are dropped (0: only the
    /// current policy's; actors then collect a fixed share per iteration and wait, which keeps runs
    /// deterministic; > 0: actors collect continuously, overlapping collection with learning).
    pub max_policy_lag: u64,
    /// With max_policy_lag = 1: round k is collected with exactly the weights of version k − 1
    /// while the learner trains on round k − 1, so collection and update overlap and the run
    /// stays deterministic given seed and actor count. false: with max_policy_lag > 0 actors take
    /// newer weights mid-round, which depends on timing.
    pub pipelined: bool,
    /// With max_policy_lag > 0, what a stale sample's ratio is taken against: "behaviour" (the
    /// policy that collected it) or "decoupled" (the policy at the start of the update, weighted
    /// by π_that / π_behaviour). No effect with max_policy_lag = 0.
    pub lag_objective: LagObjective,
    /// Write a checkpoint every this many iterations (distributed runtime; the final one always).
    pub checkpoint_every: u64,
    /// Most actors a run can hold at once (sizes the shared-memory services).
    pub max_actors: usize,
    /// Seconds a peer (actor or learner) may show no sign of life (heartbeat, epoch or iteration
    /// report) before the orchestrator evicts it; spawned ones are then killed and restarted.
    /// Also how long a round may get no chunk before the learner raises every actor's share.
    pub lease_s: f64,
    /// Record one deterministic evaluation episode every this many iterations into
    /// `<run dir>/videos/` (the policy as `iter-NNNNNN.safetensors`, the video as `.mp4`); 0 = never.
    /// Learning is unchanged; the rendering runs beside the run on the same cores.
    pub video_every: u64,
    /// Keep the policy every this many iterations as `<run dir>/policies/iter-NNNNNN.safetensors`,
    /// for `orchestrator eval --run D --curve` (a deterministic evaluation curve); 0 = never.
    /// Learning is unchanged.
    pub policy_every: u64,
    /// Score the policy every this many iterations: `eval_episodes` deterministic episodes on
    /// seeds of their own, in a separate evaluation process (metrics.csv's eval_* columns,
    /// TensorBoard, and the best so far as best.safetensors and best.onnx); 0 = never. Learning
    /// is unchanged.
    pub eval_every: u64,
    /// Episodes of each evaluation (eval_every), ≥ 1.
    pub eval_episodes: usize,
    /// Stop after the first iteration that ends past this many seconds of the run's wall clock
    /// (everything of the run counted, time before a resume included), with the checkpoint, the
    /// model and summary.json as at the end; inf = never.
    pub max_wall_s: f64,
    /// Returns whose first crossing summary.json records, by the training return (the last 100
    /// episodes, once 100 have ended) and, with eval_every, the evaluation's.
    pub score_thresholds: Vec<f64>,
    /// Task parameter overrides (Gymnasium keyword names), e.g. ctrl_cost_weight; `actor tasks`
    /// lists each task's.
    pub task_params: TaskParams,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            task: "Hopper".into(),
            seed: 1,
            total_timesteps: 1_000_000,
            rollout_len: 2048,
            max_episode_len: None,
            gamma: 0.99,
            gae_lambda: 0.95,
            n_updates_per_iteration: 10,
            clip: 0.2,
            anneal_clip: false,
            lr: 3e-4,
            min_lr: 0.0,
            lr_schedule: LrSchedule::Linear,
            target_kl: 0.008,
            batchify: true,
            batch_size: 64,
            clip_grad: true,
            max_grad: 0.5,
            grad_clip: GradClip::PerNetwork,
            max_kl_divergence: f64::INFINITY,
            policy_hidden: vec![64, 64],
            value_hidden: vec![64, 64],
            ent_coeff: 0.0,
            vf_coef: 1.0,
            clip_vloss: false,
            vf_clip: 0.2,
            advantage_calc: AdvantageCalc::Gae,
            normalize_advantages: true,
            advantage_std: AdvantageStd::Population,
            recompute_advantages: false,
            learn_std: true,
            std_start: 1.0,
            std_end: 1.0,
            tanh_acts: true,
            ortho_init: true,
            normalize_obs: true,
            obs_norm_window: f64::INFINITY,
            normalize_reward: true,
            normalize_value: false,
            reward_norm_reset: RewardNormReset::Episode,
            reward_norm_order: RewardNormOrder::Stream,
            learner_threads: 0,
            chunk_len: 512,
            max_policy_lag: 0,
            pipelined: false,
            lag_objective: LagObjective::Behaviour,
            checkpoint_every: 1,
            max_actors: 64,
            lease_s: 5.0,
            video_every: 0,
            policy_every: 0,
            eval_every: 0,
            eval_episodes: 10,
            max_wall_s: f64::INFINITY,
            score_thresholds: Vec::new(),
            task_params: TaskParams::default(),
        }
    }
}

/// A configuration that cannot be used; the message names the key and what it accepts.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("--set {0}: expected key=value (e.g. --set lr=1e-3)")]
    SetSyntax(String),
    #[error("{key} = {value}: {rule}")]
    Invalid {
        key: &'static str,
        value: String,
        rule: &'static str,
    },
}

impl PpoConfig {
    /// Reads `file` (if any) over the defaults, then the file's `[per_task.<task>]` table for the
    /// run's task, then applies `sets` ("key=value", TOML values; bare words are strings; dotted
    /// keys reach tables: task_params.ctrl_cost_weight=0.01), then validates. Every per-task
    /// table is checked, not only the run's.
    pub fn load(file: Option<&Path>, sets: &[String]) -> Result<PpoConfig, ConfigError> {
        PpoConfig::load_checking_tasks(file, sets, &|_, _| Ok(()))
    }

    /// [`PpoConfig::load`], with each `[per_task.<task>]` table also passed to `check_task`, with
    /// the config it resolves to (over the file for the run's task, else over the built-in
    /// defaults): its error (task names and task parameters are not this crate's to know) becomes
    /// the load's error.
    pub fn load_checking_tasks(
        file: Option<&Path>,
        sets: &[String],
        check_task: &dyn Fn(&str, &PpoConfig) -> Result<(), String>,
    ) -> Result<PpoConfig, ConfigError> {
        let origin = match file {
            Some(path) => path.display().to_string(),
            None => "config".to_string(),
        };
        let mut table = match file {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                    path: origin.clone(),
                    source,
                })?;
                parse_table(&text, &origin)?
            }
            // The shipped default, with its per-task tables, is the built-in one.
            None => parse_table(DEFAULT_TOML, "configs/default.toml (built in)")?,
        };
        let per_task = take_per_task(&mut table, &origin)?;
        for set in sets {
            apply_set(&mut table, set)?;
        }
        let task = match table.get("task") {
            Some(toml::Value::String(t)) => t.clone(),
            _ => PpoConfig::default().task,
        };
        // Another task's table is checked over the built-in defaults: keys, types and ranges
        // (this run's own total_timesteps or --set must not make it fail).
        let defaults =
            toml::Table::try_from(PpoConfig::default()).map_err(|e| ConfigError::Parse {
                origin: origin.clone(),
                message: e.to_string(),
            })?;
        let mut chosen = None;
        for (name, overrides) in &per_task {
            let table_origin = format!("{origin} [{PER_TASK}.{name}]");
            let own = task_key(name) == task_key(&task);
            let mut merged = if own { table.clone() } else { defaults.clone() };
            merge(&mut merged, overrides);
            if own {
                for set in sets {
                    apply_set(&mut merged, set)?;
                }
            }
            let config = from_table(&merged, &table_origin)?;
            check_task(name, &config).map_err(|why| ConfigError::Parse {
                origin: origin.clone(),
                message: format!("[{PER_TASK}.{name}] {why}"),
            })?;
            if own {
                chosen = Some(config);
            }
        }
        match chosen {
            Some(config) => Ok(config),
            None => from_table(&table, &origin),
        }
    }

    /// Parses a TOML document (no file, no overrides) and validates it.
    pub fn from_toml(text: &str) -> Result<PpoConfig, ConfigError> {
        let config: PpoConfig =
            toml::from_str(text).map_err(|e| parse_error("config", text, &e, true))?;
        config.validate()?;
        Ok(config)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("PpoConfig serializes to TOML")
    }

    /// A member's lease (`lease_s`): how long it may show no sign of life before it is evicted.
    pub fn lease(&self) -> std::time::Duration {
        std::time::Duration::from_secs_f64(self.lease_s)
    }

    /// How often a host's bridge is checked and its weights asked for again: twice per lease.
    pub fn relay_every(&self) -> std::time::Duration {
        self.lease() / 2
    }

    /// How often a peer shows a sign of life: four times per lease, at least once a second.
    pub fn heartbeat_every(&self) -> std::time::Duration {
        std::time::Duration::from_secs_f64((self.lease_s / 4.0).min(1.0))
    }

    /// Number of iterations (updates) of the run.
    pub fn iterations(&self) -> u64 {
        self.total_timesteps / self.rollout_len as u64
    }

    /// Linear schedule from `start` at iteration 0 toward `end`, which it reaches when the run
    /// ends (as CleanRL anneals): iteration i of N gets start + (end − start) · i / N, so the last
    /// update still moves when end = 0.
    pub fn anneal(&self, start: f64, end: f64, iteration: u64) -> f64 {
        let frac = (iteration as f64 / self.iterations().max(1) as f64).min(1.0);
        start + (end - start) * frac
    }

    /// Adam's learning rate at an iteration (0-based) under the linear schedule; the adaptive
    /// one starts at lr and moves by [`PpoConfig::adapt_lr`].
    pub fn lr_at(&self, iteration: u64) -> f64 {
        self.anneal(self.lr, self.min_lr, iteration)
    }

    /// The adaptive schedule's next learning rate after an iteration run with `lr` whose policy
    /// moved by `approx_kl` (a NaN KL, from an iteration without epochs, keeps it).
    pub fn adapt_lr(&self, lr: f64, approx_kl: f64) -> f64 {
        let (floor, ceiling) = (self.min_lr.max(ADAPTIVE_LR_FLOOR), ADAPTIVE_LR_CEILING);
        let next = if approx_kl > 2.0 * self.target_kl {
            lr / 1.5
        } else if approx_kl < self.target_kl / 2.0 {
            lr * 1.5
        } else {
            lr
        };
        next.clamp(floor.min(ceiling), ceiling)
    }

    /// Whether a run whose wall clock reads `wall_s` has spent its budget (max_wall_s).
    pub fn past_wall_budget(&self, wall_s: f64) -> bool {
        wall_s > self.max_wall_s
    }

    /// The surrogate's clip range at an iteration (0-based).
    pub fn clip_at(&self, iteration: u64) -> f64 {
        if self.anneal_clip {
            self.anneal(self.clip, 0.0, iteration)
        } else {
            self.clip
        }
    }

    /// The fixed policy std at an iteration when learn_std = false.
    pub fn std_at(&self, iteration: u64) -> f64 {
        self.anneal(self.std_start, self.std_end, iteration)
    }
}

/// One key's range: whether a configuration keeps it, its value as the error shows it, and the
/// rule in words.
struct Rule {
    key: &'static str,
    ok: bool,
    value: String,
    rule: &'static str,
}

impl Rule {
    fn new(key: &'static str, ok: bool, value: impl std::fmt::Display, rule: &'static str) -> Rule {
        Rule {
            key,
            ok,
            value: value.to_string(),
            rule,
        }
    }
}

/// The range of every key: [`PpoConfig::validate`] and its rules.
impl PpoConfig {
    /// Rejects values outside each key's range; NaN is rejected everywhere. The first rule a
    /// value breaks, in the order of [`PpoConfig::rules`], is the error.
    /// Samples per minibatch of a full rollout: batch_size, or the rollout with batchify off.
    pub fn minibatch_size(&self) -> usize {
        if self.batchify {
            self.batch_size
        } else {
            self.rollout_len
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        match self.rules().into_iter().find(|r| !r.ok) {
            Some(r) => Err(ConfigError::Invalid {
                key: r.key,
                value: r.value,
                rule: r.rule,
            }),
            None => Ok(()),
        }
    }

    /// Every key's rule, with whether this configuration keeps it, in the order they are checked.
    fn rules(&self) -> Vec<Rule> {
        let groups = [
            self.rollout_rules(),
            self.network_rules(),
            self.runtime_rules(),
        ];
        groups.into_iter().flatten().collect()
    }

    /// The task, the rollout, the advantages and the optimizer.
    fn rollout_rules(&self) -> Vec<Rule> {
        let c = self;
        let finite_positive = |x: f64| x > 0.0 && x.is_finite();
        let positive_rule = "must be a finite number > 0";
        vec![
            Rule::new(
                "task",
                !c.task.trim().is_empty(),
                "\"\"",
                "must name a task, e.g. Hopper",
            ),
            Rule::new(
                "rollout_len",
                c.rollout_len >= 1,
                c.rollout_len,
                "must be ≥ 1",
            ),
            Rule::new(
                "total_timesteps",
                c.total_timesteps >= c.rollout_len as u64,
                c.total_timesteps,
                "must be ≥ rollout_len (one iteration)",
            ),
            Rule::new(
                "max_episode_len",
                c.max_episode_len != Some(0),
                0,
                "must be ≥ 1 (or absent for the task's limit)",
            ),
            Rule::new(
                "gamma",
                c.gamma > 0.0 && c.gamma <= 1.0,
                c.gamma,
                "must be in (0, 1]",
            ),
            Rule::new(
                "gae_lambda",
                (0.0..=1.0).contains(&c.gae_lambda),
                c.gae_lambda,
                "must be in [0, 1]",
            ),
            Rule::new(
                "n_updates_per_iteration",
                c.n_updates_per_iteration >= 1,
                c.n_updates_per_iteration,
                "must be ≥ 1",
            ),
            Rule::new("clip", finite_positive(c.clip), c.clip, positive_rule),
            Rule::new("lr", finite_positive(c.lr), c.lr, positive_rule),
            Rule::new(
                "min_lr",
                c.min_lr >= 0.0 && c.min_lr <= c.lr,
                c.min_lr,
                "must be in [0, lr]",
            ),
            Rule::new(
                "target_kl",
                finite_positive(c.target_kl),
                c.target_kl,
                positive_rule,
            ),
            Rule::new(
                "batch_size",
                !c.batchify || (1..=c.rollout_len).contains(&c.batch_size),
                c.batch_size,
                "must be in [1, rollout_len] when batchify = true",
            ),
            Rule::new(
                "max_grad",
                finite_positive(c.max_grad),
                c.max_grad,
                positive_rule,
            ),
        ]
    }

    /// The networks, the loss and the policy's std.
    fn network_rules(&self) -> Vec<Rule> {
        let c = self;
        let finite_positive = |x: f64| x > 0.0 && x.is_finite();
        let positive_rule = "must be a finite number > 0";
        let widths_ok = |w: &[usize]| {
            !w.is_empty() && w.len() <= 8 && w.iter().all(|&w| (1..=4096).contains(&w))
        };
        // policy::layout's MAX_DEPTH and MAX_WIDTH.
        let widths_rule = "must be 1 to 8 widths of 1 to 4096 units, e.g. [64, 64]";
        vec![
            Rule::new(
                "policy_hidden",
                widths_ok(&c.policy_hidden),
                format!("{:?}", c.policy_hidden),
                widths_rule,
            ),
            Rule::new(
                "value_hidden",
                widths_ok(&c.value_hidden),
                format!("{:?}", c.value_hidden),
                widths_rule,
            ),
            Rule::new(
                "vf_coef",
                finite_positive(c.vf_coef),
                c.vf_coef,
                positive_rule,
            ),
            Rule::new(
                "vf_clip",
                finite_positive(c.vf_clip),
                c.vf_clip,
                positive_rule,
            ),
            Rule::new(
                "max_kl_divergence",
                c.max_kl_divergence > 0.0,
                c.max_kl_divergence,
                "must be > 0 (inf: never stop early)",
            ),
            Rule::new(
                "ent_coeff",
                c.ent_coeff >= 0.0 && c.ent_coeff.is_finite(),
                c.ent_coeff,
                "must be a finite number ≥ 0",
            ),
            Rule::new(
                "std_start",
                finite_positive(c.std_start),
                c.std_start,
                positive_rule,
            ),
            Rule::new(
                "std_end",
                finite_positive(c.std_end),
                c.std_end,
                positive_rule,
            ),
        ]
    }

    /// Chunks, policy lag, checkpoints, membership.
    fn runtime_rules(&self) -> Vec<Rule> {
        let c = self;
        vec![
            Rule::new(
                "learner_threads",
                c.learner_threads <= 1024,
                c.learner_threads,
                "must be in [0, 1024] (0: the learner host's cores)",
            ),
            Rule::new("chunk_len", c.chunk_len >= 1, c.chunk_len, "must be ≥ 1"),
            Rule::new(
                "max_policy_lag",
                !c.pipelined || c.max_policy_lag == 1,
                c.max_policy_lag,
                "must be 1 with pipelined = true (chunks are then exactly one version old)",
            ),
            Rule::new(
                "checkpoint_every",
                c.checkpoint_every >= 1,
                c.checkpoint_every,
                "must be ≥ 1",
            ),
            Rule::new(
                "max_actors",
                (1..=1024).contains(&c.max_actors),
                c.max_actors,
                "must be in [1, 1024]",
            ),
            Rule::new(
                "lease_s",
                (0.5..=3600.0).contains(&c.lease_s),
                c.lease_s,
                "must be in [0.5, 3600] seconds",
            ),
            Rule::new(
                "obs_norm_window",
                c.obs_norm_window >= 1.0,
                c.obs_norm_window,
                "must be ≥ 1 step (inf: every step seen weighs the same)",
            ),
            Rule::new(
                "max_wall_s",
                c.max_wall_s > 0.0,
                c.max_wall_s,
                "must be > 0 seconds (inf: no wall budget)",
            ),
            Rule::new(
                "score_thresholds",
                c.score_thresholds.iter().all(|t| t.is_finite()),
                format!("{:?}", c.score_thresholds),
                "must be finite returns, e.g. [1000, 3000]",
            ),
            Rule::new(
                "eval_episodes",
                (1..=10_000).contains(&c.eval_episodes),
                c.eval_episodes,
                "must be in [1, 10000]",
            ),
        ]
    }
}

/// The adaptive lr schedule's bounds (rl_games' AdaptiveScheduler); min_lr raises the floor.
pub const ADAPTIVE_LR_FLOOR: f64 = 1e-6;
pub const ADAPTIVE_LR_CEILING: f64 = 1e-2;

/// configs/default.toml, built in: `up` without `--config` uses it, per-task tables included.
pub const DEFAULT_TOML: &str = include_str!("../../configs/default.toml");

/// The table of per-task overrides in a config file: `[per_task.Swimmer]` applies when the
/// run's task is Swimmer (case-insensitive, "-v5" accepted); `--set` still wins over it.
pub const PER_TASK: &str = "per_task";

/// A task name as compared: lower case, without Gymnasium's "-v5" suffix.
pub fn task_key(name: &str) -> String {
    let lower = name.trim().to_ascii_lowercase();
    lower.strip_suffix("-v5").unwrap_or(&lower).to_string()
}

fn take_per_task(
    table: &mut toml::Table,
    origin: &str,
) -> Result<BTreeMap<String, toml::Table>, ConfigError> {
    let bad = |message: String| ConfigError::Parse {
        origin: origin.to_string(),
        message,
    };
    let Some(value) = table.remove(PER_TASK) else {
        return Ok(BTreeMap::new());
    };
    let toml::Value::Table(entries) = value else {
        return Err(bad(format!(
            "`{PER_TASK}` must be tables such as [{PER_TASK}.Swimmer]"
        )));
    };
    let mut out = BTreeMap::new();
    for (name, entry) in entries {
        let toml::Value::Table(entry) = entry else {
            return Err(bad(format!(
                "`{PER_TASK}.{name}` must be a table of config keys ([{PER_TASK}.{name}])"
            )));
        };
        if entry.contains_key("task") || entry.contains_key(PER_TASK) {
            return Err(bad(format!(
                "[{PER_TASK}.{name}] may not set `task` or `{PER_TASK}`"
            )));
        }
        out.insert(name, entry);
    }
    Ok(out)
}

/// Overrides `base` with `overrides`, key by key inside tables (task_params).
fn merge(base: &mut toml::Table, overrides: &toml::Table) {
    for (key, value) in overrides {
        match (base.get_mut(key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(key.clone(), value.clone());
            }
        }
    }
}

/// A config from a table, through text so a type error can point at the offending line.
fn from_table(table: &toml::Table, origin: &str) -> Result<PpoConfig, ConfigError> {
    let text = toml::to_string(table).map_err(|e| ConfigError::Parse {
        origin: origin.to_string(),
        message: e.to_string(),
    })?;
    let config: PpoConfig =
        toml::from_str(&text).map_err(|e| parse_error(origin, &text, &e, false))?;
    config.validate()?;
    Ok(config)
}

fn parse_table(text: &str, origin: &str) -> Result<toml::Table, ConfigError> {
    text.parse::<toml::Table>()
        .map_err(|e| parse_error(origin, text, &e, true))
}

/// One line: what is wrong, and the line of the document where it is.
/// `numbered`: `text` is the user's file, so its line numbers mean something to them.
fn parse_error(origin: &str, text: &str, e: &toml::de::Error, numbered: bool) -> ConfigError {
    let mut message = e.message().trim().to_string();
    if let Some(span) = e.span() {
        let at = span.start.min(text.len());
        let start = text[..at].rfind('\n').map_or(0, |i| i + 1);
        let end = text[start..].find('\n').map_or(text.len(), |i| start + i);
        let line_no = text[..start].matches('\n').count() + 1;
        let line = text[start..end].trim();
        message = if numbered {
            format!("{message} (line {line_no}: `{line}`)")
        } else {
            format!("{message} (at `{line}`)")
        };
    }
    ConfigError::Parse {
        origin: origin.to_string(),
        message,
    }
}

fn apply_set(table: &mut toml::Table, set: &str) -> Result<(), ConfigError> {
    let (key, value) = set
        .split_once('=')
        .ok_or_else(|| ConfigError::SetSyntax(set.to_string()))?;
    let key = key.trim();
    if key.is_empty() {
        return Err(ConfigError::SetSyntax(set.to_string()));
    }
    // A TOML value if it parses as one, else the text as a string (so task=Hopper works).
    let value = match format!("v = {}", value.trim()).parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").expect("parsed key"),
        Err(_) => toml::Value::String(value.trim().to_string()),
    };
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().expect("non-empty key");
    let mut node = table;
    for part in parts {
        node = node
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| ConfigError::Parse {
                origin: format!("--set {set}"),
                message: format!("{part} is not a table"),
            })?;
    }
    node.insert(last.to_string(), value);
    Ok(())
}
