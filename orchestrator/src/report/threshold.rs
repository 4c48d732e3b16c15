//! Time to a score: when each seed's training return (metrics.csv's episode_return_mean over the
//! last 100 episodes, counted once 100 have ended: a mean of the first few is luck) first reached
//! a threshold, in wall-clock seconds (its wall_s: everything of
//! the run counted) and in steps, and the statistics over seeds. A seed that never reached it
//! counts as never (∞) in the median, as time-to-solve tables do, and is named.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::bail;
use protocol::run_dir::RunDir;

use crate::report::stats::{bootstrap_ci, iqm, median};
use crate::run::metrics::{At, Crossing, EPISODE_WINDOW};
use crate::run::table::Table;

/// A threshold for one task, or (task `None`) for every task.
#[derive(Debug, Clone, PartialEq)]
pub struct Threshold {
    pub task: Option<String>,
    pub value: f64,
}

/// `--thresholds`: space- or comma-separated `VALUE` (every task) or `TASK=VALUE`.
pub fn parse(text: &str) -> anyhow::Result<Vec<Threshold>> {
    let mut out = Vec::new();
    for word in text.split(|c: char| c == ',' || c.is_whitespace()) {
        if word.is_empty() {
            continue;
        }
        let (task, value) = match word.split_once('=') {
            Some((t, v)) => (Some(t.to_string()), v),
            None => (None, word),
        };
        let Ok(value) = value.parse::<f64>() else {
            bail!("--thresholds: {word:?} is not VALUE or TASK=VALUE (e.g. 1000 or Ant=5000)");
        };
        if !value.is_finite() {
            bail!("--thresholds: {word:?} is not a finite return");
        }
        out.push(Threshold { task, value });
    }
    if out.is_empty() {
        bail!("--thresholds names no threshold (e.g. --thresholds \"1000 Ant=5000\")");
    }
    Ok(out)
}

/// Each of `values`' crossings in a run dir's metrics.csv (a resumed run's rows included).
pub fn crossings(run_dir: &Path, values: &[f64]) -> anyhow::Result<Vec<Crossing>> {
    if values.is_empty() {
        return Ok(Vec::new());
    }
    let table = Table::read(&RunDir::new(run_dir).metrics())?;
    let evaluated = table.column("eval_return_mean").is_ok();
    values
        .iter()
        .map(|&value| {
            Ok(Crossing {
                value,
                training: training_crossing(&table, value)?,
                evaluation: if evaluated {
                    evaluation_crossing(&table, value)?
                } else {
                    None
                },
            })
        })
        .collect()
}

/// The first row whose training return, over a full window of episodes, reached `value`.
fn training_crossing(table: &Table, value: f64) -> anyhow::Result<Option<At>> {
    let returns = table.numbers("episode_return_mean")?;
    let episodes = table.numbers("episodes")?;
    let at =
        (0..returns.len()).find(|&i| episodes[i] >= EPISODE_WINDOW as f64 && returns[i] >= value);
    at_row(table, at, "global_step")
}

/// The first row whose evaluation reached `value`: its wall clock when it arrived, and the steps
/// of the policy it scored.
fn evaluation_crossing(table: &Table, value: f64) -> anyhow::Result<Option<At>> {
    let returns = table.numbers("eval_return_mean")?;
    let at = returns.iter().position(|&r| r >= value);
    at_row(table, at, "eval_global_step")
}

fn at_row(table: &Table, row: Option<usize>, steps: &str) -> anyhow::Result<Option<At>> {
    let Some(i) = row else { return Ok(None) };
    Ok(Some(At {
        wall_s: table.numbers("wall_s")?[i],
        step: table.numbers(steps)?[i] as u64,
    }))
}

/// One row per task and threshold over `seeds` (the completed seeds' run dirs in `out`).
pub fn table(
    out: &Path,
    tasks: &[String],
    seeds: &[(String, u64)],
    thresholds: &[Threshold],
) -> String {
    let mut rows = String::new();
    for task in tasks {
        let mine: Vec<u64> = seeds.iter().filter(|s| &s.0 == task).map(|s| s.1).collect();
        let values: Vec<f64> = thresholds
            .iter()
            .filter(|t| t.task.as_deref().is_none_or(|n| n == task))
            .map(|t| t.value)
            .collect();
        // Each seed's metrics.csv read once, for all of the task's thresholds.
        let found: Vec<(u64, anyhow::Result<Vec<Crossing>>)> = mine
            .iter()
            .map(|&seed| {
                (
                    seed,
                    crossings(&out.join(format!("{task}-s{seed}")), &values),
                )
            })
            .collect();
        for (i, &value) in values.iter().enumerate() {
            let mut crossed: Vec<(u64, f64, f64)> = Vec::new();
            let mut missed = Vec::new();
            for (seed, c) in &found {
                match c.as_ref().map(|c| c[i].training) {
                    Ok(Some(at)) => crossed.push((*seed, at.wall_s, at.step as f64)),
                    Ok(None) => missed.push(seed.to_string()),
                    Err(e) => missed.push(format!("{seed} ({e:#})")),
                }
            }
            let _ = writeln!(rows, "{}", row(task, value, mine.len(), &crossed, &missed));
        }
    }
    format!(
        "\n| task | return ≥ | reached | wall s: median | IQM of those reached [95% CI] | steps: \
         median | per seed (s) | not reached |\n|---|---|---|---|---|---|---|---|\n{rows}\n\
         Time to a score: when the training return (the last 100 episodes, once 100 have \
         ended) first reached the threshold, in the run's wall_s (everything of the run counted) and steps. A seed that \
         never reached it counts as ∞ in the medians (— when half or more did not).\n"
    )
}

fn row(task: &str, value: f64, n: usize, crossed: &[(u64, f64, f64)], missed: &[String]) -> String {
    let with_never = |pick: fn(&(u64, f64, f64)) -> f64| {
        let mut xs: Vec<f64> = crossed.iter().map(pick).collect();
        xs.resize(n, f64::INFINITY);
        median(&xs)
    };
    let shown = |x: f64, digits: usize| {
        if x.is_finite() {
            format!("{x:.digits$}")
        } else {
            "—".to_string()
        }
    };
    let walls: Vec<f64> = crossed.iter().map(|c| c.1).collect();
    let reached_iqm = match walls.len() {
        0 => "—".to_string(),
        1 => format!("{:.0}", walls[0]),
        _ => {
            let (lo, hi) = bootstrap_ci(&walls, iqm);
            format!("{:.0} [{lo:.0}, {hi:.0}]", iqm(&walls))
        }
    };
    let per_seed: Vec<String> = crossed
        .iter()
        .map(|c| format!("{}: {:.0}", c.0, c.1))
        .collect();
    format!(
        "| {task} | {value} | {}/{n} | {} | {reached_iqm} | {} | {} | {} |",
        crossed.len(),
        shown(with_never(|c| c.1), 0),
        shown(with_never(|c| c.2), 0),
        if per_seed.is_empty() {
            "—".into()
        } else {
            per_seed.join(", ")
        },
        if missed.is_empty() {
            "—".into()
        } else {
            missed.join(", ")
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thresholds_are_for_every_task_or_one() {
        let t = parse("1000, Ant=5000 HalfCheetah=6e3").expect("parses");
        assert_eq!(
            t[0],
            Threshold {
                task: None,
                value: 1000.0
            }
        );
        assert_eq!(t[1].task.as_deref(), Some("Ant"));
        assert_eq!(t[2].value, 6000.0);
        assert!(
            parse("Ant=lots")
                .unwrap_err()
                .to_string()
                .contains("Ant=lots")
        );
        assert!(parse(" ").is_err());
        assert!(parse("inf").is_err());
    }

    #[test]
    fn a_seed_that_never_reached_is_never_in_the_median_and_named() {
        // Three of four seeds reached it at 10, 20 and 30 s: the median with the fourth at ∞ is
        // (20 + 30) / 2 = 25.
        let crossed = [(1, 10.0, 1000.0), (2, 20.0, 2000.0), (3, 30.0, 3000.0)];
        let r = row("Hopper", 3000.0, 4, &crossed, &["4".into()]);
        assert!(r.starts_with("| Hopper | 3000 | 3/4 | 25 | 20 "), "{r}");
        assert!(r.contains("| 2500 |"), "{r}");
        assert!(r.ends_with("| 1: 10, 2: 20, 3: 30 | 4 |"), "{r}");
        // Two of four missed: the median is ∞, shown as —.
        let r = row(
            "Hopper",
            3000.0,
            4,
            &crossed[..2],
            &["3".into(), "4".into()],
        );
        assert!(r.starts_with("| Hopper | 3000 | 2/4 | — |"), "{r}");
    }

    #[test]
    fn the_first_crossing_is_read_from_metrics_csv() {
        let dir = std::env::temp_dir().join(format!("threshold-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let metrics = RunDir::new(&dir).metrics();
        std::fs::write(
            &metrics,
            "iteration,global_step,wall_s,episode_return_mean,episodes\n1,100,1.5,NaN,0\n\
             2,200,2.5,500,40\n3,300,3.5,120,100\n4,400,4.5,90,130\n5,500,5.5,130,160\n",
        )
        .expect("metrics");
        let c = crossings(&dir, &[100.0, 125.0, 200.0]).expect("reads");
        let at = |wall_s, step| Some(At { wall_s, step });
        assert_eq!(c[0].training, at(3.5, 300));
        assert_eq!(c[1].training, at(5.5, 500));
        assert_eq!(c[2].training, None);
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
