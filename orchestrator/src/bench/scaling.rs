//! `orchestrator bench scaling`: how the cost grows. For each task, network width and actor
//! count, one short `up` run synchronous (max_policy_lag = 0) and one pipelined; the table gives
//! end-to-end env-steps/s, the update's time, where the two cores' time went (physics, policy,
//! chunk publishing, update, the rest idle or overhead) and the floor: what the same run's bare
//! physics (`actor bench`, measured in this session) and update figures allow on this machine's
//! cores if nothing ever waited. Optionally a PNG of env-steps/s against actors.

use std::path::Path;
use std::process::Command;

use anyhow::{Context, anyhow, bail};
use plotters::prelude::*;
use serde_json::json;

use super::harness::{ScratchDir, run_up};
use crate::run::table::Table;

/// One configuration's figures.
#[derive(Debug, Clone)]
pub struct Point {
    pub task: String,
    pub hidden: usize,
    pub actors: u32,
    pub pipelined: bool,
    pub steps: f64,
    pub wall_s: f64,
    pub update_ms: f64,
    /// Core-seconds by what they were spent on.
    pub physics_s: f64,
    pub inference_s: f64,
    pub publish_s: f64,
    pub update_core_s: f64,
    /// The floor's wall time: (bare physics + update core-seconds) / cores.
    pub floor_s: f64,
}

impl Point {
    pub fn steps_per_s(&self) -> f64 {
        self.steps / self.wall_s
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct ScalingArgs {
    /// Config of every run (its widths are replaced by --widths).
    #[command(flatten)]
    pub config: super::harness::ConfigFile,
    /// Tasks, e.g. "Hopper HalfCheetah" or Hopper,HalfCheetah.
    #[arg(long, default_value = "Hopper HalfCheetah Humanoid")]
    pub tasks: String,
    /// Actor counts (more than the cores shows oversubscription).
    #[arg(long, default_value = "1 2 4 8")]
    pub actors: String,
    /// Hidden widths (both networks 2 layers of this width).
    #[arg(long, default_value = "64 256")]
    pub widths: String,
    /// Steps of each run.
    #[arg(long, default_value_t = 102_400)]
    pub steps: u64,
    /// Also draw env-steps/s against actors to this PNG.
    #[arg(long, value_name = "FILE")]
    pub plot: Option<std::path::PathBuf>,
}

/// Settings of a scaling run, parsed.
pub struct Scaling<'a> {
    pub config: &'a super::harness::ConfigFile,
    pub tasks: &'a [String],
    pub widths: &'a [usize],
    pub actors: &'a [u32],
    pub steps: u64,
    pub plot: Option<&'a Path>,
}

/// Bare env-steps/s of one core on `task` (`actor bench`, the task's own stepping).
fn bare_steps_per_s(task: &str) -> anyhow::Result<f64> {
    let exe = std::env::current_exe().context("this executable")?;
    let actor = exe.with_file_name("actor");
    let out = Command::new(&actor)
        .args(["bench", "--task", task, "--steps", "20000"])
        .output()
        .with_context(|| format!("running {}", actor.display()))?;
    if !out.status.success() {
        bail!(
            "actor bench --task {task} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let last = text.lines().last().unwrap_or_default();
    let v: serde_json::Value = serde_json::from_str(last).context("actor bench's JSON line")?;
    v["env_steps_per_s"]
        .as_f64()
        .ok_or_else(|| anyhow!("actor bench printed no env_steps_per_s: {last}"))
}

/// Column sums of a run's metrics.csv.
fn sums(dir: &Path, columns: &[&str]) -> anyhow::Result<Vec<f64>> {
    let table = Table::read(&protocol::run_dir::RunDir::new(dir).metrics())?;
    (columns.iter())
        .map(|c| Ok(table.numbers(c)?.iter().sum()))
        .collect()
}

pub fn run(args: &ScalingArgs) -> anyhow::Result<()> {
    let list = crate::args::list::<String>;
    let s = Scaling {
        config: &args.config,
        tasks: &list(&args.tasks, "--tasks")?,
        widths: &crate::args::list(&args.widths, "--widths")?,
        actors: &crate::args::list(&args.actors, "--actors")?,
        steps: args.steps,
        plot: args.plot.as_deref(),
    };
    measure_all(&s)
}

fn measure_all(s: &Scaling) -> anyhow::Result<()> {
    if s.tasks.is_empty() || s.widths.is_empty() || s.actors.is_empty() {
        bail!("bench scaling needs at least one task, width and actor count");
    }
    if let Some(&a) = s.actors.iter().find(|&&a| a == 0) {
        bail!("--actors: {a} actors; each run needs at least 1");
    }
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get()) as f64;
    let scratch = ScratchDir::new("ppo-scaling")?;
    let tmp = scratch.0.clone();
    let mut points = Vec::new();
    for task in s.tasks {
        let bare = bare_steps_per_s(task)?;
        for &hidden in s.widths {
            for &actors in s.actors {
                for pipelined in [false, true] {
                    let mut p = measure(s, &tmp, task, hidden, actors, pipelined, bare, cores)?;
                    if pipelined {
                        // The floor takes the update alone on the cores, as the synchronous run
                        // measured it (pipelined, physics competes with it).
                        p.floor_s = points.last().map_or(p.floor_s, |sync: &Point| sync.floor_s);
                    }
                    eprintln!(
                        "{task} 2x{hidden} actors {actors}{}: {:.0} env-steps/s",
                        if pipelined { " pipelined" } else { "" },
                        p.steps_per_s()
                    );
                    points.push(p);
                }
            }
        }
    }
    drop(scratch);
    print!("{}", table(&points, cores));
    if let Some(path) = s.plot {
        draw(&points, path)?;
        println!("wrote {}", path.display());
    }
    let rows: Vec<serde_json::Value> = points
        .iter()
        .map(|p| {
            json!({"task": p.task, "hidden": p.hidden, "actors": p.actors,
                   "pipelined": p.pipelined, "steps_per_s": p.steps_per_s(), "wall_s": p.wall_s,
                   "update_ms": p.update_ms, "physics_core_s": p.physics_s,
                   "inference_core_s": p.inference_s, "publish_core_s": p.publish_s,
                   "update_core_s": p.update_core_s, "floor_s": p.floor_s})
        })
        .collect();
    println!("{}", json!({ "cores": cores, "scaling": rows }));
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn measure(
    s: &Scaling,
    tmp: &Path,
    task: &str,
    hidden: usize,
    actors: u32,
    pipelined: bool,
    bare: f64,
    cores: f64,
) -> anyhow::Result<Point> {
    let dir = tmp.join(format!("{task}-{hidden}-{actors}-{pipelined}"));
    let mut args: Vec<String> = s.config.up_args();
    args.extend(
        [
            "--task",
            task,
            "--actors",
            &actors.to_string(),
            "--total-steps",
            &s.steps.to_string(),
            "--name",
            &format!(
                "scaling-{}-{task}-{hidden}-{actors}-{pipelined}",
                std::process::id()
            ),
        ]
        .iter()
        .map(|a| a.to_string()),
    );
    let widths = format!("[{hidden}, {hidden}]");
    for set in [
        format!("policy_hidden={widths}"),
        format!("value_hidden={widths}"),
        format!("max_policy_lag={}", u8::from(pipelined)),
        format!("pipelined={pipelined}"),
    ] {
        args.extend(["--set".to_string(), set]);
    }
    let summary = run_up(&args, &dir)?;
    let steps = summary["total_steps"].as_f64().unwrap_or(0.0);
    let iterations = summary["iterations"].as_f64().unwrap_or(0.0).max(1.0);
    let wall_s = summary["wall_s"].as_f64().unwrap_or(f64::NAN);
    let cols = [
        "update_s",
        "actor_physics_s",
        "actor_inference_s",
        "actor_publish_s",
    ];
    let [update, physics, inference, publish] = sums(&dir, &cols)?[..] else {
        bail!("metrics columns");
    };
    // The update runs the two networks on two threads (one with grad_clip = "joint").
    let threads = 2.0f64.min(cores);
    let update_core_s = update * threads;
    Ok(Point {
        task: task.to_string(),
        hidden,
        actors,
        pipelined,
        steps,
        wall_s,
        update_ms: update / iterations * 1e3,
        physics_s: physics,
        inference_s: inference,
        publish_s: publish,
        update_core_s,
        floor_s: (steps / bare + inference + update_core_s) / cores,
    })
}

/// The Markdown table: one row per configuration, core time as shares of cores × wall.
pub fn table(points: &[Point], cores: f64) -> String {
    let mut out = String::from(
        "| task | net | actors | mode | env-steps/s | update ms | physics | policy | publish | update | idle/other | floor s | wall s | wall / floor |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for p in points {
        let total = cores * p.wall_s;
        let pct = |x: f64| format!("{:.0}%", 100.0 * x / total);
        let busy = p.physics_s + p.inference_s + p.publish_s + p.update_core_s;
        out += &format!(
            "| {} | 2×{} | {} | {} | {:.0} | {:.1} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.2} |\n",
            p.task,
            p.hidden,
            p.actors,
            if p.pipelined { "pipelined" } else { "sync" },
            p.steps_per_s(),
            p.update_ms,
            pct(p.physics_s),
            pct(p.inference_s),
            pct(p.publish_s),
            pct(p.update_core_s),
            pct((total - busy).max(0.0)),
            p.floor_s,
            p.wall_s,
            p.wall_s / p.floor_s,
        );
    }
    out + "\nShares are of cores × wall time. physics, policy and publish: the actors' own \
           measurements (with more actors than cores they include time spent descheduled); \
           update: the learner's update time × 2 threads. floor: (steps / bare env-steps/s of \
           one core + policy + update core-seconds of the synchronous run, where the update has \
           the cores to itself) / cores.\n"
}

fn draw(points: &[Point], out: &Path) -> anyhow::Result<()> {
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e}", out.display());
    crate::report::plot::load_font(None)?;
    let root = BitMapBackend::new(out, (860, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(e)?;
    let max_actors = points.iter().map(|p| p.actors).max().unwrap_or(1) as f64;
    let top = points.iter().map(Point::steps_per_s).fold(0.0, f64::max) * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption("end-to-end env-steps/s", ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(0.5f64..max_actors + 0.5, 0f64..top.max(1.0))
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("actor processes")
        .y_desc("env-steps/s")
        .x_labels(max_actors as usize)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.0}"))
        .light_line_style(RGBColor(242, 242, 242))
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(e)?;
    let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for p in points {
        let label = format!(
            "{} 2×{} {}",
            p.task,
            p.hidden,
            if p.pipelined { "pipelined" } else { "sync" }
        );
        let xy = (p.actors as f64, p.steps_per_s());
        match series.iter_mut().find(|(l, _)| *l == label) {
            Some((_, v)) => v.push(xy),
            None => series.push((label, vec![xy])),
        }
    }
    for (i, (label, xy)) in series.iter().enumerate() {
        let color = crate::report::plot::COLORS[i % crate::report::plot::COLORS.len()];
        chart
            .draw_series(LineSeries::new(xy.iter().copied(), color.stroke_width(2)))
            .map_err(e)?
            .label(label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
        chart
            .draw_series(xy.iter().map(|&p| Circle::new(p, 3, color.filled())))
            .map_err(e)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK.mix(0.4))
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_shares_the_cores_time_and_compares_with_the_floor() {
        let p = Point {
            task: "Hopper".into(),
            hidden: 64,
            actors: 2,
            pipelined: false,
            steps: 1000.0,
            wall_s: 10.0,
            update_ms: 25.0,
            physics_s: 8.0,
            inference_s: 1.0,
            publish_s: 1.0,
            update_core_s: 4.0,
            floor_s: 5.0,
        };
        let table = table(&[p], 2.0);
        let row = table.lines().nth(2).expect("a row");
        // 20 core-seconds: 40% physics, 5% policy, 5% publish, 20% update, 30% the rest.
        assert_eq!(
            row,
            "| Hopper | 2×64 | 2 | sync | 100 | 25.0 | 40% | 5% | 5% | 20% | 30% | 5.0 | 10.0 | 2.00 |"
        );
    }
}
