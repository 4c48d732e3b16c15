use clap::Parser;

fn main() -> std::process::ExitCode {
    orchestrator::cli::main_with(orchestrator::cli::Cli::parse())
}
