use clap::Parser;

/// Learner process: gathers trajectory chunks, computes advantages and runs the PPO epochs.
#[derive(Parser, Debug)]
#[command(name = "learner", version)]
struct Cli {}

fn main() -> std::process::ExitCode {
    let _ = Cli::parse();
    eprintln!("learner: the PPO learner is not built yet (see the PPO-core issue); nothing to run");
    std::process::ExitCode::from(2)
}
