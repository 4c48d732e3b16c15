//! The orchestrator's command line: parsing ([`Cli`]) and dispatch to the command modules, with
//! each failure's exit code ([`crate::exit`]). Resolving `up`'s arguments is [`up`]'s; what each
//! command does is its module's.

pub mod attach;
pub mod up;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::exit::{Failure, error, usage};

#[derive(Parser, Debug)]
#[command(
    name = "orchestrator",
    version = protocol::long_version(env!("PPO_COMMIT")),
    about = "Runs PPO training on the Gymnasium-v5 MuJoCo tasks"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Start a training run: a learner and N actor processes (or --serial: one process).
    Up(up::UpArgs),
    /// Add actors to a live run; the run's orchestrator spawns and supervises them.
    Attach(attach::AttachArgs),
    /// Run K actors on this host for a run whose learner is on another (`up --listen` there):
    /// supervises them here and bridges them to it over Zenoh. Ctrl-C removes them cleanly.
    Join(crate::remote::join::JoinArgs),
    /// Make a run's credentials before it starts (the run id, token and mutual-TLS
    /// certificates), for `up --listen … --credentials DIR` and every `join --credentials`.
    Credentials(crate::remote::CredentialsArgs),
    /// Exit 0 when FILE exists, 1 when not: `join --ready-file FILE` keeps it while the host is
    /// in the run, so an image without a shell has a readiness check (Kubernetes exec probe).
    Ready {
        #[arg(value_name = "FILE")]
        file: std::path::PathBuf,
    },
    /// Run episodes with a trained policy (its mean action unless --stochastic); the last line
    /// is JSON with return_mean, return_std, length_mean, episodes.
    Eval(crate::replay::eval::EvalArgs),
    /// Write a trained policy as ONNX, observation normalization inside: input `obs` (raw
    /// observations), output `action` (the mean); the last line is JSON.
    Export(crate::replay::export::ExportArgs),
    /// Render a trained policy's deterministic episodes headless (MuJoCo's renderer, EGL) to an
    /// MP4 or animated GIF, with the task's Gymnasium camera at its frame rate; the last line is
    /// JSON with the frame counts and returns.
    Render(crate::replay::render::RenderArgs),
    /// Draw learning curves of runs (one panel per task, the mean over seeds per config with a 95%
    /// bootstrap CI or ± std band) to PNG.
    Plot(crate::report::plot::PlotArgs),
    /// Tabulate a suite directory (scripts/suite.sh): per-seed CSV, and per task the mean,
    /// median, IQM and 95% bootstrap CIs over seeds, with every seed that did not complete named.
    Results(crate::report::results::ResultsArgs),
    /// Remove shared-memory resources that dead processes left behind (any run).
    Clean,
    /// Measure: the runtime against the serial runner (default), the chunk topic, scaling with
    /// tasks, widths and actors, or a second host; the last line is JSON.
    Bench(crate::bench::BenchArgs),
}

pub fn main_with(cli: Cli) -> ExitCode {
    transport::stop::install();
    stdio::init_logging();
    // SAFETY: first thing in main; no thread and no model exist yet.
    unsafe { actor::task::route_mujoco_log() };
    match dispatch(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(f) => {
            stdio::print_stderr(&format!("orchestrator: error: {:#}", f.error));
            ExitCode::from(f.code)
        }
    }
}

fn dispatch(command: Command) -> Result<(), Failure> {
    use crate::replay::{eval, render};
    match command {
        Command::Up(args) if args.dry_run => up::dry_run(&args),
        Command::Up(args) if args.serial => up::serial(&args),
        Command::Up(args) => up::launch(up::resolve(&args)?),
        Command::Attach(args) => attach::attach(&args),
        Command::Join(args) => crate::remote::join::run(&args),
        Command::Credentials(args) => crate::remote::make_credentials(&args),
        Command::Ready { file } => match file.exists() {
            true => Ok(()),
            false => Err(error(anyhow::anyhow!("{} is not there", file.display()))),
        },
        Command::Eval(args) if args.curve => eval::run_curve(&args)
            .map(|(path, n)| {
                let json = serde_json::json!({ "curve": path, "policies": n });
                stdio::print_stdout(&format!("{json}\n"));
            })
            .map_err(usage),
        Command::Eval(args) => eval::run(&args).map(|r| eval::print(&r)).map_err(usage),
        Command::Export(args) => crate::replay::export::run(&args)
            .map(|j| stdio::print_stdout(&format!("{j}\n")))
            .map_err(usage),
        Command::Render(args) => {
            let runner = render::prepare(&args).map_err(usage)?;
            let result = render::run(&args, runner).map_err(error)?;
            render::print(&result);
            Ok(())
        }
        Command::Plot(args) => crate::report::plot::run(&args).map_err(usage),
        Command::Results(args) => crate::report::results::run(&args).map_err(usage),
        Command::Clean => attach::clean(),
        Command::Bench(args) => crate::bench::run(&args).map_err(error),
    }
}
