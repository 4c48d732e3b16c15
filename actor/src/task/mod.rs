//! The seven Gymnasium-v5 MuJoCo tasks, equal to Gymnasium 1.4.0's `*-v5` defaults.
//!
//! A task is a declarative [`TaskSpec`] (see [`specs`]): model file, frame skip, observation parts,
//! named reward terms, a health rule and a reset-noise rule. [`Env`] interprets a spec the way
//! Gymnasium's `MujocoEnv` + `TimeLimit` do: the action is written to `ctrl` as given (MuJoCo's
//! ctrlrange clamps it, the control cost sees it unclipped), `frame_skip` `mj_step`s, then
//! `mj_rnePostConstraint`; truncation by `max_episode_len` is kept apart from termination.

mod specs;

use std::ops::Range;
use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;
pub use protocol::config::TaskParams;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

pub use specs::TASKS;

/// Marks a slice that runs to the end of its array (`qpos[1:]` in Gymnasium's code).
pub const END: usize = usize::MAX;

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
    /// `(xpos[body] - xpos[minus])[..dims]`: a body's position relative to another.
    BodyDelta {
        body: &'static str,
        minus: &'static str,
        dims: usize,
    },
}

/// One named reward term; the reward is their sum in the order listed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RewardTerm {
    /// `reward_forward`: forward_reward_weight × (x_after − x_before) / dt, x = qpos[0].
    Forward,
    /// `reward_survive`: healthy_reward × is_healthy.
    Healthy,
    /// `reward_ctrl`: −ctrl_cost_weight × Σ action².
    CtrlCost,
    /// `reward_dist`: −‖xpos[body] − xpos[minus]‖ × reward_dist_weight.
    Distance {
        body: &'static str,
        minus: &'static str,
    },
    /// `reward_ctrl` (Reacher's form): −Σ action² × reward_control_weight.
    ControlPenalty,
    /// `distance_penalty`: −(0.01 x² + (y − 2)²) of site 0 (InvertedDoublePendulum's tip).
    TipDistancePenalty,
    /// `velocity_penalty`: −(0.001 qvel[1]² + 0.005 qvel[2]²).
    VelocityPenalty,
}

impl RewardTerm {
    /// The key Gymnasium's `reward_info` uses for this term.
    pub fn name(self) -> &'static str {
        match self {
            RewardTerm::Forward => "reward_forward",
            RewardTerm::Healthy => "reward_survive",
            RewardTerm::CtrlCost | RewardTerm::ControlPenalty => "reward_ctrl",
            RewardTerm::Distance { .. } => "reward_dist",
            RewardTerm::TipDistancePenalty => "distance_penalty",
            RewardTerm::VelocityPenalty => "velocity_penalty",
        }
    }
}

/// When the agent is healthy; an unhealthy step terminates (if `terminate_when_unhealthy`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Health {
    /// Never terminates (HalfCheetah, Swimmer, Reacher).
    Always,
    /// Strictly inside `healthy_z_range` (qpos[1]), `healthy_angle_range` (qpos[2]) and, when the task
    /// has it, `healthy_state_range` for every element of `[qpos, qvel][2:]` (Hopper, Walker2d).
    Ranges,
    /// Every element of qpos and qvel finite and |qpos[1]| ≤ 0.2 (InvertedPendulum).
    PoleUpright,
    /// The tip (site 0) has height y > 1 (InvertedDoublePendulum).
    TipAbove,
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
}

/// A task, declared: everything that differs between the seven environments.
#[derive(Debug, Clone)]
pub struct TaskSpec {
    /// Short name, e.g. `Hopper`; `Hopper-v5` is accepted too.
    pub name: &'static str,
    /// Model file in Gymnasium's assets folder.
    pub model_file: &'static str,
    pub frame_skip: usize,
    /// Gymnasium's `max_episode_steps` for the `-v5` id.
    pub max_episode_len: usize,
    pub observation: &'static [ObsPart],
    pub rewards: &'static [RewardTerm],
    pub health: Health,
    pub reset: ResetNoise,
    pub defaults: TaskParams,
}

impl TaskSpec {
    /// Gymnasium's id, e.g. `Hopper-v5`.
    pub fn gym_id(&self) -> String {
        format!("{}-v5", self.name)
    }

    /// The names of the parameters this task has.
    pub fn param_names(&self) -> Vec<&'static str> {
        param_fields(&self.defaults)
            .into_iter()
            .filter(|(_, present)| *present)
            .map(|(name, _)| name)
            .collect()
    }

    /// Defaults with `overrides` applied; an override of a parameter the task lacks, or a
    /// non-finite weight, is an error.
    pub fn resolve_params(&self, overrides: &TaskParams) -> Result<TaskParams, EnvError> {
        let unknown: Vec<&str> = param_fields(overrides)
            .into_iter()
            .zip(param_fields(&self.defaults))
            .filter(|((_, set), (_, has))| *set && !*has)
            .map(|((name, _), _)| name)
            .collect();
        if !unknown.is_empty() {
            return Err(EnvError::Param(format!(
                "{} has no parameter {}; its parameters are: {}",
                self.gym_id(),
                unknown.join(", "),
                self.param_names().join(", ")
            )));
        }
        let d = &self.defaults;
        let o = overrides;
        let p = TaskParams {
            forward_reward_weight: o.forward_reward_weight.or(d.forward_reward_weight),
            ctrl_cost_weight: o.ctrl_cost_weight.or(d.ctrl_cost_weight),
            healthy_reward: o.healthy_reward.or(d.healthy_reward),
            terminate_when_unhealthy: o.terminate_when_unhealthy.or(d.terminate_when_unhealthy),
            healthy_z_range: o.healthy_z_range.or(d.healthy_z_range),
            healthy_angle_range: o.healthy_angle_range.or(d.healthy_angle_range),
            healthy_state_range: o.healthy_state_range.or(d.healthy_state_range),
            reset_noise_scale: o.reset_noise_scale.or(d.reset_noise_scale),
            reward_dist_weight: o.reward_dist_weight.or(d.reward_dist_weight),
            reward_control_weight: o.reward_control_weight.or(d.reward_control_weight),
        };
        let finite = [
            ("forward_reward_weight", p.forward_reward_weight),
            ("ctrl_cost_weight", p.ctrl_cost_weight),
            ("healthy_reward", p.healthy_reward),
            ("reward_dist_weight", p.reward_dist_weight),
            ("reward_control_weight", p.reward_control_weight),
        ];
        for (name, value) in finite {
            if let Some(v) = value
                && !v.is_finite()
            {
                return Err(EnvError::Param(format!(
                    "{name} = {v} must be a finite number"
                )));
            }
        }
        if let Some(s) = p.reset_noise_scale
            && !(s.is_finite() && s >= 0.0)
        {
            return Err(EnvError::Param(format!(
                "reset_noise_scale = {s} must be finite and ≥ 0"
            )));
        }
        let ranges = [
            ("healthy_z_range", p.healthy_z_range),
            ("healthy_angle_range", p.healthy_angle_range),
            ("healthy_state_range", p.healthy_state_range),
        ];
        for (name, range) in ranges {
            if let Some((lo, hi)) = range
                && lo.partial_cmp(&hi) != Some(std::cmp::Ordering::Less)
            {
                return Err(EnvError::Param(format!(
                    "{name} = [{lo}, {hi}] must have low < high (±inf allowed, NaN not)"
                )));
            }
        }
        Ok(p)
    }
}

fn param_fields(p: &TaskParams) -> [(&'static str, bool); 10] {
    [
        ("forward_reward_weight", p.forward_reward_weight.is_some()),
        ("ctrl_cost_weight", p.ctrl_cost_weight.is_some()),
        ("healthy_reward", p.healthy_reward.is_some()),
        (
            "terminate_when_unhealthy",
            p.terminate_when_unhealthy.is_some(),
        ),
        ("healthy_z_range", p.healthy_z_range.is_some()),
        ("healthy_angle_range", p.healthy_angle_range.is_some()),
        ("healthy_state_range", p.healthy_state_range.is_some()),
        ("reset_noise_scale", p.reset_noise_scale.is_some()),
        ("reward_dist_weight", p.reward_dist_weight.is_some()),
        ("reward_control_weight", p.reward_control_weight.is_some()),
    ]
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

/// Index ranges resolved against the model, and body ids resolved by name.
#[derive(Debug, Clone)]
enum Part {
    Qpos(Range<usize>),
    CosQpos(Range<usize>),
    SinQpos(Range<usize>),
    Qvel(Range<usize>, Option<f64>),
    QfrcConstraint(Range<usize>, Option<f64>),
    BodyDelta {
        body: usize,
        minus: usize,
        dims: usize,
    },
}

#[derive(Debug, Clone, Copy)]
enum Term {
    Forward(f64),
    Healthy(f64),
    CtrlCost(f64),
    Distance {
        body: usize,
        minus: usize,
        weight: f64,
    },
    ControlPenalty(f64),
    TipDistancePenalty,
    VelocityPenalty,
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
    nq: usize,
    nv: usize,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    obs: Vec<f64>,
    /// The observation before the last step, kept to end an unstable episode on a good state.
    prev_obs: Vec<f64>,
    qpos0: Vec<f64>,
    rng: Pcg64,
    zero_reset_noise: bool,
    max_episode_len: usize,
    elapsed: usize,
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
        let body = |name: &'static str| {
            model
                .name_to_id(MjtObjBase::mjOBJ_BODY, name)
                .ok_or(EnvError::MissingBody(name))
        };
        let (nq, nv) = (model.ffi().nq as usize, model.ffi().nv as usize);
        let clamp = |r: &Range<usize>, n: usize| r.start.min(n)..r.end.min(n);
        let mut parts = Vec::new();
        for part in spec.observation {
            parts.push(match part {
                ObsPart::Qpos(r) => Part::Qpos(clamp(r, nq)),
                ObsPart::CosQpos(r) => Part::CosQpos(clamp(r, nq)),
                ObsPart::SinQpos(r) => Part::SinQpos(clamp(r, nq)),
                ObsPart::Qvel(r, c) => Part::Qvel(clamp(r, nv), *c),
                ObsPart::QfrcConstraint(r, c) => Part::QfrcConstraint(clamp(r, nv), *c),
                ObsPart::BodyDelta {
                    body: b,
                    minus,
                    dims,
                } => Part::BodyDelta {
                    body: body(b)?,
                    minus: body(minus)?,
                    dims: *dims,
                },
            });
        }
        let weight = |w: Option<f64>| w.unwrap_or(0.0);
        let mut terms = Vec::new();
        for term in spec.rewards {
            terms.push(match *term {
                RewardTerm::Forward => Term::Forward(weight(params.forward_reward_weight)),
                RewardTerm::Healthy => Term::Healthy(weight(params.healthy_reward)),
                RewardTerm::CtrlCost => Term::CtrlCost(weight(params.ctrl_cost_weight)),
                RewardTerm::Distance { body: b, minus } => Term::Distance {
                    body: body(b)?,
                    minus: body(minus)?,
                    weight: weight(params.reward_dist_weight),
                },
                RewardTerm::ControlPenalty => {
                    Term::ControlPenalty(weight(params.reward_control_weight))
                }
                RewardTerm::TipDistancePenalty => Term::TipDistancePenalty,
                RewardTerm::VelocityPenalty => Term::VelocityPenalty,
            });
        }
        let dt = model.opt().timestep * spec.frame_skip as f64;
        let (action_low, action_high) = model
            .actuator_ctrlrange()
            .iter()
            .map(|r| (r[0], r[1]))
            .unzip();
        let qpos0 = model.qpos0().to_vec();
        let data = MjData::new(Box::new(model));
        let mut env = Env {
            spec,
            params,
            data,
            parts,
            reward_info: spec.rewards.iter().map(|t| (t.name(), 0.0)).collect(),
            terms,
            dt,
            nq,
            nv,
            action_low,
            action_high,
            obs: Vec::new(),
            prev_obs: Vec::new(),
            qpos0,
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
        let s = self.params.reset_noise_scale.unwrap_or(0.0);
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
        let x_before = self.data.qpos()[0];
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
        let terminated = !healthy && self.params.terminate_when_unhealthy.unwrap_or(true);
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

    fn term_value(&self, term: Term, action: &[f64], x_before: f64, healthy: bool) -> f64 {
        let sum_sq = || action.iter().fold(0.0, |acc, a| acc + a * a);
        let qpos = self.data.qpos();
        match term {
            Term::Forward(w) => w * ((qpos[0] - x_before) / self.dt),
            Term::Healthy(w) => {
                if healthy {
                    w
                } else {
                    0.0
                }
            }
            Term::CtrlCost(w) => -(w * sum_sq()),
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
        }
    }

    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        match self.spec.health {
            Health::Always => true,
            Health::Ranges => {
                let inside = |x: f64, range: Option<(f64, f64)>| match range {
                    Some((lo, hi)) => lo < x && x < hi,
                    None => true,
                };
                let state_ok = match self.params.healthy_state_range {
                    Some(range) => qpos
                        .iter()
                        .chain(qvel.iter())
                        .skip(2)
                        .all(|&x| inside(x, Some(range))),
                    None => true,
                };
                state_ok
                    && inside(qpos[1], self.params.healthy_z_range)
                    && inside(qpos[2], self.params.healthy_angle_range)
            }
            Health::PoleUpright => {
                qpos.iter().chain(qvel.iter()).all(|x| x.is_finite()) && qpos[1].abs() <= 0.2
            }
            Health::TipAbove => {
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
                Part::BodyDelta { body, minus, dims } => {
                    let xpos = data.xpos();
                    obs.extend((0..*dims).map(|k| xpos[*body][k] - xpos[*minus][k]));
                }
            }
        }
        debug_assert!(self.nq > 0);
    }
}
