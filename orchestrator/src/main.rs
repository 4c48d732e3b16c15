use clap::Parser;

/// Spawns and supervises the actor and learner processes of a training run.
#[derive(Parser, Debug)]
#[command(name = "orchestrator", version)]
struct Cli {}

fn main() -> std::process::ExitCode {
    let _ = Cli::parse();
    eprintln!(
        "orchestrator: training runs are not built yet (PPO core and runtime issues); \
         `actor step` and `actor bench` work today"
    );
    std::process::ExitCode::from(2)
}
