//! The digital twin: scene files and the action schema, the Blender worker
//! protocol and client, a pool of workers, the camera's noise, and image
//! histograms. Blender runs as separate processes; this side owns everything
//! but the rendering. What a render is compared by is alignment's.

pub mod backend;
pub mod cache;
pub mod histogram;
pub mod layout;
pub mod noise;
pub mod pool;
mod renderer;
pub mod scene;
pub mod sensor;
pub mod worker;

use std::path::{Path, PathBuf};

pub use backend::{Backend, WorkerLine, WorkerLineError};
pub use cache::RenderCache;
pub use histogram::{load_rgb, Histogram, ImageError};
pub use layout::{Cut, CutShape, Layout, Particle, ViaSite};
pub use pool::{PoolOptions, WorkerPool};
pub use renderer::{unless_stopped, Observed, Renderer, RendererOptions, Timeouts, TwinError};
pub use scene::{Device, ParamError, Physical, Pin, SceneError, SceneSpec};
pub use worker::{ComputeDevice, RenderJob, Rendered, SceneLoad, Worker, WorkerCommand, WorkerError};

/// A file shipped with tgv-twin (`scenes/…`, `blender_scripts/…`), found
/// where `TGV_SHARE` points, else in the source tree the binary was built
/// from, beside an installed binary (`../share/tgv-twin/`), or under
/// `/opt/tgv-twin` (the Docker image): never relative to the working directory.
pub fn shipped(relative: &str) -> PathBuf {
    if let Some(dir) = std::env::var_os("TGV_SHARE") {
        return Path::new(&dir).join(relative);
    }
    let beside_binary =
        std::env::current_exe().ok().and_then(|exe| Some(exe.parent()?.parent()?.join("share/tgv-twin")));
    let candidates: Vec<PathBuf> = [
        // The repository root, two levels above this crate's manifest.
        Path::new(env!("CARGO_MANIFEST_DIR")).parent().and_then(Path::parent).map(Path::to_path_buf),
        beside_binary,
        Some(PathBuf::from("/opt/tgv-twin")),
    ]
    .into_iter()
    .flatten()
    .map(|root| root.join(relative))
    .collect();
    candidates.iter().find(|p| p.exists()).cloned().unwrap_or_else(|| candidates[0].clone())
}

/// The shipped default scene, `scenes/tgv_array_8x6.json`.
pub fn default_scene() -> PathBuf {
    shipped("scenes/tgv_array_8x6.json")
}

/// `blender_scripts/worker.py` ([`shipped`], or where `TGV_BLENDER_SCRIPTS` points).
pub fn worker_script() -> PathBuf {
    match std::env::var_os("TGV_BLENDER_SCRIPTS") {
        Some(dir) => Path::new(&dir).join("worker.py"),
        None => shipped("blender_scripts/worker.py"),
    }
}

/// A render size "WxH" (or W×H) in pixels, at most 16384 a side; with
/// `scene_own`, 0x0 too (the scene's own size). The one parser of sizes
/// for the command line and the bench.
pub fn parse_render_size(s: &str, scene_own: bool) -> Result<[u32; 2], String> {
    let bad = || match scene_own {
        true => format!("{s}: expected WIDTHxHEIGHT in pixels, as 512x384 (0x0: the scene's own)"),
        false => format!("{s}: expected WIDTHxHEIGHT in pixels, as 256x192"),
    };
    let (w, h) = s.split_once(['x', '×', 'X']).ok_or_else(bad)?;
    let (w, h): (u32, u32) = (w.trim().parse().map_err(|_| bad())?, h.trim().parse().map_err(|_| bad())?);
    let zero_ok = scene_own && w == 0 && h == 0;
    if (!zero_ok && (w == 0 || h == 0)) || w > 16384 || h > 16384 {
        return Err(bad());
    }
    Ok([w, h])
}

/// The Blender to use: `--blender` if given, else `TGV_BLENDER`, else
/// `blender` on PATH.
pub fn resolve_blender(flag: Option<&Path>) -> PathBuf {
    flag.map(Path::to_path_buf)
        .or_else(|| std::env::var_os("TGV_BLENDER").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("blender"))
}
