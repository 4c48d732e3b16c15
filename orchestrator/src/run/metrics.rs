//! The run directory's `metrics.csv` (one row per iteration) and `summary.json`.

use std::collections::VecDeque;
use std::path::Path;

use anyhow::Context;

use protocol::file::Appender;
use protocol::run_dir::RunDir;
use protocol::wire::{EvalReport, UpdateFigures};

use crate::run::table::{self, Table};
use crate::run::tensorboard::EventWriter;

/// Episode figures are means over this many most recent finished episodes (as CleanRL reports).
pub const EPISODE_WINDOW: usize = 100;
/// `recent_return_mean` is over this many: with 1000-step episodes the 100-episode window spans
/// 100k steps and lags the policy by as much.
pub const RECENT_WINDOW: usize = 10;

/// The most recent finished episodes.
#[derive(Debug, Default, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeWindow {
    episodes: VecDeque<(f64, u32)>,
    pub total: u64,
}

impl EpisodeWindow {
    pub fn push(&mut self, ret: f64, len: u32) {
        if self.episodes.len() == EPISODE_WINDOW {
            self.episodes.pop_front();
        }
        self.episodes.push_back((ret, len));
        self.total += 1;
    }

    /// Mean return of the last `n` finished episodes (NaN before the first ends).
    pub fn recent_return(&self, n: usize) -> f64 {
        let recent: Vec<f64> = self.episodes.iter().rev().take(n).map(|e| e.0).collect();
        if recent.is_empty() {
            f64::NAN
        } else {
            recent.iter().sum::<f64>() / recent.len() as f64
        }
    }

    /// (mean return, mean length), NaN before the first episode ends.
    pub fn means(&self) -> (f64, f64) {
        if self.episodes.is_empty() {
            return (f64::NAN, f64::NAN);
        }
        let n = self.episodes.len() as f64;
        let ret = self.episodes.iter().map(|e| e.0).sum::<f64>() / n;
        let len = self.episodes.iter().map(|e| e.1 as f64).sum::<f64>() / n;
        (ret, len)
    }
}

/// One row of metrics.csv.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct MetricsRow {
    pub iteration: u64,
    pub global_step: u64,
    pub wall_s: f64,
    pub episode_return_mean: f64,
    pub episode_length_mean: f64,
    pub recent_return_mean: f64,
    pub episodes: u64,
    /// approx_kl, epochs_run, clip_frac, policy_loss, value_loss, entropy, lr, std.
    #[serde(flatten)]
    pub update: UpdateFigures,
    pub steps_per_s: f64,
    /// Columns of the distributed runtime (absent in serial runs).
    #[serde(flatten)]
    pub runtime: Option<RuntimeColumns>,
    /// The evaluation that arrived since the previous row, if any: the eval_* columns of a run
    /// with eval_every (TensorBoard has it from [`MetricsWriter::evaluation`]).
    #[serde(skip)]
    pub eval: Option<EvalReport>,
}

/// metrics.csv columns only the distributed runtime has.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RuntimeColumns {
    pub actors_alive: u32,
    pub chunks_received: u64,
    pub chunks_stale: u64,
    /// Chunks refused as invalid: a codec check failed, a duplicate, a round outside the window,
    /// or a sender that is not a live member.
    pub chunks_invalid: u64,
    /// Largest (learner version − chunk version) among the chunks used.
    pub policy_lag: u64,
    /// Seconds of the iteration the learner spent in the update (the rest: gathering chunks).
    pub update_s: f64,
    /// Actor seconds behind the iteration's chunks, summed over actors: physics, policy
    /// (inference and sampling), publishing chunks, waiting for weights.
    pub actor_physics_s: f64,
    pub actor_inference_s: f64,
    pub actor_publish_s: f64,
    pub actor_wait_s: f64,
    /// Live actors per host, `host=count` joined by `;` (the orchestrator's host first).
    pub actors_per_host: String,
}

impl MetricsRow {
    pub const HEADER: &'static str = "iteration,global_step,wall_s,episode_return_mean,\
        episode_length_mean,recent_return_mean,episodes,approx_kl,epochs_run,clip_frac,policy_loss,value_loss,\
        entropy,lr,std,steps_per_s";
    pub const RUNTIME_HEADER: &'static str = ",actors_alive,chunks_received,chunks_stale,chunks_invalid,policy_lag,update_s,\
         actor_physics_s,actor_inference_s,actor_publish_s,actor_wait_s,actors_per_host";
    /// Columns of a run with eval_every > 0: the policy of eval_global_step scored over
    /// eval_episodes deterministic episodes (nan in rows no evaluation arrived before).
    pub const EVAL_HEADER: &'static str =
        ",eval_return_mean,eval_return_std,eval_length_mean,eval_global_step";

    /// The eval_* fields: nan in rows no evaluation arrived before.
    fn eval_fields(&self) -> Vec<String> {
        match &self.eval {
            Some(e) => [e.return_mean, e.return_std, e.length_mean]
                .iter()
                .map(f64::to_string)
                .chain([e.global_step.to_string()])
                .collect(),
            None => vec!["nan".into(); 4],
        }
    }

    /// The fields of [`MetricsRow::HEADER`] (and [`MetricsRow::RUNTIME_HEADER`]'s when present).
    fn fields(&self) -> Vec<String> {
        let (r, u) = (self, &self.update);
        let mut fields = vec![
            r.iteration.to_string(),
            r.global_step.to_string(),
            format!("{:.3}", r.wall_s),
            r.episode_return_mean.to_string(),
            r.episode_length_mean.to_string(),
            r.recent_return_mean.to_string(),
            r.episodes.to_string(),
            u.approx_kl.to_string(),
            u.epochs_run.to_string(),
            u.clip_frac.to_string(),
            u.policy_loss.to_string(),
            u.value_loss.to_string(),
            u.entropy.to_string(),
            u.lr.to_string(),
            u.std.to_string(),
            format!("{:.1}", r.steps_per_s),
        ];
        if let Some(c) = &r.runtime {
            fields.extend([
                c.actors_alive.to_string(),
                c.chunks_received.to_string(),
                c.chunks_stale.to_string(),
                c.chunks_invalid.to_string(),
                c.policy_lag.to_string(),
            ]);
            fields.extend(
                [
                    c.update_s,
                    c.actor_physics_s,
                    c.actor_inference_s,
                    c.actor_publish_s,
                    c.actor_wait_s,
                ]
                .iter()
                .map(|s| format!("{s:.4}")),
            );
            fields.push(c.actors_per_host.clone());
        }
        fields
    }
}

/// Which column groups a metrics.csv has besides [`MetricsRow::HEADER`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Columns {
    /// The distributed runtime's ([`MetricsRow::RUNTIME_HEADER`]).
    pub runtime: bool,
    /// A run with eval_every > 0 ([`MetricsRow::EVAL_HEADER`]).
    pub eval: bool,
}

impl Columns {
    pub fn header(self) -> String {
        let pick = |on: bool, h: &'static str| if on { h } else { "" };
        format!(
            "{}{}{}",
            MetricsRow::HEADER,
            pick(self.runtime, MetricsRow::RUNTIME_HEADER),
            pick(self.eval, MetricsRow::EVAL_HEADER)
        )
    }
}

/// Appends rows to the run dir's metrics.csv and to TensorBoard event files in its `tb/`, each
/// written out after every row so a crash loses nothing written. A row goes in whole or not at
/// all: one that fails (a full disk) is cut off again, so the file always ends with a whole row.
pub struct MetricsWriter {
    out: Appender,
    events: EventWriter,
    eval: bool,
}

impl MetricsWriter {
    /// A new metrics.csv in `run_dir` with `columns`.
    pub fn create(run_dir: &Path, columns: Columns) -> anyhow::Result<MetricsWriter> {
        let path = RunDir::new(run_dir).metrics();
        let mut out =
            Appender::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let header = table::line(columns.header().split(',')) + "\n";
        out.append(header.as_bytes())
            .context("writing metrics.csv")?;
        let events = EventWriter::create(&RunDir::new(run_dir).tensorboard())?;
        Ok(MetricsWriter {
            out,
            events,
            eval: columns.eval,
        })
    }

    /// Continues the metrics.csv of a resumed run (and starts a new event file beside the old).
    /// A file an older build wrote with other columns is first rewritten under this build's; a
    /// file with eval columns keeps them, whether or not the resumed run evaluates.
    pub fn append(run_dir: &Path, mut columns: Columns) -> anyhow::Result<MetricsWriter> {
        let path = RunDir::new(run_dir).metrics();
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let first = text.lines().next();
        columns.eval |= first.is_some_and(|h| h.ends_with(MetricsRow::EVAL_HEADER));
        let header = columns.header();
        if first.is_some_and(|h| h != header) {
            migrate(&path, &text, &header)?;
        }
        let out = Appender::open(&path).with_context(|| format!("opening {}", path.display()))?;
        let events = EventWriter::create(&RunDir::new(run_dir).tensorboard())?;
        Ok(MetricsWriter {
            out,
            events,
            eval: columns.eval,
        })
    }

    pub fn write(&mut self, row: &MetricsRow) -> anyhow::Result<()> {
        let mut fields = row.fields();
        if self.eval {
            fields.extend(row.eval_fields());
        }
        let line = table::line(&fields) + "\n";
        // A torn last row would be read as one, and a resumed run would append to it.
        self.out
            .append(line.as_bytes())
            .context("writing metrics.csv")?;
        let columns = serde_json::to_value(row).context("metrics row")?;
        let columns = columns.as_object().context("metrics row is a record")?;
        // NaN (no episode finished yet) serializes as null and is left out.
        let scalars: Vec<(String, f32)> = columns
            .iter()
            .filter(|(name, _)| name.as_str() != "global_step")
            .filter_map(|(name, v)| Some((tensorboard_tag(name), v.as_f64()? as f32)))
            .filter(|(_, v)| v.is_finite())
            .collect();
        self.events.scalars(row.global_step, &scalars)
    }

    /// An evaluation's TensorBoard scalars (`eval/…`), at the scored policy's global_step, as
    /// soon as it arrives (its metrics.csv columns go into the next row).
    pub fn evaluation(&mut self, e: &EvalReport) -> anyhow::Result<()> {
        let scalars = [
            ("eval/return_mean", e.return_mean),
            ("eval/return_std", e.return_std),
            ("eval/length_mean", e.length_mean),
        ];
        let scalars: Vec<(String, f32)> = (scalars.iter())
            .map(|(t, v)| (t.to_string(), *v as f32))
            .collect();
        self.events.scalars(e.global_step, &scalars)
    }
}

/// Rewrites `text`, a metrics.csv of an older build, under `header`: every column by name, the
/// ones it lacks as `nan` (no figure), atomically. A column this build no longer writes is an
/// error: nothing is dropped.
fn migrate(path: &Path, text: &str, header: &str) -> anyhow::Result<()> {
    let table = Table::parse(path, text)?;
    let old = &table.header;
    let new: Vec<&str> = header.split(',').collect();
    if let Some(gone) = old.iter().find(|c| !new.contains(&c.as_str())) {
        anyhow::bail!(
            "{} has a column {gone} this build does not write; resume the run with the build that \
             started it",
            path.display()
        );
    }
    let rows = table.rows.iter().map(|fields| {
        new.iter()
            .map(|c| {
                old.iter()
                    .position(|o| o == c)
                    .and_then(|i| fields.get(i))
                    .unwrap_or("nan")
            })
            .collect::<Vec<&str>>()
    });
    let out = table::text(&new, rows);
    protocol::file::write_atomic(path, out.as_bytes())
        .with_context(|| format!("rewriting {}", path.display()))?;
    let added: Vec<&&str> = (new.iter())
        .filter(|c| !old.iter().any(|o| o == *c))
        .collect();
    tracing::info!(
        "{} was written by an older build: its rows now have this build's columns ({added:?} as nan)",
        path.display()
    );
    Ok(())
}

/// The metrics.csv columns that measure wall-clock time, which differ between otherwise identical
/// runs (the determinism checks leave them out): exactly the columns whose names end in `_s`
/// (a test holds them to it, so scripts/same-numbers.sh can go by the name).
pub const WALL_CLOCK_COLUMNS: &[&str] = &[
    "wall_s",
    "steps_per_s",
    "update_s",
    "actor_physics_s",
    "actor_inference_s",
    "actor_publish_s",
    "actor_wait_s",
];

/// The metrics.csv columns that say where the actors ran, which differ between runs that learn
/// identically on different placements (one host or several); text, not numbers.
pub const PLACEMENT_COLUMNS: &[&str] = &["actors_per_host"];

/// TensorBoard groups charts by the tag's prefix (as CleanRL's charts/ and losses/).
fn tensorboard_tag(column: &str) -> String {
    let group = match column {
        "approx_kl" | "epochs_run" | "clip_frac" | "policy_loss" | "value_loss" | "entropy" => {
            "losses"
        }
        "actors_alive" | "chunks_received" | "chunks_stale" | "chunks_invalid" | "policy_lag"
        | "iteration" => "runtime",
        c if WALL_CLOCK_COLUMNS.contains(&c) => "runtime",
        _ => "charts",
    };
    format!("{group}/{column}")
}

/// summary.json at the end of a run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    pub task: String,
    pub seed: u64,
    pub total_steps: u64,
    pub iterations: u64,
    pub wall_s: f64,
    pub final_episode_return_mean: f64,
    pub final_episode_length_mean: f64,
    pub episodes: u64,
    pub kl_early_stops: u64,
    pub skipped_updates: u64,
    /// score_thresholds: when each was first crossed (left out without any).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub thresholds: Vec<Crossing>,
}

/// Where a return was first reached: the run's wall clock and the policy's environment steps.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct At {
    pub wall_s: f64,
    pub step: u64,
}

/// summary.json's record of one of score_thresholds: when the training return first reached it
/// and, in a run with evaluations, when an evaluation's mean return did (null: not yet).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Crossing {
    pub value: f64,
    pub training: Option<At>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub evaluation: Option<At>,
}

/// Writes `value` as pretty JSON to `path` atomically (temp file, then rename).
pub fn write_json_atomic(path: &Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(value).context("serializing JSON")?;
    protocol::file::write_atomic(path, (text + "\n").as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {

    use super::{Columns, MetricsRow, MetricsWriter};

    const RUNTIME: Columns = Columns {
        runtime: true,
        eval: false,
    };

    #[test]
    fn the_wall_clock_columns_are_the_ones_named_in_seconds() {
        let header = Columns {
            runtime: true,
            eval: true,
        }
        .header();
        let seconds: Vec<&str> = header.split(',').filter(|c| c.ends_with("_s")).collect();
        assert_eq!(seconds, super::WALL_CLOCK_COLUMNS);
    }

    #[test]
    fn an_older_builds_metrics_csv_is_rewritten_under_todays_columns_losing_nothing() {
        let dir = std::env::temp_dir().join(format!("ppo-metrics-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let path = protocol::run_dir::RunDir::new(&dir).metrics();
        // Today's columns less chunks_invalid, one row.
        let header = format!("{}{}", MetricsRow::HEADER, MetricsRow::RUNTIME_HEADER);
        let old: Vec<&str> = header
            .split(',')
            .filter(|c| *c != "chunks_invalid")
            .collect();
        let row: Vec<String> = (0..old.len()).map(|i| i.to_string()).collect();
        std::fs::write(&path, format!("{}\n{}\n", old.join(","), row.join(","))).expect("write");
        drop(MetricsWriter::append(&dir, RUNTIME).expect("append"));
        let text = std::fs::read_to_string(&path).expect("read");
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(header.as_str()));
        let fields: Vec<&str> = lines.next().expect("the row").split(',').collect();
        let at = |c: &str| header.split(',').position(|h| h == c).expect("column");
        assert_eq!(fields[at("chunks_invalid")], "nan");
        assert_eq!(
            fields[at("chunks_stale")],
            row[old.iter().position(|c| *c == "chunks_stale").expect("old")]
        );
        assert_eq!(fields[at("iteration")], "0");
        // A column this build does not write is refused, and the file kept.
        std::fs::write(&path, "iteration,mystery\n1,2\n").expect("write");
        assert!(MetricsWriter::append(&dir, RUNTIME).is_err());
        assert_eq!(
            std::fs::read_to_string(&path).expect("kept"),
            "iteration,mystery\n1,2\n"
        );
        std::fs::remove_dir_all(&dir).expect("clean");
    }
}
