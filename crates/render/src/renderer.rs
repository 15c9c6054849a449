//! `Renderer`: the one synchronous way to render the twin. It owns the worker
//! pool (on the library's single runtime), the timeouts, the camera model (the
//! read noise is a post-processing step here, not the transport's) and the
//! histograms of what it renders. `train`, `compare`, `generate`, `run`,
//! `render` and `bench` all go through it; the async [`Worker`] and
//! [`WorkerPool`] stay underneath for whoever needs them.

use std::path::{Path, PathBuf};

use super::backend::Backend;
use super::cache::RenderCache;
use super::histogram::{Histogram, ImageError};
pub use super::pool::Timeouts;
use super::pool::{PoolOptions, WorkerPool};
use super::scene::{SceneError, SceneSpec};
use super::worker::{Hello, RenderJob, Rendered, SceneLoad, WorkerCommand, WorkerError};
use tgv_runtime::{interrupt, runtime};

#[derive(Debug, thiserror::Error)]
pub enum TwinError {
    #[error(transparent)]
    Worker(#[from] WorkerError),
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error(transparent)]
    Param(#[from] super::scene::ParamError),
    #[error("{}: no such mesh file", .0.display())]
    NoMesh(PathBuf),
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    /// A render or target that the objective could not score (its error is alignment's).
    #[error("{}: {source}", path.display())]
    Objective { path: PathBuf, source: Box<dyn std::error::Error + Send + Sync> },
    #[error("interrupted: the render in flight was stopped")]
    Interrupted,
}

/// A result that a stop request cut ([`TwinError::Interrupted`]) as `None`,
/// so that a long loop ends with what it has rather than losing it: a stop
/// loses the step in flight only.
pub fn unless_stopped<T>(result: Result<T, TwinError>) -> Result<Option<T>, TwinError> {
    match result {
        Err(TwinError::Interrupted) => Ok(None),
        r => r.map(Some),
    }
}

/// What to render and with what.
#[derive(Debug, Clone)]
pub struct RendererOptions {
    /// A Blender executable or a Python with the `bpy` module.
    pub blender: PathBuf,
    pub scene: PathBuf,
    /// The via mesh (OBJ, µm, via frame).
    pub mesh: PathBuf,
    /// Where the renders arrive (created; made absolute).
    pub out_dir: PathBuf,
    /// Parallel local Blender workers (ignored where `backend` names workers).
    pub workers: usize,
    pub timeouts: Timeouts,
    pub backend: Backend,
    /// How many renderers render side by side on this machine (a capture
    /// set's), so that their local workers split its cores.
    pub sharing: usize,
}

impl RendererOptions {
    pub fn new(blender: &Path, scene: &Path, mesh: &Path, out_dir: &Path) -> Self {
        Self {
            blender: blender.to_owned(),
            scene: scene.to_owned(),
            mesh: mesh.to_owned(),
            out_dir: out_dir.to_owned(),
            workers: 1,
            timeouts: Timeouts::default(),
            backend: Backend::default(),
            sharing: 1,
        }
    }

    pub fn workers(self, workers: usize) -> Self {
        Self { workers: workers.max(1), ..self }
    }

    pub fn timeouts(self, timeouts: Timeouts) -> Self {
        Self { timeouts, ..self }
    }

    pub fn backend(self, backend: Backend) -> Self {
        Self { backend, ..self }
    }

    pub fn sharing(self, renderers: usize) -> Self {
        Self { sharing: renderers.max(1), ..self }
    }

    /// One command per worker: local ones split this machine's cores.
    fn commands(&self, out_dir: &Path, scene: SceneLoad) -> Vec<WorkerCommand> {
        if !self.backend.workers.is_empty() {
            return self
                .backend
                .workers
                .iter()
                .map(|line| {
                    let command = WorkerCommand::remote(
                        line.start.clone(),
                        &line.worker_script(),
                        out_dir,
                        Some(scene.clone()),
                    );
                    match line.threads {
                        Some(n) => command.with_threads(n),
                        None => command,
                    }
                })
                .collect();
        }
        let n = self.workers.max(1);
        let command = WorkerCommand::blender(&self.blender, &super::worker_script(), out_dir, Some(scene));
        let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
        let share = n * self.sharing.max(1);
        let command = if share > 1 { command.with_threads((cores / share).max(1)) } else { command };
        vec![command; n]
    }
}

/// A render as the camera saw it, and its 768-bin histogram.
#[derive(Debug, Clone)]
pub struct Observed {
    pub rendered: Rendered,
    pub histogram: Histogram,
}

/// Dropping a renderer shuts its workers down cleanly, as [`Renderer::shutdown`] does.
pub struct Renderer {
    /// Always Some but in `drop`.
    pool: Option<WorkerPool>,
    /// The scene as rendered (with the backend's device).
    scene: SceneSpec,
    /// What the workers build: what a render cache is named by.
    load: SceneLoad,
    out_dir: PathBuf,
    /// Where renders are kept and taken from, while one is set.
    cache: Option<RenderCache>,
}

impl Renderer {
    /// Checks the scene and mesh, then starts the workers (each builds the scene).
    pub fn start(opts: &RendererOptions) -> Result<Self, TwinError> {
        let mut scene = SceneSpec::load(&opts.scene)?;
        if let Some(device) = opts.backend.device {
            scene.render.device = device;
        }
        if !opts.mesh.is_file() {
            return Err(TwinError::NoMesh(opts.mesh.clone()));
        }
        let io = |source| TwinError::Io { path: opts.out_dir.clone(), source };
        std::fs::create_dir_all(&opts.out_dir).map_err(io)?;
        let out_dir = opts.out_dir.canonicalize().map_err(io)?;
        // The workers get the scene with its defaults filled in (they live in
        // Rust only) and the mesh, as contents: they may share no disk with us.
        let load = SceneLoad::new(scene.clone(), &opts.scene, &opts.mesh)
            .map_err(|source| TwinError::Io { path: opts.mesh.clone(), source })?;
        let pool_options = PoolOptions {
            startup_timeout: opts.timeouts.startup,
            render_timeout: opts.timeouts.render,
            ..Default::default()
        };
        let pool = interruptible(WorkerPool::start(opts.commands(&out_dir, load.clone()), pool_options))?
            .map_err(|e| match e {
                WorkerError::Refused { cmd, message } if cmd == "load_scene" => WorkerError::Refused {
                    cmd,
                    message: format!("{} with {}: {message}", opts.scene.display(), opts.mesh.display()),
                },
                e => e,
            })?;
        Ok(Self { pool: Some(pool), scene, load, out_dir, cache: None })
    }

    /// Starts one worker, renders `job`, shuts it down.
    pub fn render_once(opts: &RendererOptions, job: RenderJob) -> Result<(Rendered, Hello), TwinError> {
        let mut one = RendererOptions { workers: 1, ..opts.clone() };
        one.backend.workers.truncate(1);
        let renderer = Self::start(&one)?;
        let result = renderer.render(vec![job]).map(|mut r| r.remove(0));
        let hello = renderer.hello().clone();
        Ok((result?, hello))
    }

    fn pool(&self) -> &WorkerPool {
        self.pool.as_ref().expect("taken only in drop")
    }

    pub fn scene(&self) -> &SceneSpec {
        &self.scene
    }

    /// The folder the renders are written to (absolute).
    pub fn out_dir(&self) -> &Path {
        &self.out_dir
    }

    /// The first worker's handshake: the Blender build and its features.
    pub fn hello(&self) -> &Hello {
        self.pool().hello()
    }

    pub fn workers(&self) -> usize {
        self.pool().size()
    }

    /// The compute devices the (first) worker renders on.
    pub fn devices(&self) -> &[super::worker::ComputeDevice] {
        self.pool().devices()
    }

    /// Workers restarted after a fault, and renders sent again because of one.
    pub fn restarts(&self) -> usize {
        self.pool().restarts()
    }

    pub fn repeats(&self) -> usize {
        self.pool().repeats()
    }

    /// Pids of the live workers (for fault injection).
    pub fn pids(&self) -> Vec<u32> {
        runtime::block_on(self.pool().pids())
    }

    /// Keeps this renderer's renders in `root` (a [`RenderCache`]) and takes
    /// those it holds from there, until [`Renderer::stop_caching`]. For renders
    /// that repeat across runs only: every image kept is some 16 kB at 128 × 96.
    pub fn cache_in(&mut self, root: &Path) -> Result<&RenderCache, TwinError> {
        let scripts = super::worker_script().parent().map(Path::to_path_buf).unwrap_or_default();
        let cache = RenderCache::open(root, &self.load, self.hello(), &scripts)
            .map_err(|source| TwinError::Io { path: root.to_owned(), source })?;
        Ok(self.cache.insert(cache))
    }

    /// Stops keeping renders; the renders taken from the cache meanwhile.
    pub fn stop_caching(&mut self) -> usize {
        self.cache.take().map_or(0, |c| c.hits())
    }

    /// Renders every job in parallel, in order, each through the camera model
    /// (those a cache holds taken from it). The first failure is returned; a
    /// stop request cuts the batch.
    pub fn render(&self, jobs: Vec<RenderJob>) -> Result<Vec<Rendered>, TwinError> {
        let seeds: Vec<u64> = jobs.iter().map(|j| j.seed).collect();
        let cached: Vec<Option<Rendered>> =
            jobs.iter().map(|j| self.cache.as_ref().and_then(|c| c.take(j, &self.out_dir))).collect();
        let misses: Vec<RenderJob> =
            jobs.into_iter().zip(&cached).filter(|(_, c)| c.is_none()).map(|(j, _)| j).collect();
        let fresh = interruptible(self.pool().render_batch(misses.clone()))?;
        if let Some(c) = &self.cache {
            // Kept as the worker wrote them, before the read noise.
            for (job, r) in misses.iter().zip(&fresh) {
                if let Ok(r) = r {
                    c.keep(job, r);
                }
            }
        }
        let mut fresh = fresh.into_iter();
        let sigma = self.scene.render.sensor_noise;
        cached
            .into_iter()
            .map(|c| c.map_or_else(|| fresh.next().expect("one result per job"), Ok))
            .zip(seeds)
            .map(|(r, seed)| {
                let r = r?;
                if sigma > 0.0 {
                    super::sensor::expose_file(&r.path, sigma, seed)?;
                }
                Ok(r)
            })
            .collect()
    }

    /// Renders every job and reads each image's histogram.
    pub fn observe(&self, jobs: Vec<RenderJob>) -> Result<Vec<Observed>, TwinError> {
        self.render(jobs)?
            .into_iter()
            .map(|rendered| Ok(Observed { histogram: Histogram::of_file(&rendered.path)?, rendered }))
            .collect()
    }

    /// The render size of the scene.
    pub fn size(&self) -> (u32, u32) {
        (self.scene.render.resolution_x, self.scene.render.resolution_y)
    }

    /// The hole mask of this scene and mesh (white where the stage shows
    /// through a via), rendered once: it depends on the geometry only.
    pub fn hole_mask(&self) -> Result<image::GrayImage, TwinError> {
        let job = RenderJob {
            mask: Some("hole_mask.png".into()),
            ..RenderJob::new(self.scene.defaults(), "hole_mask_render.png", 0)
        };
        let rendered = self.render(vec![job])?.remove(0);
        let path = rendered.mask.ok_or_else(|| {
            TwinError::Worker(WorkerError::Protocol("the worker rendered no hole mask".into()))
        })?;
        Ok(image::DynamicImage::ImageRgb8(super::histogram::load_rgb(&path)?).to_luma8())
    }

    /// Shuts every worker down cleanly (what dropping the renderer does).
    pub fn shutdown(self) {}
}

impl Drop for Renderer {
    fn drop(&mut self) {
        let Some(pool) = self.pool.take() else { return };
        // Inside an async context a blocking wait would panic: there the
        // workers are killed as their handles drop.
        if tokio::runtime::Handle::try_current().is_err() {
            runtime::block_on(pool.shutdown());
        }
    }
}

/// Runs `future` on the runtime unless a stop is requested first.
fn interruptible<F: std::future::Future>(future: F) -> Result<F::Output, TwinError> {
    runtime::block_on(async {
        tokio::select! {
            out = future => Ok(out),
            _ = interrupt::wait() => Err(TwinError::Interrupted),
        }
    })
}
