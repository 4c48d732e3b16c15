//! What a step reads from the simulation: the observation's parts, the reward's terms and the
//! health conditions, each by the indices [`super::compile`] resolved.

use super::compile::Cond;
use super::env::Env;
use super::resolve::Scalar;
use super::view::View;

impl Env {
    /// What the step's readers see.
    pub(super) fn view(&self) -> View<'_> {
        View {
            data: &self.data,
            befores: &self.befores,
            dt: self.dt,
            prev_action: self.prev_action.as_deref(),
            command: &self.command,
            body_mass: &self.body_mass,
            total_mass: self.total_mass,
        }
    }

    pub(super) fn scalar(&self, s: Scalar) -> f64 {
        self.view().scalar(s)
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
        let view = self.view();
        for part in &self.task.parts {
            part.write(&view, &mut obs);
        }
        self.obs = obs;
    }
}
