//! What a step reads from the simulation: the observation's parts, the reward's terms and the
//! health conditions, each by the indices [`super::compile`] resolved.

use super::compile::{self, Cond, Meas, Term};
use super::env::Env;
use super::resolve::{Pt, Scalar};

impl Env {
    /// The mass-weighted mean of `xipos` over all bodies, one coordinate (Humanoid's
    /// `mass_center`).
    pub(super) fn com(&self, axis: usize) -> f64 {
        let moment = self
            .body_mass
            .iter()
            .zip(self.data.xipos())
            .fold(0.0, |acc, (m, p)| acc + m * p[axis]);
        moment / self.total_mass
    }

    pub(super) fn scalar(&self, s: Scalar) -> f64 {
        match s.pt {
            Pt::Qpos(a) => self.data.qpos()[a],
            Pt::Free(a) => self.data.qpos()[a + s.axis],
            Pt::Body(b) => self.data.xpos()[b][s.axis],
            Pt::Site(x) => self.data.site_xpos()[x][s.axis],
            Pt::Com => self.com(s.axis),
        }
    }

    pub(super) fn vector(&self, p: Pt) -> [f64; 3] {
        match p {
            Pt::Free(a) | Pt::Qpos(a) => {
                let q = self.data.qpos();
                [q[a], q[a + 1], q[a + 2]]
            }
            Pt::Body(b) => self.data.xpos()[b],
            Pt::Site(x) => self.data.site_xpos()[x],
            Pt::Com => [self.com(0), self.com(1), self.com(2)],
        }
    }

    pub(super) fn term_value(&self, term: &Term, action: &[f64], healthy: bool) -> f64 {
        let sum_sq = || action.iter().fold(0.0, |acc, a| acc + a * a);
        match term {
            Term::Velocity(s, slot, w) => w * ((self.scalar(*s) - self.befores[*slot]) / self.dt),
            Term::Healthy(w) => {
                if healthy {
                    *w
                } else {
                    0.0
                }
            }
            Term::CtrlCost(w) => -(w * sum_sq()),
            Term::ActionRate(w) => match &self.prev_action {
                None => 0.0,
                Some(prev) => {
                    let rate = action
                        .iter()
                        .zip(prev)
                        .fold(0.0, |acc, (a, p)| acc + (a - p) * (a - p));
                    -(w * rate)
                }
            },
            Term::ContactCost {
                weight,
                force_clip,
                cost_clip,
            } => {
                let (lo, hi) = force_clip.unwrap_or((f64::NEG_INFINITY, f64::INFINITY));
                let sum = self.data.cfrc_ext().iter().flatten().fold(0.0, |acc, f| {
                    let f = f.clamp(lo, hi);
                    acc + f * f
                });
                let cost = weight * sum;
                -match cost_clip {
                    Some((lo, hi)) => cost.clamp(*lo, *hi),
                    None => cost,
                }
            }
            Term::Distance { of, minus, weight } => -self.distance(*of, *minus) * weight,
            Term::PositionPenalty { of, coef, target } => {
                let p = self.vector(*of);
                // Gymnasium's 0.01 * x**2 + (y - 2)**2: only the coordinates with a weight.
                let sum = (0..3).filter(|&k| coef[k] != 0.0).fold(0.0, |acc, k| {
                    let d = p[k] - target[k];
                    acc + coef[k] * (d * d)
                });
                -sum
            }
            Term::VelocityPenalty(dofs) => {
                let qvel = self.data.qvel();
                -dofs
                    .iter()
                    .fold(0.0, |acc, &(v, c)| acc + c * (qvel[v] * qvel[v]))
            }
            Term::Height {
                of,
                weight,
                per_timestep,
            } => {
                let x = self.scalar(*of);
                if *per_timestep {
                    weight * (x / self.data.model().opt().timestep)
                } else {
                    weight * x
                }
            }
            Term::Upright(body, w) => w * self.data.xmat()[*body][8],
            Term::JointLimit(joints, w) => {
                let qpos = self.data.qpos();
                let outside = joints
                    .iter()
                    .filter(|&&(a, lo, hi)| qpos[a] < lo || qpos[a] > hi)
                    .count();
                -(w * outside as f64)
            }
            Term::Shaped(factors, w) => {
                let product = factors.iter().fold(1.0, |acc, (offset, sum)| {
                    acc * sum.iter().fold(*offset, |s, shape| {
                        s + shape.scale * self.shaped(shape, action)
                    })
                });
                w * product
            }
            Term::Tracking(s, slot, c, sigma, w) => {
                let v = (self.scalar(*s) - self.befores[*slot]) / self.dt;
                let err = v - self.command[*c];
                w * (-(err * err) / sigma).exp()
            }
            Term::Constant(c) => *c,
        }
    }

    pub(super) fn distance(&self, of: Pt, minus: Pt) -> f64 {
        let (a, b) = (self.vector(of), self.vector(minus));
        let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
        (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
    }

    pub(super) fn shaped(&self, shape: &compile::CShape, action: &[f64]) -> f64 {
        let shape_of = |x: f64| match &shape.tolerance {
            Some(t) => compile::tolerance(x, t),
            None => x,
        };
        match shape.measure {
            Meas::Value(s) => shape_of(self.scalar(s)),
            Meas::Velocity(s, slot) => shape_of((self.scalar(s) - self.befores[slot]) / self.dt),
            Meas::Distance(of, minus) => shape_of(self.distance(of, minus)),
            Meas::Upright(body) => shape_of(self.data.xmat()[body][8]),
            Meas::Sensor(i) => shape_of(self.data.sensordata()[i]),
            Meas::Action => {
                let n = action.len().max(1) as f64;
                action.iter().map(|&a| shape_of(a)).sum::<f64>() / n
            }
        }
    }

    pub(super) fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let strictly_inside = |x: f64, (lo, hi): (f64, f64)| lo < x && x < hi;
        self.task.health.iter().all(|cond| match cond {
            Cond::Range {
                of,
                range,
                inclusive,
            } => {
                let x = self.scalar(*of);
                if *inclusive {
                    range.0 <= x && x <= range.1
                } else {
                    strictly_inside(x, *range)
                }
            }
            // Gymnasium terminates on `y <= 1`, which a NaN height never satisfies.
            Cond::Above(of, value) => {
                let x = self.scalar(*of);
                x > *value || x.is_nan()
            }
            Cond::StateRange { skip, range } => qpos
                .iter()
                .chain(qvel.iter())
                .skip(*skip)
                .all(|&x| strictly_inside(x, *range)),
            Cond::Finite => qpos.iter().chain(qvel.iter()).all(|x| x.is_finite()),
            Cond::Upright(body, min) => self.data.xmat()[*body][8] >= *min,
            Cond::NoContact(geoms, with) => !self.data.contact().iter().any(|c| {
                let (a, b) = (c.geom[0] as usize, c.geom[1] as usize);
                let touches = |g: usize, other: usize| {
                    geoms.contains(&g) && with.as_ref().is_none_or(|w| w.contains(&other))
                };
                touches(a, b) || touches(b, a)
            }),
        })
    }

    pub(super) fn write_obs(&mut self) {
        // Taken out and put back, so the parts can be read while it is written.
        let mut obs = std::mem::take(&mut self.obs);
        obs.clear();
        let vector = |p| self.vector(p);
        for part in &self.task.parts {
            part.write(&self.data, &self.command, &vector, &mut obs);
        }
        self.obs = obs;
    }
}
