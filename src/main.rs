//! `tgv-twin`: the command line of `tgv_twin::cli`, built without libtorch
//! (it hands the PPO commands to `tgv-twin-ppo`).

#[global_allocator]
static ALLOCATOR: tgv_twin::alloc::HugePages = tgv_twin::alloc::HugePages;

fn main() -> std::process::ExitCode {
    tgv_twin::cli::main()
}
