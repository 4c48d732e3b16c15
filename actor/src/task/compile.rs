//! A [`TaskSpec`] resolved against its model: names become ids and addresses, parameters
//! become numbers, so a step reads arrays by index and nothing by name.

use mujoco_rs::prelude::*;

use super::error::EnvError;
use super::observation::Part;
use super::resolve::{Resolver, Scalar};
use super::reward::Term;
use super::spec::*;

#[derive(Debug, Clone)]
pub(super) enum Cond {
    Range {
        of: Scalar,
        range: (f64, f64),
        inclusive: bool,
    },
    Above(Scalar, f64),
    StateRange {
        skip: usize,
        range: (f64, f64),
    },
    Finite,
    /// A body's `xmat` zz at least this.
    Upright(usize, f64),
    /// Geom ids that must not touch, and (when given) what they must not touch.
    NoContact(Vec<usize>, Option<Vec<usize>>),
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

/// Gymnasium's camera settings with the tracked body as an id.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraView {
    pub track_body: Option<usize>,
    pub distance: Option<f64>,
    pub lookat: Option<[f64; 3]>,
    pub elevation: Option<f64>,
    pub azimuth: Option<f64>,
}

/// Everything a step needs, by index.
#[derive(Debug, Clone)]
pub(super) struct Compiled {
    pub parts: Vec<Part>,
    /// Each part's kind, as the file names it.
    pub part_kinds: Vec<&'static str>,
    pub terms: Vec<Term>,
    /// The scalar points whose values before a step velocities need.
    pub befores: Vec<Scalar>,
    pub health: Vec<Cond>,
    pub terminate: bool,
    pub reset: Vec<Reset>,
    pub camera: CameraView,
    /// Whether anything reads `cfrc_ext`, which only `mj_rnePostConstraint` computes.
    pub reads_contact_forces: bool,
}

/// Compiles `spec`: each entry resolved (by the kind's own module, through [`Resolver`]), errors
/// named by the entry's place in the file.
pub(super) struct Compiler<'a> {
    pub spec: &'a TaskSpec,
    pub resolver: Resolver<'a>,
}

impl<'a> std::ops::Deref for Compiler<'a> {
    type Target = Resolver<'a>;
    fn deref(&self) -> &Resolver<'a> {
        &self.resolver
    }
}

impl Compiler<'_> {
    fn error(&self, place: &str, message: String) -> EnvError {
        EnvError::TaskFile {
            file: self.spec.origin.label(),
            message: format!("{place}: {message}"),
        }
    }

    pub fn compile(&self) -> Result<Compiled, EnvError> {
        let mut befores = Vec::new();
        let (mut parts, mut part_kinds) = (Vec::new(), Vec::new());
        for (i, part) in self.spec.observation.iter().enumerate() {
            let place = format!("observation[{i}] ({})", part.kind());
            if let Some(when) = &part.shared.when
                && !self.on(when).map_err(EnvError::Param)?
            {
                continue;
            }
            parts.push(self.part(part).map_err(|m| self.error(&place, m))?);
            part_kinds.push(part.kind());
        }
        let mut terms = Vec::new();
        for (i, term) in self.spec.reward.iter().enumerate() {
            let place = format!("reward[{i}] ({})", term.name());
            terms.push(
                self.term(term, &self.spec.command, &mut befores)
                    .map_err(|m| self.error(&place, m))?,
            );
        }
        let mut health = Vec::new();
        for (i, cond) in self.spec.health.require.iter().enumerate() {
            let place = format!("health.require[{i}]");
            health.push(self.condition(cond).map_err(|m| self.error(&place, m))?);
        }
        let mut reset = Vec::new();
        for (i, step) in self.spec.reset.iter().enumerate() {
            let place = format!("reset[{i}]");
            reset.push(self.reset_step(step).map_err(|m| self.error(&place, m))?);
        }
        let camera = self
            .camera()
            .map_err(|m| self.error("camera.track_body", m))?;
        let reads_contact_forces = parts.iter().any(Part::reads_contact_forces)
            || terms.iter().any(|t| matches!(t, Term::ContactCost { .. }));
        Ok(Compiled {
            reads_contact_forces,
            parts,
            part_kinds,
            terms,
            befores,
            health,
            terminate: self.switch(&self.spec.health.terminate)?,
            reset,
            camera,
        })
    }

    fn condition(&self, cond: &Condition) -> Result<Cond, String> {
        Ok(match cond {
            Condition::Range { of, range, ends } => Cond::Range {
                of: self.scalar(of)?,
                range: self.bound(range)?,
                inclusive: *ends == Ends::Inclusive,
            },
            Condition::Above { of, value } => Cond::Above(self.scalar(of)?, *value),
            Condition::StateRange { skip, range } => Cond::StateRange {
                skip: *skip,
                range: self.bound(range)?,
            },
            Condition::Finite => Cond::Finite,
            Condition::Upright { body, min } => {
                Cond::Upright(self.id(MjtObjBase::mjOBJ_BODY, body)?, *min)
            }
            Condition::NoContact { geoms, with } => Cond::NoContact(
                self.ids(MjtObjBase::mjOBJ_GEOM, geoms)?,
                with.as_ref()
                    .map(|w| self.ids(MjtObjBase::mjOBJ_GEOM, w))
                    .transpose()?,
            ),
        })
    }

    fn reset_step(&self, step: &ResetStep) -> Result<Reset, String> {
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

    /// The camera; a task that runs (a velocity term) but names no body follows body 1, its
    /// root, so the runner stays in the frame (Gymnasium's free camera would lose it).
    fn camera(&self) -> Result<CameraView, String> {
        let c = &self.spec.camera;
        let nbody = self.model.ffi().nbody as usize;
        let runs = self
            .spec
            .reward
            .iter()
            .any(|t| matches!(t.kind, TermKind::Velocity { .. }));
        let track_body = match &c.track_body {
            Some(BodyRef::Index(b)) if *b >= nbody => {
                return Err(format!("body {b} does not exist; the model has {nbody}"));
            }
            Some(BodyRef::Index(b)) => Some(*b).filter(|&b| b > 0),
            Some(BodyRef::Name(n)) => Some(self.id(MjtObjBase::mjOBJ_BODY, n)?),
            None => (runs && nbody > 1).then_some(1),
        };
        Ok(CameraView {
            track_body,
            distance: c.distance,
            lookat: c.lookat,
            elevation: c.elevation,
            azimuth: c.azimuth,
        })
    }
}
