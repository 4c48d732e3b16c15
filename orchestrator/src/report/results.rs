//! `orchestrator results`: the per-seed values of a suite directory (`scripts/suite.sh` writes
//! OUT/<task>-s<seed>/ run dirs) as CSV, and a Markdown table per task of mean, median, IQM and
//! 95% bootstrap confidence intervals ([`crate::report::stats`]). Every expected seed appears: one that
//! did not complete or has no run dir is listed as such, never dropped.

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use protocol::run_dir::RunDir;

use crate::report::plot::{Band, Curve, mean_band, read_points};
use crate::report::stats::{bootstrap_ci, iqm, mean, median, std};
use crate::report::threshold;
use crate::run::table::{self, Table};

#[derive(Debug, Clone, clap::Args)]
pub struct ResultsArgs {
    /// The suite directory, holding <task>-s<seed>/ run dirs.
    #[arg(value_name = "OUT")]
    pub out: PathBuf,
    /// Tasks expected, space- or comma-separated [default: those with run dirs in OUT].
    #[arg(long)]
    pub tasks: Option<String>,
    /// Seeds expected, space- or comma-separated [default: those with run dirs in OUT].
    #[arg(long)]
    pub seeds: Option<String>,
    /// Write the per-seed values here as CSV (task,seed,final,eval,wall_s,steps,status).
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Write the Markdown table here too (it is always printed).
    #[arg(long, value_name = "FILE")]
    pub md: Option<PathBuf>,
    /// Per-seed CSVs of earlier rounds (as --csv writes them): a seed OUT has not completed is
    /// taken from them when they hold it completed, so a suite run over several sessions is
    /// tabulated as one.
    #[arg(long, value_name = "FILE")]
    pub merge: Vec<PathBuf>,
    /// Returns whose time to reach a table gives (per seed, median, IQM with its 95% CI): space-
    /// or comma-separated, each `VALUE` for every task or `TASK=VALUE` (`"1000 Ant=5000"`).
    #[arg(long, value_name = "RETURNS")]
    pub thresholds: Option<String>,
}

/// One expected run: its values, or why it has none.
#[derive(Debug, Clone, PartialEq)]
pub struct SeedResult {
    pub task: String,
    pub seed: u64,
    /// episode_return_mean over the last 100 training episodes.
    pub final_return: f64,
    /// Deterministic eval's return_mean (NaN without eval.json).
    pub eval: f64,
    pub wall_s: f64,
    pub steps: u64,
    /// "completed", "wall budget" (it ran to its max_wall_s), "stopped: <reason>", "no summary"
    /// or "no run dir".
    pub status: String,
}

impl SeedResult {
    /// It ran to its end: its last step, or its wall budget.
    pub fn completed(&self) -> bool {
        self.status == "completed" || self.status == WALL_BUDGET
    }
}

const WALL_BUDGET: &str = "wall budget";

pub fn run(args: &ResultsArgs) -> anyhow::Result<()> {
    let found = run_dirs(&args.out)?;
    let tasks: Vec<String> = match &args.tasks {
        Some(t) => crate::args::list(t, "--tasks")?,
        None => found
            .iter()
            .map(|(t, _)| t.clone())
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect(),
    };
    let seeds: Vec<u64> = match &args.seeds {
        Some(s) => crate::args::list(s, "--seeds")?,
        None => found
            .iter()
            .map(|(_, s)| *s)
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect(),
    };
    if tasks.is_empty() || seeds.is_empty() {
        bail!(
            "no <task>-s<seed> run dirs in {} and no --tasks/--seeds: nothing to report",
            args.out.display()
        );
    }
    let mut earlier = Vec::new();
    for path in &args.merge {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        earlier.extend(parse_csv(path, &text).with_context(|| format!("{}", path.display()))?);
    }
    let mut results = Vec::new();
    for task in &tasks {
        for &seed in &seeds {
            let here = read_seed(&args.out, task, seed);
            let before = earlier
                .iter()
                .find(|r| r.task == *task && r.seed == seed && r.completed());
            results.push(match before {
                Some(r) if !here.completed() => r.clone(),
                _ => here,
            });
        }
    }
    if let Some(path) = &args.csv {
        write_file(path, &csv(&results))?;
    }
    let thresholds = args
        .thresholds
        .as_deref()
        .map(threshold::parse)
        .transpose()?;
    let mut table = markdown(&tasks, &results);
    for source in [CurveSource::Training, CurveSource::Eval] {
        table.push_str(&best_of_mean_table(&args.out, &tasks, &results, source));
    }
    if let Some(thresholds) = thresholds {
        // The seeds completed here (one taken from a --merge CSV has no curve in OUT).
        let done: Vec<(String, u64)> = results
            .iter()
            .filter(|r| r.completed() && args.out.join(format!("{}-s{}", r.task, r.seed)).is_dir())
            .map(|r| (r.task.clone(), r.seed))
            .collect();
        table.push_str(&threshold::table(&args.out, &tasks, &done, &thresholds));
    }
    if let Some(path) = &args.md {
        write_file(path, &table)?;
    }
    print!("{table}");
    Ok(())
}

/// The (task, seed) of every `<task>-s<seed>` directory in `out`.
fn run_dirs(out: &Path) -> anyhow::Result<Vec<(String, u64)>> {
    let entries = std::fs::read_dir(out)
        .with_context(|| format!("reading the suite dir {}", out.display()))?;
    let mut found = Vec::new();
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some((task, seed)) = name.rsplit_once("-s")
            && let Ok(seed) = seed.parse()
            && entry.path().is_dir()
        {
            found.push((task.to_string(), seed));
        }
    }
    found.sort();
    Ok(found)
}

fn read_seed(out: &Path, task: &str, seed: u64) -> SeedResult {
    let dir = out.join(format!("{task}-s{seed}"));
    let mut r = SeedResult {
        task: task.to_string(),
        seed,
        final_return: f64::NAN,
        eval: f64::NAN,
        wall_s: f64::NAN,
        steps: 0,
        status: "no run dir".into(),
    };
    if !dir.is_dir() {
        return r;
    }
    let files = RunDir::new(&dir);
    let json = |file: PathBuf| -> Option<serde_json::Value> {
        let text = std::fs::read_to_string(file).ok()?;
        serde_json::from_str(&text).ok()
    };
    let Some(summary) = json(files.summary()) else {
        r.status = "no summary".into();
        return r;
    };
    let number = |v: &serde_json::Value, key: &str| v.get(key).and_then(|x| x.as_f64());
    r.final_return = number(&summary, "final_episode_return_mean").unwrap_or(f64::NAN);
    r.wall_s = number(&summary, "wall_s").unwrap_or(f64::NAN);
    r.steps = summary
        .get("total_steps")
        .and_then(|x| x.as_u64())
        .unwrap_or(0);
    let stopped = summary.get("stopped").and_then(|x| x.as_str());
    r.status = if summary.get("completed").and_then(|x| x.as_bool()) == Some(true) {
        "completed".into()
    } else if stopped == Some("wall_budget") {
        WALL_BUDGET.into()
    } else {
        format!("stopped: {}", stopped.unwrap_or("not completed"))
    };
    if let Some(eval) = json(files.eval()) {
        r.eval = number(&eval, "return_mean").unwrap_or(f64::NAN);
    }
    r
}

/// The per-seed CSV's columns.
const CSV_HEADER: [&str; 7] = ["task", "seed", "final", "eval", "wall_s", "steps", "status"];

pub fn csv(results: &[SeedResult]) -> String {
    let rows = results.iter().map(|r| {
        [
            r.task.clone(),
            r.seed.to_string(),
            format!("{:.3}", r.final_return),
            format!("{:.3}", r.eval),
            format!("{:.1}", r.wall_s),
            r.steps.to_string(),
            r.status.clone(),
        ]
    });
    table::text(&CSV_HEADER, rows)
}

/// Reads a CSV [`csv`] wrote.
pub fn parse_csv(path: &Path, text: &str) -> anyhow::Result<Vec<SeedResult>> {
    let table = Table::parse(path, text)?;
    if table.header != CSV_HEADER {
        bail!(
            "not a per-seed results CSV (its header must be {})",
            CSV_HEADER.join(",")
        );
    }
    #[derive(serde::Deserialize)]
    struct Row {
        task: String,
        seed: u64,
        r#final: f64,
        eval: f64,
        wall_s: f64,
        steps: u64,
        status: String,
    }
    let rows: Vec<Row> = table.records()?;
    Ok(rows
        .into_iter()
        .map(|r| SeedResult {
            task: r.task,
            seed: r.seed,
            final_return: r.r#final,
            eval: r.eval,
            wall_s: r.wall_s,
            steps: r.steps,
            status: r.status,
        })
        .collect())
}

fn interval((lo, hi): (f64, f64)) -> String {
    format!("[{lo:.1}, {hi:.1}]")
}

/// `xs`'s 95% bootstrap CI of `statistic`, or "—" for a single seed (nothing to resample).
fn ci_of(xs: &[f64], statistic: fn(&[f64]) -> f64) -> String {
    if xs.len() < 2 {
        return "—".to_string();
    }
    interval(bootstrap_ci(xs, statistic))
}

/// One row per task over its completed seeds; the others are named in the last column.
pub fn markdown(tasks: &[String], results: &[SeedResult]) -> String {
    let mut text = String::from(
        "| task | seeds | final: mean ± std | median | IQM | mean 95% CI | IQM 95% CI \
         | eval: mean [95% CI] | wall s | not completed |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for task in tasks {
        let mine: Vec<&SeedResult> = results.iter().filter(|r| &r.task == task).collect();
        let done: Vec<&SeedResult> = mine.iter().copied().filter(|r| r.completed()).collect();
        let failed: Vec<String> = mine
            .iter()
            .filter(|r| !r.completed())
            .map(|r| format!("{} ({})", r.seed, r.status))
            .collect();
        let failed = if failed.is_empty() {
            "—".into()
        } else {
            failed.join(", ")
        };
        if done.is_empty() {
            let _ = writeln!(
                text,
                "| {task} | 0/{} | — | — | — | — | — | — | — | {failed} |",
                mine.len()
            );
            continue;
        }
        let finals: Vec<f64> = done.iter().map(|r| r.final_return).collect();
        let evals: Vec<f64> = done
            .iter()
            .map(|r| r.eval)
            .filter(|e| e.is_finite())
            .collect();
        let walls: Vec<f64> = done.iter().map(|r| r.wall_s).collect();
        let eval = if evals.is_empty() {
            "—".to_string()
        } else {
            format!("{:.1} {}", mean(&evals), ci_of(&evals, mean))
        };
        // The sample std of one seed is undefined.
        let spread = if finals.len() < 2 {
            "—".to_string()
        } else {
            format!("{:.1}", std(&finals))
        };
        let _ = writeln!(
            text,
            "| {task} | {}/{} | {:.1} ± {spread} | {:.1} | {:.1} | {} | {} | {eval} | {:.0} | {failed} |",
            done.len(),
            mine.len(),
            mean(&finals),
            median(&finals),
            iqm(&finals),
            ci_of(&finals, mean),
            ci_of(&finals, iqm),
            mean(&walls),
        );
    }
    text.push_str(
        "\n± is the sample standard deviation over seeds (n − 1). CIs: 95% percentile bootstrap \
         over seeds, 10,000 resamples. IQM: mean of the middle half of the seeds.\n",
    );
    text
}

/// Points of the mean curve searched for its best: one per ~30k steps of a 1M-step run, as often
/// as Tianshou evaluates (once per 30,000-step epoch).
pub const BEST_OF_MEAN_POINTS: usize = 34;

/// The best point of the mean learning curve over seeds: (step, mean, 95% CI of the mean there).
/// This is how Tianshou and the TD3 paper report ("max average return"): the maximum over the
/// run of the seeds' average, not the average of each seed's final value.
pub fn best_of_mean(curves: &[&Curve]) -> Option<(f64, f64, f64, f64)> {
    mean_band(curves, BEST_OF_MEAN_POINTS, Band::Ci)
        .into_iter()
        .filter(|p| p.1.is_finite())
        .max_by(|a, b| a.1.total_cmp(&b.1))
}

/// Where a best-of-the-mean table takes each seed's curve from.
#[derive(Clone, Copy)]
enum CurveSource {
    /// metrics.csv's episode_return_mean (the last 100 training episodes).
    Training,
    /// eval_curve.csv's return_mean (`eval --curve`'s deterministic evaluations).
    Eval,
}

impl CurveSource {
    fn points(self, run_dir: &Path) -> Option<Vec<(f64, f64)>> {
        match self {
            CurveSource::Training => read_points(
                &RunDir::new(run_dir).metrics(),
                "global_step",
                "episode_return_mean",
            ),
            CurveSource::Eval => read_points(
                &RunDir::new(run_dir).eval_curve(),
                "global_step",
                "return_mean",
            ),
        }
        .ok()
    }
}

/// A table of each task's [`best_of_mean`] over the completed seeds whose run dir in `out` has
/// the source's curve (seeds taken from --merge CSVs have none). The eval table is left out
/// when no run has an eval curve.
fn best_of_mean_table(
    out: &Path,
    tasks: &[String],
    results: &[SeedResult],
    source: CurveSource,
) -> String {
    let mut rows = String::new();
    let mut any = false;
    for task in tasks {
        let done: Vec<&SeedResult> = results
            .iter()
            .filter(|r| &r.task == task && r.completed())
            .collect();
        let curves: Vec<Curve> = done
            .iter()
            .filter_map(|r| source.points(&out.join(format!("{task}-s{}", r.seed))))
            .map(|points| Curve {
                task: task.clone(),
                label: String::new(),
                points,
            })
            .collect();
        any |= !curves.is_empty();
        let refs: Vec<&Curve> = curves.iter().collect();
        let best = match best_of_mean(&refs) {
            Some((step, m, lo, hi)) => format!("{m:.1} {} | {step:.0}", interval((lo, hi))),
            None => "— | —".into(),
        };
        let _ = writeln!(
            rows,
            "| {task} | {}/{} | {best} |",
            curves.len(),
            done.len()
        );
    }
    let (what, note) = match source {
        CurveSource::Training => (
            "curve",
            "episode_return_mean averaged over seeds at 34 evenly spaced steps (each seed \
             interpolated), and the highest of those averages (Tianshou's and the TD3 paper's \
             \"max average return\"; they average test episodes, this the last 100 training \
             episodes)",
        ),
        CurveSource::Eval if !any => return String::new(),
        CurveSource::Eval => (
            "eval curve",
            "the same over `eval --curve`'s deterministic evaluations of the kept policies \
             (eval_curve.csv), as Tianshou's test episodes",
        ),
    };
    format!(
        "\n| task | seeds with {what}s | best of the mean {what} [95% CI] | at step |\n\
         |---|---|---|---|\n{rows}\nBest of the mean {what}: {note}.\n"
    )
}

fn write_file(path: &Path, text: &str) -> anyhow::Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    protocol::file::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seed(task: &str, seed: u64, final_return: f64, status: &str) -> SeedResult {
        SeedResult {
            task: task.into(),
            seed,
            final_return,
            eval: final_return + 1.0,
            wall_s: 10.0,
            steps: 1000,
            status: status.into(),
        }
    }

    #[test]
    fn a_seed_that_did_not_complete_is_listed_not_averaged() {
        let results = vec![
            seed("Hopper", 1, 100.0, "completed"),
            seed("Hopper", 2, 300.0, "completed"),
            seed("Hopper", 3, 9999.0, "stopped: every actor was given up"),
            seed("Hopper", 4, f64::NAN, "no run dir"),
        ];
        let table = markdown(&["Hopper".into()], &results);
        let row = table.lines().nth(2).expect("the task's row");
        assert!(
            row.starts_with("| Hopper | 2/4 | 200.0 ± 141.4 | 200.0 |"),
            "{row}"
        );
        assert!(
            row.contains("3 (stopped: every actor was given up), 4 (no run dir)"),
            "{row}"
        );
        let csv = csv(&results);
        assert_eq!(csv.lines().count(), 5);
        assert!(
            csv.contains("Hopper,4,NaN,NaN,10.0,1000,no run dir"),
            "{csv}"
        );
    }

    #[test]
    fn one_seed_has_no_spread_and_no_interval() {
        let results = vec![seed("Ant", 101, 312.6, "completed")];
        let table = markdown(&["Ant".into()], &results);
        let row = table.lines().nth(2).expect("the task's row");
        assert!(
            row.starts_with("| Ant | 1/1 | 312.6 ± — | 312.6 | 312.6 | — | — |"),
            "{row}"
        );
        assert!(!row.contains("NaN"), "{row}");
    }

    #[test]
    fn the_best_of_the_mean_curve_is_the_highest_average_not_the_average_of_highs() {
        let curve = |points: Vec<(f64, f64)>| Curve {
            task: "Ant".into(),
            label: "x".into(),
            points,
        };
        // The seeds peak at different times (100 at step 20, 80 at step 46; the grid is every 2
        // steps to 66): the mean curve's best is 50 at step 20, not the mean of the peaks (90).
        let early = curve(vec![(0.0, 0.0), (20.0, 100.0), (40.0, 0.0), (66.0, 0.0)]);
        let late = curve(vec![(0.0, 0.0), (26.0, 0.0), (46.0, 80.0), (66.0, 0.0)]);
        let (step, m, lo, hi) = best_of_mean(&[&early, &late]).expect("a best point");
        assert!(
            (m - 50.0).abs() < 1e-9 && (step - 20.0).abs() < 1e-9,
            "{step} {m}"
        );
        assert!(lo <= m && m <= hi);
        assert!(best_of_mean(&[]).is_none());
    }

    #[test]
    fn a_csv_reads_back_as_written_and_bad_lines_are_named() {
        let results = vec![
            seed("Ant", 101, 1490.689, "completed"),
            seed(
                "Ant",
                102,
                f64::NAN,
                "stopped: learner exited, \"code 1\"\n(see log)",
            ),
        ];
        let p = Path::new("seeds.csv");
        let back = parse_csv(p, &csv(&results)).expect("parses");
        assert_eq!(back[0].final_return, 1490.689);
        assert!(back[1].final_return.is_nan());
        assert_eq!(back[1].status, results[1].status, "quoted, not rewritten");
        let bad = "task,seed,final,eval,wall_s,steps,status\nAnt,x,1,1,1,1,completed\n";
        assert!(
            parse_csv(p, bad)
                .unwrap_err()
                .to_string()
                .contains("line 2")
        );
        assert!(parse_csv(p, "a,b\n").is_err());
    }
}
