//! `orchestrator plot`: learning curves as the report draws them — one panel per task,
//! episode_return_mean against global_step (or the wall clock, `--x wall`), the mean over seeds
//! with a band per config: the 95% bootstrap confidence interval of the mean (default) or ± one
//! standard deviation.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, anyhow, bail};
use plotters::prelude::*;
use protocol::config::PpoConfig;
use protocol::run_dir::RunDir;

use crate::report::stats;
use crate::run::table::Table;

#[derive(Debug, Clone, clap::Args)]
pub struct PlotArgs {
    /// Run directories (each with config.toml and metrics.csv). Runs are grouped into panels by
    /// task and into curves by the name of their parent directory (runs/suite/default/Hopper-s1
    /// is config "default"), or by LABEL when given as LABEL=DIR.
    #[arg(required = true, value_name = "DIR")]
    pub runs: Vec<String>,
    /// The PNG file to write.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// The metrics.csv column on the y axis.
    #[arg(long, default_value = "episode_return_mean")]
    pub metric: String,
    /// A TrueType font for the labels [default: $PPO_FONT, else DejaVu Sans from the system].
    #[arg(long, value_name = "FILE")]
    pub font: Option<PathBuf>,
    /// The band around each mean curve: `ci` = 95% bootstrap confidence interval of the mean over
    /// seeds, `std` = ± one sample standard deviation.
    #[arg(long, value_enum, default_value_t = Band::Ci)]
    pub band: Band,
    /// The x axis: `steps` (metrics.csv's global_step) or `wall` (its wall_s: seconds since the
    /// run began, everything of the run counted); each seed is interpolated onto one grid of it.
    #[arg(long, value_enum, default_value_t = XAxis::Steps)]
    pub x: XAxis,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum XAxis {
    Steps,
    Wall,
}

impl XAxis {
    /// The metrics.csv column it reads.
    pub fn column(self) -> &'static str {
        match self {
            XAxis::Steps => "global_step",
            XAxis::Wall => "wall_s",
        }
    }

    fn label(self, x: f64) -> String {
        match self {
            XAxis::Steps if x >= 1e6 => format!("{:.1}M", x / 1e6),
            XAxis::Steps => format!("{:.0}k", x / 1e3),
            XAxis::Wall if x >= 600.0 => format!("{:.0} min", x / 60.0),
            XAxis::Wall => format!("{x:.0} s"),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Band {
    Ci,
    Std,
}

/// One run's curve: (global_step, value) with NaN rows (before the first episode) left out.
#[derive(Debug, Clone)]
pub struct Curve {
    pub task: String,
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// (step, mean, band low, band high) over curves at `n` evenly spaced steps up to the shortest
/// run's end, each curve linearly interpolated (and held flat before its first point).
pub fn mean_band(curves: &[&Curve], n: usize, band: Band) -> Vec<(f64, f64, f64, f64)> {
    let end = curves
        .iter()
        .filter_map(|c| c.points.last().map(|p| p.0))
        .fold(f64::INFINITY, f64::min);
    if !end.is_finite() || n < 2 {
        return Vec::new();
    }
    (0..n)
        .map(|i| {
            let x = end * i as f64 / (n - 1) as f64;
            let ys: Vec<f64> = curves.iter().map(|c| interpolate(&c.points, x)).collect();
            let m = stats::mean(&ys);
            let (lo, hi) = match band {
                Band::Ci => stats::bootstrap_ci(&ys, stats::mean),
                // One seed has no spread: its band is the line.
                Band::Std => {
                    let s = if ys.len() > 1 { stats::std(&ys) } else { 0.0 };
                    (m - s, m + s)
                }
            };
            (x, m, lo, hi)
        })
        .collect()
}

fn interpolate(points: &[(f64, f64)], x: f64) -> f64 {
    match points.iter().position(|p| p.0 >= x) {
        None => points.last().map_or(f64::NAN, |p| p.1),
        Some(0) => points[0].1,
        Some(i) => {
            let ((x0, y0), (x1, y1)) = (points[i - 1], points[i]);
            y0 + (y1 - y0) * (x - x0) / (x1 - x0)
        }
    }
}

/// Reads a run dir's task (from config.toml) and its curve of `metric` against `x`.
pub fn read_curve(dir: &Path, label: String, metric: &str, x: XAxis) -> anyhow::Result<Curve> {
    let config = PpoConfig::load(Some(&RunDir::new(dir).config()), &[])
        .with_context(|| format!("{} is not a run directory", dir.display()))?;
    let task = actor::task::find_task_in(&config.task, Some(dir))?
        .name
        .to_string();
    let points = read_points(&RunDir::new(dir).metrics(), x.column(), metric)?;
    Ok(Curve {
        task,
        label,
        points,
    })
}

/// The (x, y) rows of two columns of a CSV file with a header (metrics.csv, eval_curve.csv),
/// rows whose y is not finite left out.
pub fn read_points(path: &Path, x_column: &str, y_column: &str) -> anyhow::Result<Vec<(f64, f64)>> {
    let points = Table::read(path)?.points(x_column, y_column)?;
    if points.is_empty() {
        bail!("{} has no finite {y_column} yet", path.display());
    }
    Ok(points)
}

pub(crate) fn load_font(explicit: Option<&Path>) -> anyhow::Result<()> {
    let candidates: Vec<PathBuf> = match explicit {
        Some(p) => vec![p.to_path_buf()],
        None => std::env::var_os("PPO_FONT")
            .map(PathBuf::from)
            .into_iter()
            .chain(
                [
                    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
                    "/usr/share/fonts/TTF/DejaVuSans.ttf",
                    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
                    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
                ]
                .map(PathBuf::from),
            )
            .collect(),
    };
    let Some(path) = candidates.iter().find(|p| p.is_file()) else {
        bail!(
            "no font for the labels (looked at {}); install fonts-dejavu-core or pass --font FILE.ttf",
            candidates
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    };
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    plotters::style::register_font("sans-serif", FontStyle::Normal, Box::leak(bytes.into()))
        .map_err(|_| anyhow!("{} is not a TrueType font", path.display()))
}

/// Config colours, in the order configs first appear.
pub(crate) const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

pub fn run(args: &PlotArgs) -> anyhow::Result<()> {
    let mut curves = Vec::new();
    for spec in &args.runs {
        let (label, dir) = match spec.split_once('=') {
            Some((label, dir)) => (label.to_string(), PathBuf::from(dir)),
            None => {
                let dir = PathBuf::from(spec);
                let label = dir
                    .canonicalize()
                    .ok()
                    .and_then(|d| d.parent().and_then(|p| p.file_name()).map(|n| n.to_owned()))
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "runs".to_string());
                (label, dir)
            }
        };
        curves.push(read_curve(&dir, label, &args.metric, args.x)?);
    }
    load_font(args.font.as_deref())?;
    draw(&curves, &args.metric, args.band, args.x, &args.out)?;
    println!(
        "wrote {} ({} runs, {} tasks)",
        args.out.display(),
        curves.len(),
        curves
            .iter()
            .map(|c| &c.task)
            .collect::<std::collections::BTreeSet<_>>()
            .len()
    );
    Ok(())
}

/// One config's curve in a panel: its colour index, label, seed count and mean band.
type Series<'a> = (usize, &'a str, usize, Vec<(f64, f64, f64, f64)>);

fn draw(curves: &[Curve], metric: &str, band: Band, x: XAxis, out: &Path) -> anyhow::Result<()> {
    let mut labels: Vec<&str> = Vec::new();
    for c in curves {
        if !labels.contains(&c.label.as_str()) {
            labels.push(&c.label);
        }
    }
    let mut tasks: BTreeMap<&str, Vec<&Curve>> = BTreeMap::new();
    for c in curves {
        tasks.entry(&c.task).or_default().push(c);
    }
    let cols = tasks.len().min(4);
    let rows = tasks.len().div_ceil(cols);
    let (width, height) = (430 * cols as u32, 340 * rows as u32);
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e}", out.display());
    let root = BitMapBackend::new(out, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(e)?;
    let panels = root.split_evenly((rows, cols));
    for (panel, (task, runs)) in panels.iter().zip(&tasks) {
        let mut series = Vec::new();
        for (i, label) in labels.iter().enumerate() {
            let group: Vec<&Curve> = runs.iter().copied().filter(|c| c.label == *label).collect();
            if !group.is_empty() {
                series.push((i, *label, group.len(), mean_band(&group, 200, band)));
            }
        }
        draw_panel(panel, task, &series, metric, x)
            .with_context(|| format!("drawing {}", out.display()))?;
    }
    root.present().map_err(e)?;
    Ok(())
}

/// One task's panel: each config's mean curve over its band, and a legend.
fn draw_panel(
    panel: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    task: &str,
    series: &[Series],
    metric: &str,
    x_axis: XAxis,
) -> anyhow::Result<()> {
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("{e}");
    let points = series.iter().flat_map(|s| s.3.iter());
    let (mut lo, mut hi, mut xmax) = (f64::INFINITY, f64::NEG_INFINITY, 0f64);
    for &(x, _, low, high) in points {
        lo = lo.min(low);
        hi = hi.max(high);
        xmax = xmax.max(x);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    let mut chart = ChartBuilder::on(panel)
        .caption(task, ("sans-serif", 20))
        .margin(8)
        // Room for the last x label, centred on the right edge ("10 min").
        .margin_right(24)
        .x_label_area_size(38)
        .y_label_area_size(58)
        .build_cartesian_2d(0f64..xmax.max(1.0), (lo - pad)..(hi + pad))
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc(x_axis.column())
        .y_desc(metric)
        .x_labels(5)
        .x_label_formatter(&|x| x_axis.label(*x))
        // Whole numbers unless the range is too narrow for them to tell the ticks apart.
        .y_label_formatter(&|y| format!("{y:.*}", usize::from(hi - lo < 10.0)))
        .label_style(("sans-serif", 13))
        .light_line_style(RGBColor(242, 242, 242))
        .draw()
        .map_err(e)?;
    for (i, label, seeds, stats) in series {
        let color = COLORS[i % COLORS.len()];
        let band: Vec<(f64, f64)> = stats
            .iter()
            .map(|p| (p.0, p.3))
            .chain(stats.iter().rev().map(|p| (p.0, p.2)))
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled())))
            .map_err(e)?;
        chart
            .draw_series(LineSeries::new(
                stats.iter().map(|p| (p.0, p.1)),
                color.stroke_width(2),
            ))
            .map_err(e)?
            .label(format!("{label} ({seeds} seeds)"))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK.mix(0.4))
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(points: &[(f64, f64)]) -> Curve {
        Curve {
            task: "Hopper".into(),
            label: "x".into(),
            points: points.to_vec(),
        }
    }

    #[test]
    fn the_bands_interpolate_each_seed_onto_one_grid() {
        let a = curve(&[(0.0, 0.0), (10.0, 10.0)]);
        let b = curve(&[(5.0, 30.0), (20.0, 30.0)]);
        let stats = mean_band(&[&a, &b], 3, Band::Std);
        // The grid ends at the shorter run (10); b is flat at 30. Sample std of two values
        // d apart: d / √2.
        assert_eq!(stats.len(), 3);
        let expected = [(0.0, 15.0, 30.0), (5.0, 17.5, 25.0), (10.0, 20.0, 20.0)];
        for (&(x, m, lo, hi), (ex, em, d)) in stats.iter().zip(expected) {
            let s = d / 2f64.sqrt();
            assert_eq!((x, m), (ex, em));
            assert!((lo - (m - s)).abs() < 1e-9 && (hi - (m + s)).abs() < 1e-9);
        }
        // The bootstrap interval of two seeds lies between them.
        let ci = mean_band(&[&a, &b], 3, Band::Ci);
        assert!(
            ci.iter()
                .all(|&(_, m, lo, hi)| lo >= m - 15.0 && hi <= m + 15.0 && lo < hi)
        );
    }
}
