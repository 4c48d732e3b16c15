//! The Gymnasium-v5 MuJoCo tasks, equal to Gymnasium 1.4.0's `*-v5` defaults.
//!
//! A task is a declarative [`TaskSpec`] (see [`specs`], the one place a task is defined): model
//! file, frame skip, its parameters with their defaults, observation parts, named reward terms, a
//! health rule and a reset-noise rule. [`Env`] interprets a spec the way Gymnasium's `MujocoEnv` +
//! `TimeLimit` do: the action is written to `ctrl` as given (MuJoCo's ctrlrange clamps it, the
//! control cost sees it unclipped), `frame_skip` `mj_step`s, then `mj_rnePostConstraint`;
//! truncation by `max_episode_len` is kept apart from termination.

mod specs;

use std::ops::Range;
use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;
pub use protocol::config::{ParamValue, TaskParams};
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

pub use specs::TASKS;

/// Marks a slice that runs to the end of its array (`qpos[1:]` in Gymnasium's code).
pub const END: usize = usize::MAX;

/// A per-body array of MuJoCo's data, read row by row (one row of 10 or 6 numbers per body).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BodyField {
    /// `cinert`: com-based inertia and mass (10 per body).
    Cinert,
    /// `cvel`: com-based velocity, rotational then linear (6 per body).
    Cvel,
    /// `cfrc_ext`: com-based external (contact) force (6 per body), after `mj_rnePostConstraint`.
    CfrcExt,
}

/// One piece of an observation, written in order.
#[derive(Debug, Clone)]
pub enum ObsPart {
    /// `qpos[range]`.
    Qpos(Range<usize>),
    /// `cos(qpos[range])`.
    CosQpos(Range<usize>),
    /// `sin(qpos[range])`.
    SinQpos(Range<usize>),
    /// `qvel[range]`, clipped to `±clip` when given.
    Qvel(Range<usize>, Option<f64>),
    /// `qfrc_constraint[range]`, clipped to `±clip` when given.
    QfrcConstraint(Range<usize>, Option<f64>),
    /// `qfrc_actuator[range]`.
    QfrcActuator(Range<usize>),
    /// `field[bodies].flatten()`, each number clipped to the range parameter named by `clip`.
    Bodies {
        field: BodyField,
        bodies: Range<usize>,
        clip: Option<&'static str>,
    },
    /// `part`, left out when the switch parameter named `switch` is false (Gymnasium's
    /// `include_*_in_observation`).
    Optional {
        switch: &'static str,
        part: &'static ObsPart,
    },
    /// `xpos[body]`: a body frame's position (Gymnasium's `get_body_com`).
    BodyPos(&'static str),
    /// `(xpos[body] - xpos[minus])[..dims]`: a body's position relative to another.
    BodyDelta {
        body: &'static str,
        minus: &'static str,
        dims: usize,
    },
}

impl ObsPart {
    /// The parameters this part reads.
    pub fn params(&self) -> Vec<&'static str> {
        match self {
            ObsPart::Bodies { clip, .. } => clip.iter().copied().collect(),
            ObsPart::Optional { switch, part } => {
                std::iter::once(*switch).chain(part.params()).collect()
            }
            _ => Vec::new(),
        }
    }
}

/// Where a forward reward measures the x coordinate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Position {
    /// `qpos[0]` (the planar tasks).
    Qpos0,
    /// `xpos[body][0]` (Ant's `main_body`).
    Body(&'static str),
    /// The mass-weighted mean of `xipos` over all bodies, x (Humanoid's `mass_center`).
    MassCentre,
}

/// One named reward term; the reward is their sum in the order listed. A term reads the
/// parameters named in its doc; the task must declare them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RewardTerm {
    /// `reward_forward`: forward_reward_weight × (x_after − x_before) / dt.
    Forward(Position),
    /// `reward_survive`: healthy_reward × is_healthy.
    Healthy,
    /// `reward_ctrl`: −ctrl_cost_weight × Σ action².
    CtrlCost,
    /// `key`: −clamp(weight × Σ clip(cfrc_ext, force_range)², cost_range) over all bodies; the
    /// names are parameters (Ant clips each force, Humanoid clamps the sum).
    ContactCost {
        key: &'static str,
        weight: &'static str,
        force_range: Option<&'static str>,
        cost_range: Option<&'static str>,
    },
    /// `key`: −‖xpos[body] − xpos[minus]‖ × the parameter `weight`.
    Distance {
        key: &'static str,
        body: &'static str,
        minus: &'static str,
        weight: &'static str,
    },
    /// `reward_ctrl` (Reacher's and Pusher's form): −Σ action² × reward_control_weight.
    ControlPenalty,
    /// `distance_penalty`: −(0.01 x² + (y − 2)²) of site 0 (InvertedDoublePendulum's tip).
    TipDistancePenalty,
    /// `velocity_penalty`: −(0.001 qvel[1]² + 0.005 qvel[2]²).
    VelocityPenalty,
    /// `reward_linup`: qpos[2] / timestep (HumanoidStandup; per physics step, not per dt).
    HeightRate,
    /// `reward_alive`: a constant (HumanoidStandup's + 1, which Gymnasium's info leaves out).
    Constant(f64),
}

impl RewardTerm {
    /// The key Gymnasium's `reward_info` uses for this term.
    pub fn name(self) -> &'static str {
        match self {
            RewardTerm::Forward(_) => "reward_forward",
            RewardTerm::Healthy => "reward_survive",
            RewardTerm::CtrlCost | RewardTerm::ControlPenalty => "reward_ctrl",
            RewardTerm::ContactCost { key, .. } | RewardTerm::Distance { key, .. } => key,
            RewardTerm::TipDistancePenalty => "distance_penalty",
            RewardTerm::VelocityPenalty => "velocity_penalty",
            RewardTerm::HeightRate => "reward_linup",
            RewardTerm::Constant(_) => "reward_alive",
        }
    }

    /// The parameters this term reads.
    pub fn params(self) -> Vec<&'static str> {
        match self {
            RewardTerm::Forward(_) => vec!["forward_reward_weight"],
            RewardTerm::Healthy => vec!["healthy_reward"],
            RewardTerm::CtrlCost => vec!["ctrl_cost_weight"],
            RewardTerm::ContactCost {
                weight,
                force_range,
                cost_range,
                ..
            } => [Some(weight), force_range, cost_range]
                .into_iter()
                .flatten()
                .collect(),
            RewardTerm::Distance { weight, .. } => vec![weight],
            RewardTerm::ControlPenalty => vec!["reward_control_weight"],
            RewardTerm::TipDistancePenalty
            | RewardTerm::VelocityPenalty
            | RewardTerm::HeightRate
            | RewardTerm::Constant(_) => vec![],
        }
    }
}

/// When the agent is healthy; an unhealthy step terminates (if `terminate_when_unhealthy`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Health {
    /// Never terminates (HalfCheetah, Swimmer, Reacher, HumanoidStandup, Pusher).
    Always,
    /// Strictly inside `healthy_z_range` (qpos[1]), `healthy_angle_range` (qpos[2]) and, when the task
    /// has it, `healthy_state_range` for every element of `[qpos, qvel][2:]` (Hopper, Walker2d).
    Ranges,
    /// The torso height qpos[2] inside `healthy_z_range`: `inclusive` of its ends or strictly, and
    /// with `finite`, every element of qpos and qvel finite (Ant: both; Humanoid: neither).
    TorsoHeight { inclusive: bool, finite: bool },
    /// Every element of qpos and qvel finite and |qpos[1]| ≤ 0.2 (InvertedPendulum).
    PoleUpright,
    /// The tip (site 0) has height y > 1 (InvertedDoublePendulum).
    TipAbove,
}

impl Health {
    /// The parameters this rule reads (a task may lack the optional healthy_state_range).
    pub fn params(self) -> &'static [&'static str] {
        match self {
            Health::Always | Health::PoleUpright | Health::TipAbove => &[],
            Health::Ranges => &["healthy_z_range", "healthy_angle_range"],
            Health::TorsoHeight { .. } => &["healthy_z_range"],
        }
    }
}

/// How a reset perturbs qpos0 and zero velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ResetNoise {
    /// qpos += U(−s, s), then qvel += U(−s, s); s = reset_noise_scale.
    Uniform,
    /// qpos += U(−s, s), then qvel += s · N(0, 1).
    UniformNormal,
    /// Reacher: arm qpos += U(−0.1, 0.1); goal drawn from U(−0.2, 0.2)² until ‖goal‖ < 0.2;
    /// qvel += U(−0.005, 0.005) with the goal's velocity zero.
    ReacherGoal,
    /// Pusher: the object at (U(−0.3, 0), U(−0.2, 0.2)) drawn until it is more than 0.17 from the
    /// goal at (0, 0); qvel += U(−0.005, 0.005) with the object's and goal's velocity zero.
    PusherObject,
}

impl ResetNoise {
    pub fn params(self) -> &'static [&'static str] {
        match self {
            ResetNoise::Uniform | ResetNoise::UniformNormal => &["reset_noise_scale"],
            ResetNoise::ReacherGoal | ResetNoise::PusherObject => &[],
        }
    }
}

/// What values a parameter accepts beyond its kind (its default's kind).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// A finite number (weights).
    Finite,
    /// A finite number ≥ 0 (scales).
    NonNegative,
    /// A range with low < high, ±inf allowed.
    Ordered,
    /// true or false.
    Switch,
}

/// A parameter a task exposes, under Gymnasium's keyword name, with Gymnasium's default.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Param {
    pub name: &'static str,
    pub default: ParamValue,
    pub rule: Rule,
}

impl Param {
    /// A weight: any finite number.
    pub const fn weight(name: &'static str, default: f64) -> Param {
        Param {
            name,
            default: ParamValue::Number(default),
            rule: Rule::Finite,
        }
    }

    /// A scale: a finite number ≥ 0.
    pub const fn scale(name: &'static str, default: f64) -> Param {
        Param {
            name,
            default: ParamValue::Number(default),
            rule: Rule::NonNegative,
        }
    }

    /// A range [low, high].
    pub const fn range(name: &'static str, low: f64, high: f64) -> Param {
        Param {
            name,
            default: ParamValue::Range(low, high),
            rule: Rule::Ordered,
        }
    }

    pub const fn switch(name: &'static str, default: bool) -> Param {
        Param {
            name,
            default: ParamValue::Bool(default),
            rule: Rule::Switch,
        }
    }

    /// `value` if this parameter accepts it, else why not.
    fn check(&self, value: ParamValue) -> Result<ParamValue, String> {
        let name = self.name;
        let ok = match (self.rule, value) {
            (Rule::Finite, ParamValue::Number(x)) => x.is_finite(),
            (Rule::NonNegative, ParamValue::Number(x)) => x.is_finite() && x >= 0.0,
            (Rule::Ordered, ParamValue::Range(lo, hi)) => {
                lo.partial_cmp(&hi) == Some(std::cmp::Ordering::Less)
            }
            (Rule::Switch, ParamValue::Bool(_)) => true,
            _ => {
                return Err(format!(
                    "{name} = {value} must be {}, e.g. {}",
                    self.default.kind(),
                    self.default
                ));
            }
        };
        if ok {
            return Ok(value);
        }
        Err(match self.rule {
            Rule::Finite => format!("{name} = {value} must be a finite number"),
            Rule::NonNegative => format!("{name} = {value} must be finite and ≥ 0"),
            Rule::Ordered => {
                format!("{name} = {value} must have low < high (±inf allowed, NaN not)")
            }
            Rule::Switch => unreachable!("a bool is always a valid switch"),
        })
    }
}

/// Gymnasium's `default_camera_config` of a task, for videos: a free camera looking at the median
/// of the geoms from `model.stat.extent` away, then these set. `track_body` makes it follow a
/// body (Gymnasium's `trackbodyid`; see `orchestrator render`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub track_body: Option<usize>,
    pub distance: Option<f64>,
    pub lookat: Option<[f64; 3]>,
    pub elevation: Option<f64>,
}

impl Camera {
    pub const DEFAULT: Camera = Camera {
        track_body: None,
        distance: None,
        lookat: None,
        elevation: None,
    };
}

/// A task, declared: everything that differs between the environments.
#[derive(Debug, Clone)]
pub struct TaskSpec {
    /// Short name, e.g. `Hopper`; `Hopper-v5` is accepted too.
    pub name: &'static str,
    /// Model file in Gymnasium's assets folder.
    pub model_file: &'static str,
    pub frame_skip: usize,
    /// Gymnasium's `max_episode_steps` for the `-v5` id.
    pub max_episode_len: usize,
    /// The parameters a user may override, with Gymnasium's defaults.
    pub params: &'static [Param],
    pub observation: &'static [ObsPart],
    pub rewards: &'static [RewardTerm],
    pub health: Health,
    pub reset: ResetNoise,
    pub camera: Camera,
}

impl TaskSpec {
    /// Gymnasium's id, e.g. `Hopper-v5`.
    pub fn gym_id(&self) -> String {
        format!("{}-v5", self.name)
    }

    /// The names of the parameters this task has.
    pub fn param_names(&self) -> Vec<&'static str> {
        self.params.iter().map(|p| p.name).collect()
    }

    /// Every parameter: its default, with `overrides` applied. An override of a parameter the
    /// task lacks, of the wrong kind or outside its range is an error.
    pub fn resolve_params(&self, overrides: &TaskParams) -> Result<TaskParams, EnvError> {
        let unknown: Vec<&str> = overrides
            .0
            .keys()
            .map(String::as_str)
            .filter(|name| !self.params.iter().any(|p| p.name == *name))
            .collect();
        if !unknown.is_empty() {
            return Err(EnvError::Param(format!(
                "{} has no parameter {}; its parameters are: {}",
                self.gym_id(),
                unknown.join(", "),
                self.param_names().join(", ")
            )));
        }
        let mut resolved = TaskParams::default();
        for p in self.params {
            let value = overrides.get(p.name).unwrap_or(p.default);
            resolved.set(p.name, p.check(value).map_err(EnvError::Param)?);
        }
        Ok(resolved)
    }
}

/// Routes MuJoCo's messages (its warnings, e.g. of an unstable simulation or a deprecated model
/// attribute) into this process's log instead of MUJOCO_LOG.TXT in the working directory.
///
/// # Safety
/// Call it first in `main`, before any thread exists or any model is loaded: it writes MuJoCo's
/// global log handler.
pub unsafe fn route_mujoco_log() {
    use mujoco_rs::wrappers::mj_logging::{MjLogMessage, MjtLogLevel};
    fn handler(m: &MjLogMessage) {
        // MuJoCo formats its own text in ASCII; anything else is dropped rather than panicking
        // across the FFI boundary.
        let text = std::panic::catch_unwind(|| {
            let body = m.body().unwrap_or_default();
            format!(
                "{}{}{body}",
                m.subject(),
                if body.is_empty() { "" } else { ": " }
            )
        })
        .unwrap_or_else(|_| "(a message that is not UTF-8)".to_string());
        match m.level() {
            MjtLogLevel::mjLOG_ERROR => tracing::error!(target: "mujoco", "{text}"),
            // Gymnasium's own Humanoid models use a deprecated compiler attribute (settotalmass):
            // nothing a user can act on, so it is detail, not a warning on every actor's start.
            MjtLogLevel::mjLOG_WARNING if text.contains("is deprecated") => {
                tracing::debug!(target: "mujoco", "{text}")
            }
            MjtLogLevel::mjLOG_WARNING => tracing::warn!(target: "mujoco", "{text}"),
            // Its info messages are compile timings of every model load: debug detail here.
            MjtLogLevel::mjLOG_INFO | MjtLogLevel::mjLOG_DEBUG => {
                tracing::debug!(target: "mujoco", "{text}")
            }
        }
    }
    // SAFETY: the caller guarantees no other thread uses MuJoCo yet.
    unsafe { mujoco_rs::logging::set_log_handler(handler) }
}

/// Looks a task up by `Hopper` or `Hopper-v5`, case-insensitive.
pub fn find_task(name: &str) -> Result<&'static TaskSpec, EnvError> {
    let key = protocol::config::task_key(name);
    TASKS
        .iter()
        .find(|t| t.name.to_ascii_lowercase() == key)
        .ok_or_else(|| EnvError::UnknownTask {
            name: name.to_string(),
            known: TASKS.iter().map(|t| t.name).collect::<Vec<_>>().join(", "),
        })
}

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown task '{name}'; known tasks: {known} (a -v5 suffix is accepted)")]
    UnknownTask { name: String, known: String },
    #[error("task parameter: {0}")]
    Param(String),
    #[error(
        "model file {path} not found; run scripts/setup.sh, or pass --assets DIR / set {ASSETS_ENV}"
    )]
    MissingModel { path: PathBuf },
    #[error("MuJoCo could not load {path}: {message}")]
    Load { path: PathBuf, message: String },
    #[error("the model has no body named '{0}'")]
    MissingBody(&'static str),
    #[error("action has {got} numbers, {task} takes {want}")]
    ActionLen {
        task: String,
        got: usize,
        want: usize,
    },
    #[error("max_episode_len must be ≥ 1")]
    EpisodeLen,
}

/// Environment variable that overrides the asset folder baked in at build time.
pub const ASSETS_ENV: &str = "PPO_ASSETS_DIR";

/// The folder holding Gymnasium's model files: `explicit` (from `--assets`), else `$PPO_ASSETS_DIR`,
/// else the `third_party/assets` that scripts/setup.sh filled when this binary was built.
pub fn assets_dir(explicit: Option<&Path>) -> PathBuf {
    if let Some(dir) = explicit {
        return dir.to_path_buf();
    }
    match std::env::var_os(ASSETS_ENV) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => PathBuf::from(env!("PPO_BUILD_ASSETS_DIR")),
    }
}

/// How to build an [`Env`].
#[derive(Debug, Clone, Default)]
pub struct EnvOptions {
    /// Folder with the model files; see [`assets_dir`].
    pub assets: Option<PathBuf>,
    /// Seed of the reset-noise RNG (PCG64, portable across platforms).
    pub seed: u64,
    /// Every reset sets qpos = qpos0 and qvel = 0 exactly (Reacher's goal too).
    pub zero_reset_noise: bool,
    /// Time limit; `None` takes Gymnasium's (1000, Reacher 50).
    pub max_episode_len: Option<usize>,
    /// Task parameter overrides.
    pub params: TaskParams,
}

/// What one step returns; the observation is read with [`Env::obs`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub reward: f64,
    /// The task ended (unhealthy): do not bootstrap.
    pub terminated: bool,
    /// The time limit ended the episode: bootstrap from the final observation.
    pub truncated: bool,
    /// The simulation became unstable (MuJoCo flagged a bad qpos/qvel/qacc and reset itself, or
    /// the state is not finite). The episode is truncated with reward 0 and `obs()` is the last
    /// good observation, so no non-finite number reaches the learner; reset the env next.
    pub unstable: bool,
}

/// Index ranges resolved against the model, body ids resolved by name, parameters by value.
#[derive(Debug, Clone)]
enum Part {
    Qpos(Range<usize>),
    CosQpos(Range<usize>),
    SinQpos(Range<usize>),
    Qvel(Range<usize>, Option<f64>),
    QfrcConstraint(Range<usize>, Option<f64>),
    QfrcActuator(Range<usize>),
    Bodies {
        field: BodyField,
        bodies: Range<usize>,
        clip: Option<(f64, f64)>,
    },
    BodyPos(usize),
    BodyDelta {
        body: usize,
        minus: usize,
        dims: usize,
    },
}

/// [`Health`] with its ranges resolved.
#[derive(Debug, Clone, Copy)]
enum Check {
    Always,
    Ranges {
        z: (f64, f64),
        angle: (f64, f64),
        state: Option<(f64, f64)>,
    },
    TorsoHeight {
        z: (f64, f64),
        inclusive: bool,
        finite: bool,
    },
    PoleUpright,
    TipAbove,
}

#[derive(Debug, Clone, Copy)]
enum X {
    Qpos0,
    Body(usize),
    MassCentre,
}

#[derive(Debug, Clone, Copy)]
enum Term {
    Forward(X, f64),
    Healthy(f64),
    CtrlCost(f64),
    ContactCost {
        weight: f64,
        force_range: Option<(f64, f64)>,
        cost_range: Option<(f64, f64)>,
    },
    Distance {
        body: usize,
        minus: usize,
        weight: f64,
    },
    ControlPenalty(f64),
    TipDistancePenalty,
    VelocityPenalty,
    HeightRate,
    Constant(f64),
}

/// One environment: a MuJoCo model and data driven by a [`TaskSpec`].
pub struct Env {
    spec: &'static TaskSpec,
    params: TaskParams,
    data: MjData<Box<MjModel>>,
    parts: Vec<Part>,
    terms: Vec<Term>,
    reward_info: Vec<(&'static str, f64)>,
    dt: f64,
    nv: usize,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    obs: Vec<f64>,
    /// The observation before the last step, kept to end an unstable episode on a good state.
    prev_obs: Vec<f64>,
    qpos0: Vec<f64>,
    /// Body masses and their sum, for [`Position::MassCentre`].
    body_mass: Vec<f64>,
    total_mass: f64,
    health: Check,
    terminate_when_unhealthy: bool,
    reset_noise_scale: f64,
    rng: Pcg64,
    zero_reset_noise: bool,
    max_episode_len: usize,
    elapsed: usize,
}

/// A task's resolved parameters, read by name and kind.
struct Resolved<'a> {
    task: &'a TaskSpec,
    params: &'a TaskParams,
}

impl Resolved<'_> {
    fn value(&self, name: &str) -> Result<ParamValue, EnvError> {
        self.params.get(name).ok_or_else(|| {
            EnvError::Param(format!(
                "{} declares no parameter {name}, which its spec reads (a bug in the task table)",
                self.task.gym_id()
            ))
        })
    }

    fn number(&self, name: &str) -> Result<f64, EnvError> {
        match self.value(name)? {
            ParamValue::Number(x) => Ok(x),
            other => Err(EnvError::Param(format!("{name} = {other} is not a number"))),
        }
    }

    fn range(&self, name: &str) -> Result<(f64, f64), EnvError> {
        match self.value(name)? {
            ParamValue::Range(lo, hi) => Ok((lo, hi)),
            other => Err(EnvError::Param(format!("{name} = {other} is not a range"))),
        }
    }

    /// A range the task may lack (healthy_state_range).
    fn optional_range(&self, name: &str) -> Result<Option<(f64, f64)>, EnvError> {
        match self.params.get(name) {
            None => Ok(None),
            Some(_) => self.range(name).map(Some),
        }
    }

    fn switch(&self, name: &str) -> Result<Option<bool>, EnvError> {
        match self.params.get(name) {
            None => Ok(None),
            Some(ParamValue::Bool(b)) => Ok(Some(b)),
            Some(other) => Err(EnvError::Param(format!(
                "{name} = {other} is not true/false"
            ))),
        }
    }
}

impl Env {
    pub fn new(spec: &'static TaskSpec, options: &EnvOptions) -> Result<Env, EnvError> {
        let params = spec.resolve_params(&options.params)?;
        let max_episode_len = options.max_episode_len.unwrap_or(spec.max_episode_len);
        if max_episode_len == 0 {
            return Err(EnvError::EpisodeLen);
        }
        let path = assets_dir(options.assets.as_deref()).join(spec.model_file);
        if !path.is_file() {
            return Err(EnvError::MissingModel { path });
        }
        let model = MjModel::from_xml(&path).map_err(|e| EnvError::Load {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let resolved = Resolved {
            task: spec,
            params: &params,
        };
        let parts = resolve_parts(spec, &model, &resolved)?;
        let terms = resolve_terms(spec, &model, &resolved)?;
        let health = match spec.health {
            Health::Always => Check::Always,
            Health::Ranges => Check::Ranges {
                z: resolved.range("healthy_z_range")?,
                angle: resolved.range("healthy_angle_range")?,
                state: resolved.optional_range("healthy_state_range")?,
            },
            Health::TorsoHeight { inclusive, finite } => Check::TorsoHeight {
                z: resolved.range("healthy_z_range")?,
                inclusive,
                finite,
            },
            Health::PoleUpright => Check::PoleUpright,
            Health::TipAbove => Check::TipAbove,
        };
        let terminate_when_unhealthy = resolved.switch("terminate_when_unhealthy")?.unwrap_or(true);
        let reset_noise_scale = match spec.reset.params() {
            [] => 0.0,
            [name, ..] => resolved.number(name)?,
        };
        let dt = model.opt().timestep * spec.frame_skip as f64;
        let (action_low, action_high) = model
            .actuator_ctrlrange()
            .iter()
            .map(|r| (r[0], r[1]))
            .unzip();
        let qpos0 = model.qpos0().to_vec();
        let body_mass = model.body_mass().to_vec();
        let total_mass = body_mass.iter().sum();
        let nv = model.ffi().nv as usize;
        let data = MjData::new(Box::new(model));
        let mut env = Env {
            spec,
            params,
            data,
            parts,
            reward_info: spec.rewards.iter().map(|t| (t.name(), 0.0)).collect(),
            terms,
            dt,
            nv,
            action_low,
            action_high,
            obs: Vec::new(),
            prev_obs: Vec::new(),
            qpos0,
            body_mass,
            total_mass,
            health,
            terminate_when_unhealthy,
            reset_noise_scale,
            rng: Pcg64::seed_from_u64(options.seed),
            zero_reset_noise: options.zero_reset_noise,
            max_episode_len,
            elapsed: 0,
        };
        env.write_obs();
        Ok(env)
    }

    pub fn spec(&self) -> &'static TaskSpec {
        self.spec
    }

    /// The resolved task parameters (defaults with overrides).
    pub fn params(&self) -> &TaskParams {
        &self.params
    }

    pub fn obs_dim(&self) -> usize {
        self.obs.len()
    }

    pub fn act_dim(&self) -> usize {
        self.action_low.len()
    }

    /// The action bounds (the actuators' ctrlrange), as Gymnasium's action_space.
    pub fn action_bounds(&self) -> (&[f64], &[f64]) {
        (&self.action_low, &self.action_high)
    }

    /// Seconds of simulated time per step: timestep × frame_skip.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn max_episode_len(&self) -> usize {
        self.max_episode_len
    }

    /// Steps taken in the current episode.
    pub fn elapsed(&self) -> usize {
        self.elapsed
    }

    /// The current observation.
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// The named reward terms of the last step, as Gymnasium's `reward_info`.
    pub fn reward_info(&self) -> &[(&'static str, f64)] {
        &self.reward_info
    }

    /// MuJoCo's model and data, for benchmarks and tests that look under the task.
    pub fn mujoco(&mut self) -> &mut MjData<Box<MjModel>> {
        &mut self.data
    }

    /// Starts a new episode: `mj_resetData`, the task's reset noise, `mj_forward`.
    pub fn reset(&mut self) -> &[f64] {
        self.data.reset();
        let mut qpos = self.qpos0.clone();
        let mut qvel = vec![0.0; self.nv];
        if !self.zero_reset_noise {
            self.draw_reset_noise(&mut qpos, &mut qvel);
        }
        self.data.qpos_mut().copy_from_slice(&qpos);
        self.data.qvel_mut().copy_from_slice(&qvel);
        self.data.forward();
        self.elapsed = 0;
        self.write_obs();
        &self.obs
    }

    fn draw_reset_noise(&mut self, qpos: &mut [f64], qvel: &mut [f64]) {
        // numpy's uniform(low, high) is low + (high - low) · U[0, 1).
        fn uniform(rng: &mut Pcg64, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * rng.random::<f64>()
        }
        let rng = &mut self.rng;
        let s = self.reset_noise_scale;
        match self.spec.reset {
            ResetNoise::Uniform => {
                qpos.iter_mut().for_each(|q| *q += uniform(rng, -s, s));
                qvel.iter_mut().for_each(|v| *v += uniform(rng, -s, s));
            }
            ResetNoise::UniformNormal => {
                qpos.iter_mut().for_each(|q| *q += uniform(rng, -s, s));
                qvel.iter_mut()
                    .for_each(|v| *v += s * rng.sample::<f64, _>(StandardNormal));
            }
            ResetNoise::ReacherGoal => {
                qpos.iter_mut().for_each(|q| *q += uniform(rng, -0.1, 0.1));
                let goal = loop {
                    let g = [uniform(rng, -0.2, 0.2), uniform(rng, -0.2, 0.2)];
                    if g[0].hypot(g[1]) < 0.2 {
                        break g;
                    }
                };
                let n = qpos.len();
                qpos[n - 2..].copy_from_slice(&goal);
                qvel.iter_mut()
                    .for_each(|v| *v += uniform(rng, -0.005, 0.005));
                let n = qvel.len();
                qvel[n - 2..].fill(0.0);
            }
            ResetNoise::PusherObject => {
                let object = loop {
                    let o = [uniform(rng, -0.3, 0.0), uniform(rng, -0.2, 0.2)];
                    if o[0].hypot(o[1]) > 0.17 {
                        break o;
                    }
                };
                let n = qpos.len();
                qpos[n - 4..n - 2].copy_from_slice(&object);
                qpos[n - 2..].fill(0.0);
                qvel.iter_mut()
                    .for_each(|v| *v += uniform(rng, -0.005, 0.005));
                let n = qvel.len();
                qvel[n - 4..].fill(0.0);
            }
        }
    }

    /// Applies `action` as given for frame_skip physics steps. The caller resets after a step that
    /// terminated or truncated.
    pub fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        if action.len() != self.act_dim() {
            return Err(EnvError::ActionLen {
                task: self.spec.gym_id(),
                got: action.len(),
                want: self.act_dim(),
            });
        }
        let x_before = self.forward_x();
        let bad_before = self.bad_state_warnings();
        // The observation before this step stays in prev_obs (a swap, not a copy).
        std::mem::swap(&mut self.obs, &mut self.prev_obs);
        self.data.ctrl_mut().copy_from_slice(action);
        for _ in 0..self.spec.frame_skip {
            self.data.step();
        }
        self.data.rne_post_constraint();
        self.write_obs();

        let healthy = self.is_healthy();
        let terminated = !healthy && self.terminate_when_unhealthy;
        let mut reward = 0.0;
        for (i, term) in self.terms.iter().enumerate() {
            let value = self.term_value(*term, action, x_before, healthy);
            self.reward_info[i].1 = value;
            reward += value;
        }
        if self.bad_state_warnings() != bad_before
            || !reward.is_finite()
            || !self.obs.iter().all(|x| x.abs() <= f32::MAX as f64)
        {
            return Ok(self.unstable_step());
        }
        self.elapsed += 1;
        Ok(Step {
            reward,
            terminated,
            truncated: self.elapsed >= self.max_episode_len,
            unstable: false,
        })
    }

    /// MuJoCo's count of bad-qpos/qvel/qacc events: it resets the state when one happens.
    fn bad_state_warnings(&self) -> i64 {
        let w = self.data.warning();
        [
            MjtWarning::mjWARN_BADQPOS,
            MjtWarning::mjWARN_BADQVEL,
            MjtWarning::mjWARN_BADQACC,
        ]
        .iter()
        .map(|&k| w[k as usize].number as i64)
        .sum()
    }

    fn unstable_step(&mut self) -> Step {
        tracing::warn!(
            task = self.spec.name,
            step = self.elapsed,
            "the simulation became unstable (bad qpos/qvel/qacc or a non-finite state); \
             ending the episode as truncated at its last good observation"
        );
        std::mem::swap(&mut self.obs, &mut self.prev_obs);
        for (_, value) in &mut self.reward_info {
            *value = 0.0;
        }
        self.elapsed += 1;
        Step {
            reward: 0.0,
            terminated: false,
            truncated: true,
            unstable: true,
        }
    }

    /// The x coordinate the forward reward differentiates (0 for a task without one).
    fn forward_x(&self) -> f64 {
        let x = self.terms.iter().find_map(|t| match t {
            Term::Forward(x, _) => Some(*x),
            _ => None,
        });
        x.map_or(0.0, |x| self.x_position(x))
    }

    fn x_position(&self, x: X) -> f64 {
        match x {
            X::Qpos0 => self.data.qpos()[0],
            X::Body(b) => self.data.xpos()[b][0],
            X::MassCentre => {
                let xipos = self.data.xipos();
                let moment = self
                    .body_mass
                    .iter()
                    .zip(xipos)
                    .fold(0.0, |acc, (m, p)| acc + m * p[0]);
                moment / self.total_mass
            }
        }
    }

    fn term_value(&self, term: Term, action: &[f64], x_before: f64, healthy: bool) -> f64 {
        let sum_sq = || action.iter().fold(0.0, |acc, a| acc + a * a);
        let qpos = self.data.qpos();
        match term {
            Term::Forward(x, w) => w * ((self.x_position(x) - x_before) / self.dt),
            Term::Healthy(w) => {
                if healthy {
                    w
                } else {
                    0.0
                }
            }
            Term::CtrlCost(w) => -(w * sum_sq()),
            Term::ContactCost {
                weight,
                force_range,
                cost_range,
            } => {
                let (lo, hi) = force_range.unwrap_or((f64::NEG_INFINITY, f64::INFINITY));
                let sum = self.data.cfrc_ext().iter().flatten().fold(0.0, |acc, f| {
                    let f = f.clamp(lo, hi);
                    acc + f * f
                });
                let cost = weight * sum;
                -match cost_range {
                    Some((lo, hi)) => cost.clamp(lo, hi),
                    None => cost,
                }
            }
            Term::Distance {
                body,
                minus,
                weight,
            } => {
                let xpos = self.data.xpos();
                let d: Vec<f64> = (0..3).map(|k| xpos[body][k] - xpos[minus][k]).collect();
                -(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() * weight
            }
            Term::ControlPenalty(w) => -sum_sq() * w,
            Term::TipDistancePenalty => {
                let [x, _, y] = self.data.site_xpos()[0];
                // Gymnasium: 0.01 * x**2 + (y - 2)**2, in that association.
                -(0.01 * (x * x) + (y - 2.0) * (y - 2.0))
            }
            Term::VelocityPenalty => {
                let qvel = self.data.qvel();
                -(0.001 * (qvel[1] * qvel[1]) + 0.005 * (qvel[2] * qvel[2]))
            }
            Term::HeightRate => qpos[2] / self.data.model().opt().timestep,
            Term::Constant(c) => c,
        }
    }

    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let strictly_inside = |x: f64, (lo, hi): (f64, f64)| lo < x && x < hi;
        let finite = || qpos.iter().chain(qvel.iter()).all(|x| x.is_finite());
        match self.health {
            Check::Always => true,
            Check::Ranges { z, angle, state } => {
                let state_ok = match state {
                    Some(range) => qpos
                        .iter()
                        .chain(qvel.iter())
                        .skip(2)
                        .all(|&x| strictly_inside(x, range)),
                    None => true,
                };
                state_ok && strictly_inside(qpos[1], z) && strictly_inside(qpos[2], angle)
            }
            Check::TorsoHeight {
                z,
                inclusive,
                finite: check_finite,
            } => {
                let height_ok = if inclusive {
                    z.0 <= qpos[2] && qpos[2] <= z.1
                } else {
                    strictly_inside(qpos[2], z)
                };
                height_ok && (!check_finite || finite())
            }
            Check::PoleUpright => finite() && qpos[1].abs() <= 0.2,
            Check::TipAbove => {
                // Gymnasium terminates on `y <= 1`, which a NaN height never satisfies.
                let y = self.data.site_xpos()[0][2];
                y > 1.0 || y.is_nan()
            }
        }
    }

    fn write_obs(&mut self) {
        let obs = &mut self.obs;
        obs.clear();
        let data = &self.data;
        let clip = |x: f64, c: Option<f64>| match c {
            Some(c) => x.clamp(-c, c),
            None => x,
        };
        for part in &self.parts {
            match part {
                Part::Qpos(r) => obs.extend_from_slice(&data.qpos()[r.clone()]),
                Part::CosQpos(r) => obs.extend(data.qpos()[r.clone()].iter().map(|q| q.cos())),
                Part::SinQpos(r) => obs.extend(data.qpos()[r.clone()].iter().map(|q| q.sin())),
                Part::Qvel(r, c) => obs.extend(data.qvel()[r.clone()].iter().map(|&v| clip(v, *c))),
                Part::QfrcConstraint(r, c) => obs.extend(
                    data.qfrc_constraint()[r.clone()]
                        .iter()
                        .map(|&f| clip(f, *c)),
                ),
                Part::QfrcActuator(r) => obs.extend_from_slice(&data.qfrc_actuator()[r.clone()]),
                Part::Bodies {
                    field,
                    bodies,
                    clip,
                } => {
                    let rows = bodies.clone();
                    let (lo, hi) = clip.unwrap_or((f64::NEG_INFINITY, f64::INFINITY));
                    let clipped = |x: &f64| x.clamp(lo, hi);
                    match field {
                        BodyField::Cinert => {
                            obs.extend(data.cinert()[rows].iter().flatten().map(clipped))
                        }
                        BodyField::Cvel => {
                            obs.extend(data.cvel()[rows].iter().flatten().map(clipped))
                        }
                        BodyField::CfrcExt => {
                            obs.extend(data.cfrc_ext()[rows].iter().flatten().map(clipped))
                        }
                    }
                }
                Part::BodyPos(body) => obs.extend_from_slice(&data.xpos()[*body]),
                Part::BodyDelta { body, minus, dims } => {
                    let xpos = data.xpos();
                    obs.extend((0..*dims).map(|k| xpos[*body][k] - xpos[*minus][k]));
                }
            }
        }
    }
}

fn body_id(model: &MjModel, name: &'static str) -> Result<usize, EnvError> {
    model
        .name_to_id(MjtObjBase::mjOBJ_BODY, name)
        .ok_or(EnvError::MissingBody(name))
}

fn resolve_parts(spec: &TaskSpec, model: &MjModel, p: &Resolved) -> Result<Vec<Part>, EnvError> {
    let mut parts = Vec::new();
    for part in spec.observation {
        if let Some(part) = resolve_part(part, model, p)? {
            parts.push(part);
        }
    }
    Ok(parts)
}

/// One observation part with its parameters read; `None` when a switch leaves it out.
fn resolve_part(part: &ObsPart, model: &MjModel, p: &Resolved) -> Result<Option<Part>, EnvError> {
    let (nq, nv, nbody) = (
        model.ffi().nq as usize,
        model.ffi().nv as usize,
        model.ffi().nbody as usize,
    );
    let clamp = |r: &Range<usize>, n: usize| r.start.min(n)..r.end.min(n);
    Ok(Some(match part {
        ObsPart::Qpos(r) => Part::Qpos(clamp(r, nq)),
        ObsPart::CosQpos(r) => Part::CosQpos(clamp(r, nq)),
        ObsPart::SinQpos(r) => Part::SinQpos(clamp(r, nq)),
        ObsPart::Qvel(r, c) => Part::Qvel(clamp(r, nv), *c),
        ObsPart::QfrcConstraint(r, c) => Part::QfrcConstraint(clamp(r, nv), *c),
        ObsPart::QfrcActuator(r) => Part::QfrcActuator(clamp(r, nv)),
        ObsPart::Bodies {
            field,
            bodies,
            clip,
        } => Part::Bodies {
            field: *field,
            bodies: clamp(bodies, nbody),
            clip: clip.map(|name| p.range(name)).transpose()?,
        },
        ObsPart::Optional { switch, part } => {
            return match p.switch(switch)? {
                Some(false) => Ok(None),
                _ => resolve_part(part, model, p),
            };
        }
        ObsPart::BodyPos(b) => Part::BodyPos(body_id(model, b)?),
        ObsPart::BodyDelta { body, minus, dims } => Part::BodyDelta {
            body: body_id(model, body)?,
            minus: body_id(model, minus)?,
            dims: *dims,
        },
    }))
}

fn resolve_terms(spec: &TaskSpec, model: &MjModel, p: &Resolved) -> Result<Vec<Term>, EnvError> {
    let mut terms = Vec::new();
    for term in spec.rewards {
        terms.push(match *term {
            RewardTerm::Forward(x) => {
                let x = match x {
                    Position::Qpos0 => X::Qpos0,
                    Position::Body(name) => X::Body(body_id(model, name)?),
                    Position::MassCentre => X::MassCentre,
                };
                Term::Forward(x, p.number("forward_reward_weight")?)
            }
            RewardTerm::Healthy => Term::Healthy(p.number("healthy_reward")?),
            RewardTerm::CtrlCost => Term::CtrlCost(p.number("ctrl_cost_weight")?),
            RewardTerm::ContactCost {
                weight,
                force_range,
                cost_range,
                ..
            } => Term::ContactCost {
                weight: p.number(weight)?,
                force_range: force_range.map(|n| p.range(n)).transpose()?,
                cost_range: cost_range.map(|n| p.range(n)).transpose()?,
            },
            RewardTerm::Distance {
                body,
                minus,
                weight,
                ..
            } => Term::Distance {
                body: body_id(model, body)?,
                minus: body_id(model, minus)?,
                weight: p.number(weight)?,
            },
            RewardTerm::ControlPenalty => Term::ControlPenalty(p.number("reward_control_weight")?),
            RewardTerm::TipDistancePenalty => Term::TipDistancePenalty,
            RewardTerm::VelocityPenalty => Term::VelocityPenalty,
            RewardTerm::HeightRate => Term::HeightRate,
            RewardTerm::Constant(c) => Term::Constant(c),
        });
    }
    Ok(terms)
}
