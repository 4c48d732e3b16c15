use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Learner process: gathers trajectory chunks, computes advantages, runs the PPO epochs and
/// publishes weights. Started by `orchestrator up`, which passes --run.
#[derive(Parser, Debug)]
#[command(name = "learner", version = protocol::long_version(env!("PPO_COMMIT")), args_conflicts_with_subcommands = true)]
struct Cli {
    /// The run to join (its orchestrator must be running).
    #[arg(long)]
    run: Option<String>,
    /// Start from the run directory's checkpoint.
    #[arg(long)]
    resume: bool,
    /// The run token [default: $PPO_RUN_TOKEN, which `orchestrator up` sets].
    #[arg(long, value_name = "FILE")]
    token_file: Option<std::path::PathBuf>,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Time the PPO update alone on synthetic Hopper-shaped data against this machine's f32
    /// matrix-multiply peak: one thread, the policy/value split, data-parallel on 1 up to this
    /// host's cores (at most 16), one core's minibatch step at 64/32/16/8 columns and a crew
    /// meeting's cost; the last line is JSON.
    Bench {
        /// Repetitions of each case (the best is reported).
        #[arg(long, default_value_t = 3)]
        reps: usize,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match (cli.command, cli.run) {
        (Some(Command::Bench { reps }), _) => {
            if reps == 0 {
                stdio::print_stderr("learner: error: --reps must be ≥ 1");
                return ExitCode::from(2);
            }
            learner::bench::run(reps);
            ExitCode::SUCCESS
        }
        (None, Some(run)) => {
            transport::stop::install();
            stdio::init_logging();
            match learner::process::run(&run, cli.resume, cli.token_file.as_deref()) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    // The last line of its log: the orchestrator quotes it when it stops.
                    stdio::print_stderr(&format!("learner: error: {e:#}"));
                    let cause: &(dyn std::error::Error + 'static) = e.as_ref();
                    if protocol::exit::is_incurable(cause) {
                        ExitCode::from(protocol::exit::INCURABLE)
                    } else {
                        ExitCode::from(1)
                    }
                }
            }
        }
        (None, None) => {
            stdio::print_stderr(
                "learner: error: pass --run ID (started by `orchestrator up`), or `learner bench`",
            );
            ExitCode::from(2)
        }
    }
}
