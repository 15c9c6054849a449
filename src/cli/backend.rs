//! The flags every command that renders shares: which Blender, where it runs
//! and on what ([`BackendArgs`]), and the scene and via it renders ([`SceneArgs`]).

use std::path::PathBuf;
use std::time::Duration;

use crate::twin::{Backend, Device, Timeouts, WorkerLine};
use clap::Args;

#[derive(Args, Clone)]
pub struct BackendArgs {
    /// A Blender executable or a Python with the bpy module (default: TGV_BLENDER, else `blender`).
    #[arg(long)]
    pub(super) blender: Option<PathBuf>,
    /// A worker's command line instead of a local Blender, e.g. 'ssh -T render1 blender' (repeatable).
    #[arg(long = "worker", id = "worker", value_name = "LINE", value_parser = parse_line)]
    worker_lines: Vec<WorkerLine>,
    /// A file of worker lines, one per worker (`#` starts a comment).
    #[arg(long, value_name = "FILE", value_parser = parse_file)]
    workers_file: Option<WorkersFile>,
    /// Cycles' device: CPU, CUDA, OPTIX, HIP, ONEAPI or METAL (default: the scene's, else CPU).
    #[arg(long, value_parser = parse_device)]
    device: Option<Device>,
    /// Seconds a worker may take to start or to render before it is restarted.
    #[arg(long, default_value_t = Timeouts::RENDER.as_secs())]
    render_timeout: u64,
}

impl BackendArgs {
    pub(super) fn timeouts(&self) -> Timeouts {
        Timeouts::both(Duration::from_secs(self.render_timeout))
    }
}

/// The scene and the via mesh, each with a shipped default.
#[derive(Args, Clone)]
pub struct SceneArgs {
    /// Scene file (default: the shipped scenes/tgv_array_8x6.json).
    #[arg(long)]
    pub(super) scene: Option<PathBuf>,
    /// Via mesh, e.g. reconstruct's model2.obj (default: the paper's via, written to the output folder).
    #[arg(long)]
    pub(super) mesh: Option<PathBuf>,
}

/// A workers file's lines, read and checked while the flags are parsed.
#[derive(Clone)]
struct WorkersFile(Vec<WorkerLine>);

fn parse_line(s: &str) -> Result<WorkerLine, String> {
    s.parse().map_err(|e: crate::twin::WorkerLineError| e.to_string())
}

fn parse_file(s: &str) -> Result<WorkersFile, String> {
    WorkerLine::read_file(&PathBuf::from(s)).map(WorkersFile).map_err(|e| e.to_string())
}

fn parse_device(s: &str) -> Result<Device, String> {
    s.parse()
}

impl From<&BackendArgs> for Backend {
    fn from(a: &BackendArgs) -> Self {
        let mut workers = a.worker_lines.clone();
        workers.extend(a.workers_file.iter().flat_map(|f| f.0.iter().cloned()));
        Backend { workers, device: a.device }
    }
}
