//! The binaries' `main`: parses, dispatches to `crate::commands`, and maps the
//! outcome to an exit code.

use std::process::ExitCode;

use clap::Parser;

use super::{AlignRequest, Cli, Command, DatasetCommand, SensitivityRequest};
use crate::{commands, interrupt, output, progress};

fn run(cli: Cli) -> anyhow::Result<()> {
    let json = cli.json;
    match cli.command {
        Command::Synth(a) => output::print(&commands::synth(&a.into())?, json),
        Command::Template(a) => output::print(&commands::template(&a.into())?, json),
        Command::Reconstruct(a) => output::print(&commands::reconstruct(&a.into())?, json),
        Command::Histogram(a) => output::print(&commands::histogram(&a.into())?, json),
        Command::Render(a) => output::print(&commands::render(&a.into())?, json),
        #[cfg(feature = "rl")]
        Command::Train(a) => output::print(&commands::train(&a.into())?, json),
        #[cfg(feature = "rl")]
        Command::Compare(a) => output::print(&commands::compare(&a.into())?, json),
        #[cfg(feature = "rl")]
        Command::Run(a) => output::print(&commands::run_pipeline(&a.into())?, json),
        #[cfg(not(feature = "rl"))]
        Command::Train(_) | Command::Compare(_) | Command::Run(_) => Err(super::forward::to_ppo()),
        #[cfg(not(feature = "rl"))]
        Command::Align(a) if a.needs_ppo() => Err(super::forward::to_ppo()),
        Command::Generate(a) => output::print(&commands::generate(&a.into())?, json),
        Command::Dataset(DatasetCommand::Merge(a)) => output::print(&commands::merge(&a.into())?, json),
        Command::Align(a) => match a.into() {
            AlignRequest::One(opts) => output::print(&commands::align(&opts)?, json),
            AlignRequest::Captures(opts) => output::print(&commands::align_captures(&opts)?, json),
        },
        Command::Sensitivity(a) => match a.into() {
            SensitivityRequest::One(opts) => output::print(&commands::sensitivity(&opts)?, json),
            SensitivityRequest::Captures { opts, captures, candidates } => {
                output::print(&commands::capture_sensitivity(&opts, &captures, candidates.as_deref())?, json)
            }
        },
        Command::Validate(a) => output::print(&commands::validate(&a.into())?, json),
        Command::ServeEnv(a) => commands::serve_env(&a.into()),
    }
}

/// Whether the command renders or trains: those stop cleanly on Ctrl-C and
/// SIGTERM; the others keep the signals' default action.
fn is_long(command: &Command) -> bool {
    matches!(
        command,
        Command::Render(_)
            | Command::Generate(_)
            | Command::Sensitivity(_)
            | Command::Align(_)
            | Command::Validate(_)
            | Command::Train(_)
            | Command::Compare(_)
            | Command::Run(_)
    )
}

/// `tgv-twin` and `tgv-twin-ppo` alike.
pub fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(progress::log_writer)
        .init();
    let cli = Cli::parse();
    if is_long(&cli.command) {
        interrupt::install();
    }
    let result = run(cli);
    match result {
        // A reader that went away (`| head`) is not an error.
        Err(e) if output::is_broken_pipe(&e) => ExitCode::SUCCESS,
        _ if interrupt::requested() => {
            if let Err(e) = &result {
                eprintln!("error: {}", output::error_message(e));
            }
            ExitCode::from(interrupt::EXIT_CODE)
        }
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", output::error_message(&e));
            ExitCode::FAILURE
        }
    }
}
