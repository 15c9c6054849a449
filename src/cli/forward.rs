//! `tgv-twin` is built without libtorch, so that measuring a via does not
//! wait for it to load (a third of a second). The commands that train PPO
//! (`train`, `compare`, `run`, `align --method ppo|policy`) run in
//! `tgv-twin-ppo` instead, the same command line built with the `rl`
//! feature, found beside this binary. It replaces this process (exec) with
//! the same arguments, so it owns the terminal, the signals and the exit
//! status, and parses the arguments itself (and prints their `--help`).

use std::ffi::OsString;
use std::path::PathBuf;

use anyhow::{anyhow, Context};
use clap::Args;

/// The PPO build's binary name; it is looked for beside `tgv-twin`.
pub const PPO_BINARY: &str = "tgv-twin-ppo";

/// A PPO command's arguments, left unparsed for `tgv-twin-ppo`.
#[derive(Args)]
#[command(disable_help_flag = true)]
pub struct Forwarded {
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    args: Vec<OsString>,
}

/// Runs this process's arguments in `tgv-twin-ppo`; returns only on failure.
pub fn to_ppo() -> anyhow::Error {
    match ppo_binary() {
        Ok(ppo) => exec(ppo),
        Err(e) => e,
    }
}

fn ppo_binary() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("finding this binary's folder")?;
    let ppo = exe.with_file_name(PPO_BINARY);
    if ppo.is_file() {
        Ok(ppo)
    } else {
        Err(anyhow!(
            "this command trains PPO on libtorch, which runs in {PPO_BINARY}, and there is none beside \
             this binary ({}): build both with scripts/build (or cargo build --release --features rl --bin \
             {PPO_BINARY}), and install them side by side",
            ppo.display()
        ))
    }
}

#[cfg(unix)]
fn exec(ppo: PathBuf) -> anyhow::Error {
    use std::os::unix::process::CommandExt;
    let mut args = std::env::args_os();
    // The user's own name for the command, so that its messages say `tgv-twin`.
    let name = args.next().unwrap_or_else(|| OsString::from("tgv-twin"));
    let error = std::process::Command::new(&ppo).arg0(name).args(args).exec();
    anyhow!(error).context(format!("starting {}", ppo.display()))
}

#[cfg(not(unix))]
fn exec(ppo: PathBuf) -> anyhow::Error {
    match std::process::Command::new(&ppo).args(std::env::args_os().skip(1)).status() {
        Ok(status) => std::process::exit(status.code().unwrap_or(1)),
        Err(error) => anyhow!(error).context(format!("starting {}", ppo.display())),
    }
}
