//! The best policy so far (`eval_every`): after each evaluation the scored policy, when its mean
//! return beats every earlier one's (strictly: the first to reach a score keeps it), becomes
//! best.safetensors and best.onnx, with its figures in their metadata. A resumed run reads them
//! back from best.safetensors, so it keeps its best.
//!
//! Owns best.*, and the learner's policies in eval/ once they are scored (it removes them, and
//! the folder when the run ends). Never decides when to evaluate: the evaluator does.

use std::path::Path;

use anyhow::Context;
use policy::export::Evaluation;
use protocol::run_dir::RunDir;
use protocol::wire::EvalReport;

pub struct BestKeeper {
    run_dir: RunDir,
    pub best: Option<EvalReport>,
}

impl BestKeeper {
    /// The run's best so far: none, or the one a resumed run's best.safetensors records.
    pub fn open(run_dir: &Path) -> BestKeeper {
        let run_dir = RunDir::new(run_dir);
        let path = run_dir.best();
        let best = match path.is_file().then(|| policy::export::load_model(&path)) {
            None => None,
            Some(Ok((_, _, info))) => info.evaluation.map(|e| EvalReport {
                iteration: info.policy_version,
                global_step: info.global_step,
                episodes: e.episodes,
                return_mean: e.return_mean,
                return_std: e.return_std,
                length_mean: e.length_mean,
            }),
            Some(Err(e)) => {
                tracing::warn!("{e}: the next evaluation's policy replaces it as the best");
                None
            }
        };
        if let Some(b) = &best {
            tracing::info!(
                "the best policy so far: iteration {} (step {}), return {:.1}",
                b.iteration,
                b.global_step,
                b.return_mean
            );
        }
        BestKeeper { run_dir, best }
    }

    /// Takes evaluation `r` of the policy the learner left in eval/; returns whether it is the new
    /// best (then written as best.*). The scored policy and any older one left there are removed.
    pub fn record(&mut self, r: &EvalReport) -> anyhow::Result<bool> {
        let better = self.best.is_none_or(|b| r.return_mean > b.return_mean);
        let written = if better { self.write(r) } else { Ok(()) };
        self.remove_candidates_through(r.iteration);
        written.map(|()| {
            if better {
                self.best = Some(*r);
            }
            better
        })
    }

    fn write(&self, r: &EvalReport) -> anyhow::Result<()> {
        let candidate = self.run_dir.eval_candidate(r.iteration);
        let (snapshot, obs_rms, mut info) = policy::export::load_model(&candidate)
            .with_context(|| format!("the policy of iteration {} for best.*", r.iteration))?;
        info.evaluation = Some(Evaluation {
            return_mean: r.return_mean,
            return_std: r.return_std,
            length_mean: r.length_mean,
            episodes: r.episodes,
        });
        policy::onnx::save_onnx(&self.run_dir.best_onnx(), &snapshot, &info, false)?;
        policy::export::save_model(&self.run_dir.best(), &snapshot, &obs_rms, &info)?;
        tracing::info!(
            "new best policy: iteration {} (step {}), return {:.1} ± {:.1}",
            r.iteration,
            r.global_step,
            r.return_mean,
            r.return_std
        );
        Ok(())
    }

    fn remove_candidates_through(&self, iteration: u64) {
        let dir = self.run_dir.eval_candidates();
        for (_, path) in RunDir::iteration_files(&dir)
            .into_iter()
            .take_while(|(i, _)| *i <= iteration)
        {
            let _ = std::fs::remove_file(&path);
        }
    }

    /// The run ended: what the evaluator did not get to is removed with eval/.
    pub fn finish(&self) {
        let dir = self.run_dir.eval_candidates();
        if dir.exists()
            && let Err(e) = std::fs::remove_dir_all(&dir)
        {
            tracing::warn!("removing {}: {e}", dir.display());
        }
    }

    /// A policy is waiting in eval/ that was not scored yet.
    pub fn pending(&self) -> bool {
        !RunDir::iteration_files(&self.run_dir.eval_candidates()).is_empty()
    }
}
