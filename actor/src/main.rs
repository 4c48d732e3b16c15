use clap::Parser;

fn main() -> std::process::ExitCode {
    actor::cli::main_with(actor::cli::Cli::parse())
}
