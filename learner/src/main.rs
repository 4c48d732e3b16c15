use clap::{Parser, Subcommand};

/// Learner process: turns rollouts into a new policy (PPO).
#[derive(Parser, Debug)]
#[command(name = "learner", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Time the PPO update alone on synthetic Hopper-shaped data against this machine's f32
    /// matrix-multiply peak; the last line is JSON.
    Bench {
        /// Repetitions of each case (the best is reported).
        #[arg(long, default_value_t = 3)]
        reps: usize,
    },
}

fn main() -> std::process::ExitCode {
    match Cli::parse().command {
        Command::Bench { reps } => {
            if reps == 0 {
                eprintln!("learner: error: --reps must be ≥ 1");
                return std::process::ExitCode::from(2);
            }
            learner::bench::run(reps);
        }
    }
    std::process::ExitCode::SUCCESS
}
