//! `tgv-twin-ppo`: the command line of `tgv_twin::cli` built with the `rl`
//! feature (PPO on libtorch). `tgv-twin` runs it for `train`, `compare`,
//! `run` and `align --method ppo|policy`; every other command works here too.

fn main() -> std::process::ExitCode {
    tgv_twin::cli::main()
}
