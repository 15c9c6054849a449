//! `tgv-twin-ppo`: the command line of `tgv_twin::cli` built with the `rl`
//! feature (PPO on libtorch). `tgv-twin` runs it for `train`, `compare`,
//! `run` and `align --method ppo|policy`; every other command works here too.

#[global_allocator]
static ALLOCATOR: tgv_twin::alloc::HugePages = tgv_twin::alloc::HugePages;

fn main() -> std::process::ExitCode {
    tgv_twin::alloc::keep_freed_memory();
    tgv_twin::cli::main()
}
