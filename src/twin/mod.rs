//! The digital twin: scene files and the action schema, the Blender worker
//! protocol and client, a pool of workers, the camera's noise, and image
//! histograms. Blender runs as separate processes; this side owns everything
//! but the rendering.

pub mod histogram;
pub mod pool;
pub mod scene;
pub mod sensor;
pub mod worker;

use std::path::{Path, PathBuf};

pub use histogram::{load_rgb, Histogram, ImageError};
pub use pool::{PoolOptions, WorkerPool};
pub use scene::{Physical, SceneError, SceneSpec};
pub use worker::{RenderJob, Rendered, Worker, WorkerCommand, WorkerError};

/// `blender_scripts/worker.py`, found next to the binary's source tree, under
/// an installed share folder, or where `TGV_BLENDER_SCRIPTS` points.
pub fn worker_script() -> PathBuf {
    if let Ok(dir) = std::env::var("TGV_BLENDER_SCRIPTS") {
        return Path::new(&dir).join("worker.py");
    }
    let candidates = [
        Path::new(env!("CARGO_MANIFEST_DIR")).join("blender_scripts/worker.py"),
        PathBuf::from("/opt/tgv-twin/blender_scripts/worker.py"),
    ];
    candidates.iter().find(|p| p.is_file()).cloned().unwrap_or_else(|| candidates[0].clone())
}

/// The Blender to use: `--blender` if given, else `TGV_BLENDER`, else
/// `blender` on PATH.
pub fn resolve_blender(flag: Option<&Path>) -> PathBuf {
    flag.map(Path::to_path_buf)
        .or_else(|| std::env::var_os("TGV_BLENDER").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("blender"))
}
