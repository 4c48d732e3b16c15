//! A run's progress on a terminal: one bar with steps, return, steps/s, actors alive and ETA
//! (indicatif). Off a terminal, or when `RUST_LOG` asks for logs, one log line per iteration
//! instead.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressStyle};

use crate::run::metrics::MetricsRow;

pub struct Progress {
    bar: ProgressBar,
    iterations: u64,
}

impl Progress {
    /// A bar over `iterations`, starting at `done` (a resumed run).
    pub fn new(iterations: u64, done: u64) -> Progress {
        let bar = if std::io::stderr().is_terminal() && std::env::var_os("RUST_LOG").is_none() {
            let bar = ProgressBar::new(iterations);
            bar.set_style(
                ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:30}] it {pos}/{len} {msg} ETA {eta}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            bar.set_position(done);
            bar.reset_eta();
            bar
        } else {
            ProgressBar::hidden()
        };
        Progress { bar, iterations }
    }

    /// Shows iteration `row`; `actors`: the live actors of a distributed run.
    pub fn update(&self, row: &MetricsRow, actors: Option<u32>) {
        let mut line = format!(
            "step {} return {:.1} kl {:.4} {:.0} steps/s",
            row.global_step, row.episode_return_mean, row.update.approx_kl, row.steps_per_s
        );
        if let Some(n) = actors {
            line += &format!(" actors {n}");
        }
        if self.bar.is_hidden() {
            tracing::info!("iteration {}/{} {line}", row.iteration, self.iterations);
        } else {
            self.bar.set_position(row.iteration);
            self.bar.set_message(line);
        }
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
