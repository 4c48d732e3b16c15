//! Reset steps, each kind's whole story: what the task file writes (`[[reset]]`), what it
//! resolves to against the model, and how a reset applies it, drawing from the episode's RNG.

use mujoco_rs::prelude::*;
use rand::RngExt;
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;
use serde::Deserialize;

use super::resolve::Resolver;
use super::values::Value;

/// Which state vector a reset step changes.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum State {
    Qpos,
    Qvel,
}

/// A noise distribution: `uniform` adds U(−scale, scale), `normal` adds scale · N(0, 1).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Noise {
    Uniform,
    Normal,
}

/// One step of a reset, after qpos = qpos0 and qvel = 0; then `mj_forward`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ResetStep {
    /// Adds noise to `state` (of the named joints, or all).
    Noise {
        state: State,
        noise: Noise,
        scale: Value,
        joints: Option<Vec<String>>,
    },
    /// Sets the named one-number joints to a draw from `ranges` (uniform, one range per joint),
    /// drawn again until its norm lies strictly between `min_norm` and `max_norm`: a target or
    /// object placed at random, as Reacher's goal and Pusher's object are.
    Place {
        joints: Vec<String>,
        ranges: Vec<[f64; 2]>,
        min_norm: Option<f64>,
        max_norm: Option<f64>,
    },
    /// Sets the named one-number joints' qpos to `values`.
    Set {
        joints: Vec<String>,
        values: Vec<f64>,
    },
    /// Sets the named joints' velocities to zero.
    ZeroVelocity { joints: Vec<String> },
    /// Domain randomization: the named elements' model field, scaled by U(low, high) of its
    /// value in the model file, or set to U(low, high) (`mode = "range"`).
    Randomize {
        field: ModelField,
        names: Vec<String>,
        low: f64,
        high: f64,
        #[serde(default)]
        mode: RandomizeMode,
    },
}

impl ResetStep {
    /// The kind's name, as the file writes it.
    pub fn kind(&self) -> &'static str {
        match self {
            ResetStep::Noise { .. } => "noise",
            ResetStep::Place { .. } => "place",
            ResetStep::Set { .. } => "set",
            ResetStep::ZeroVelocity { .. } => "zero_velocity",
            ResetStep::Randomize { .. } => "randomize",
        }
    }
}

/// The model fields domain randomization may change.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelField {
    /// `body_mass` of bodies.
    BodyMass,
    /// `geom_friction[0]` (sliding) of geoms.
    GeomFriction,
    /// `dof_damping` of the named joints' dofs.
    JointDamping,
    /// `actuator_gainprm[0]` of actuators.
    ActuatorGain,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RandomizeMode {
    /// The file's value × U(low, high).
    #[default]
    Scale,
    /// U(low, high).
    Range,
}

impl ResetStep {
    /// The number parameter the step names (a noise's scale).
    pub fn number_param(&self) -> Option<&String> {
        match self {
            ResetStep::Noise {
                scale: Value::Param(n),
                ..
            } => Some(n),
            _ => None,
        }
    }
}

/// A model field domain randomization changes, with each element's value in the model file.
#[derive(Debug, Clone)]
pub(super) struct Randomized {
    pub field: ModelField,
    pub elements: Vec<(usize, f64)>,
    pub low: f64,
    pub high: f64,
    pub mode: RandomizeMode,
}

#[derive(Debug, Clone)]
pub(super) enum Reset {
    Noise {
        state: State,
        noise: Noise,
        scale: f64,
        /// Indices into qpos or qvel; `None` = all.
        indices: Option<Vec<usize>>,
    },
    Place {
        qpos: Vec<usize>,
        ranges: Vec<[f64; 2]>,
        min_norm: Option<f64>,
        max_norm: Option<f64>,
    },
    Set(Vec<(usize, f64)>),
    ZeroVelocity(Vec<usize>),
    Randomize(Randomized),
}

impl Resolver<'_> {
    /// `step` against the model.
    pub(super) fn reset_step(&self, step: &ResetStep) -> Result<Reset, String> {
        let qpos = |joints: &[String]| -> Result<Vec<usize>, String> {
            joints
                .iter()
                .map(|j| self.scalar_joint(j).map(|(q, _)| q))
                .collect()
        };
        Ok(match step {
            ResetStep::Noise {
                state,
                noise,
                scale,
                joints,
            } => {
                let scale = self.number(scale)?;
                if !(scale.is_finite() && scale >= 0.0) {
                    return Err(format!("the noise scale {scale} must be finite and ≥ 0"));
                }
                let indices = match joints {
                    None => None,
                    Some(joints) => {
                        let mut out = Vec::new();
                        for j in joints {
                            let (q, nq, v, nv) = self.joint(j)?;
                            out.extend(match state {
                                State::Qpos => q..q + nq,
                                State::Qvel => v..v + nv,
                            });
                        }
                        Some(out)
                    }
                };
                Reset::Noise {
                    state: *state,
                    noise: *noise,
                    scale,
                    indices,
                }
            }
            ResetStep::Place {
                joints,
                ranges,
                min_norm,
                max_norm,
            } => {
                if joints.len() != ranges.len() {
                    return Err(format!(
                        "{} joints but {} ranges",
                        joints.len(),
                        ranges.len()
                    ));
                }
                if let Some(r) = ranges
                    .iter()
                    .find(|r| r[0].partial_cmp(&r[1]).is_none_or(|o| o.is_gt()))
                {
                    return Err(format!("the range {r:?} has low > high"));
                }
                Reset::Place {
                    qpos: qpos(joints)?,
                    ranges: ranges.clone(),
                    min_norm: *min_norm,
                    max_norm: *max_norm,
                }
            }
            ResetStep::Set { joints, values } => {
                if joints.len() != values.len() {
                    return Err(format!(
                        "{} joints but {} values",
                        joints.len(),
                        values.len()
                    ));
                }
                Reset::Set(
                    qpos(joints)?
                        .into_iter()
                        .zip(values.iter().copied())
                        .collect(),
                )
            }
            ResetStep::ZeroVelocity { joints } => {
                let mut dofs = Vec::new();
                for j in joints {
                    let (_, _, v, nv) = self.joint(j)?;
                    dofs.extend(v..v + nv);
                }
                Reset::ZeroVelocity(dofs)
            }
            ResetStep::Randomize {
                field,
                names,
                low,
                high,
                mode,
            } => Reset::Randomize(self.randomized(*field, names, (*low, *high), *mode)?),
        })
    }

    fn randomized(
        &self,
        field: ModelField,
        names: &[String],
        (low, high): (f64, f64),
        mode: RandomizeMode,
    ) -> Result<Randomized, String> {
        if !(low.is_finite() && high.is_finite() && low <= high) {
            return Err(format!(
                "low = {low}, high = {high} must be finite with low ≤ high"
            ));
        }
        let m = self.model;
        let mut elements = Vec::new();
        for name in names {
            match field {
                ModelField::BodyMass => {
                    let b = self.id(MjtObjBase::mjOBJ_BODY, name)?;
                    elements.push((b, m.body_mass()[b]));
                }
                ModelField::GeomFriction => {
                    let g = self.id(MjtObjBase::mjOBJ_GEOM, name)?;
                    elements.push((g, m.geom_friction()[g][0]));
                }
                ModelField::JointDamping => {
                    let (_, _, v, nv) = self.joint(name)?;
                    elements.extend((v..v + nv).map(|d| (d, m.dof_damping()[d])));
                }
                ModelField::ActuatorGain => {
                    let a = self.id(MjtObjBase::mjOBJ_ACTUATOR, name)?;
                    elements.push((a, m.actuator_gainprm()[a][0]));
                }
            }
        }
        Ok(Randomized {
            field,
            elements,
            low,
            high,
            mode,
        })
    }
}

impl Reset {
    /// Applies the step to the reset's `qpos` and `qvel` (a randomization to the model in
    /// `data`), drawing from `rng`. Returns whether body masses changed.
    pub(super) fn apply(
        &self,
        rng: &mut Pcg64,
        data: &mut MjData<Box<MjModel>>,
        qpos: &mut [f64],
        qvel: &mut [f64],
    ) -> bool {
        // numpy's uniform(low, high) is low + (high - low) · U[0, 1).
        fn uniform(rng: &mut Pcg64, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * rng.random::<f64>()
        }
        match self {
            Reset::Noise {
                state,
                noise,
                scale,
                indices,
            } => {
                let s = *scale;
                let values: &mut [f64] = match state {
                    State::Qpos => qpos,
                    State::Qvel => qvel,
                };
                let mut add = |x: &mut f64| match noise {
                    Noise::Uniform => *x += uniform(rng, -s, s),
                    Noise::Normal => *x += s * rng.sample::<f64, _>(StandardNormal),
                };
                match indices {
                    None => values.iter_mut().for_each(add),
                    Some(ix) => ix.iter().for_each(|&i| add(&mut values[i])),
                }
            }
            Reset::Place {
                qpos: at,
                ranges,
                min_norm,
                max_norm,
            } => {
                let mut draw = vec![0.0; at.len()];
                loop {
                    for (d, r) in draw.iter_mut().zip(ranges) {
                        *d = uniform(rng, r[0], r[1]);
                    }
                    let norm = match draw[..] {
                        [x, y] => x.hypot(y),
                        _ => draw.iter().map(|d| d * d).sum::<f64>().sqrt(),
                    };
                    if min_norm.is_none_or(|m| norm > m) && max_norm.is_none_or(|m| norm < m) {
                        break;
                    }
                }
                for (&i, d) in at.iter().zip(draw) {
                    qpos[i] = d;
                }
            }
            Reset::Set(values) => values.iter().for_each(|&(i, v)| qpos[i] = v),
            Reset::ZeroVelocity(dofs) => dofs.iter().for_each(|&i| qvel[i] = 0.0),
            Reset::Randomize(r) => {
                let draws: Vec<f64> = r
                    .elements
                    .iter()
                    .map(|&(_, file_value)| {
                        let u = uniform(rng, r.low, r.high);
                        match r.mode {
                            RandomizeMode::Scale => file_value * u,
                            RandomizeMode::Range => u,
                        }
                    })
                    .collect();
                set_model_field(data, r.field, r.elements.iter().map(|e| e.0).zip(draws));
                return r.field == ModelField::BodyMass;
            }
        }
        false
    }
}

/// Writes domain-randomized values into the model (values only, never sizes or addresses).
fn set_model_field(
    data: &mut MjData<Box<MjModel>>,
    field: ModelField,
    values: impl Iterator<Item = (usize, f64)>,
) {
    // SAFETY: only values of per-element parameter arrays change, at ids the compile step
    // checked against this model; no size, address or pointer of the model is touched.
    let m = unsafe { data.model_mut().ffi_mut() };
    for (i, v) in values {
        unsafe {
            match field {
                ModelField::BodyMass => *m.body_mass.add(i) = v,
                ModelField::GeomFriction => *m.geom_friction.add(3 * i) = v,
                ModelField::JointDamping => *m.dof_damping.add(i) = v,
                ModelField::ActuatorGain => {
                    *m.actuator_gainprm
                        .add(mujoco_rs::mujoco_c::mjNGAIN as usize * i) = v
                }
            }
        }
    }
}
