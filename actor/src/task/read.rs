//! What a step reads from the simulation: the observation's parts, the reward's terms and the
//! health conditions, each by the indices [`super::compile`] resolved.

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
        let view = self.view();
        self.task.health.iter().all(|c| c.holds(&view))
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
