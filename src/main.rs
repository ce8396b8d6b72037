use std::io::IsTerminal;
use std::process::ExitCode;

use clap::Parser;
use tracing_subscriber::EnvFilter;

fn main() -> ExitCode {
    let cli = magbridge::cli::Cli::parse();
    // evaluate replays many logs at once: their per-outage warnings would drown the table.
    let quiet = matches!(cli.command, magbridge::cli::Command::Evaluate { .. });
    let default = match cli.verbose {
        0 if quiet => "error",
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    match magbridge::cli::run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("magbridge: {e:#}");
            ExitCode::from(2)
        }
    }
}
