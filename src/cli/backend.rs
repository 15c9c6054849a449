//! Which Blender, where it runs and on what: the flags every command that renders has.

use std::path::PathBuf;

use clap::Args;
use tgv_twin::twin::{Backend, Device, WorkerLine};

#[derive(Args, Clone)]
pub struct BackendArgs {
    /// A Blender executable or a Python with the bpy module (default: TGV_BLENDER, else `blender`).
    #[arg(long)]
    pub(super) blender: Option<PathBuf>,
    /// A worker started by this command instead of a local Blender, anywhere
    /// that can run it: `[threads=N] [scripts=DIR] COMMAND…`, e.g. 'ssh -T
    /// render1 blender' (repeat for more workers; README, "Workers anywhere").
    #[arg(long = "worker", id = "worker", value_name = "LINE", value_parser = parse_line)]
    worker_lines: Vec<WorkerLine>,
    /// A file of worker lines, one per worker (`#` starts a comment).
    #[arg(long, value_name = "FILE", value_parser = parse_file)]
    workers_file: Option<WorkersFile>,
    /// Cycles' compute device: CPU, CUDA, OPTIX, HIP, ONEAPI or METAL
    /// (default: the scene's render.device, else the CPU). A device that is
    /// not there is an error, never a silent fall-back to the CPU.
    #[arg(long, value_parser = parse_device)]
    device: Option<Device>,
}

/// A workers file's lines, read and checked while the flags are parsed.
#[derive(Clone)]
struct WorkersFile(Vec<WorkerLine>);

fn parse_line(s: &str) -> Result<WorkerLine, String> {
    s.parse().map_err(|e: tgv_twin::twin::WorkerLineError| e.to_string())
}

fn parse_file(s: &str) -> Result<WorkersFile, String> {
    WorkerLine::read_file(&PathBuf::from(s)).map(WorkersFile).map_err(|e| e.to_string())
}

fn parse_device(s: &str) -> Result<Device, String> {
    s.parse()
}

impl From<BackendArgs> for Backend {
    fn from(a: BackendArgs) -> Self {
        let mut workers = a.worker_lines;
        workers.extend(a.workers_file.map(|f| f.0).unwrap_or_default());
        Backend { workers, device: a.device }
    }
}
