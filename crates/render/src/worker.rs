//! A Blender worker process driven over stdin/stdout with JSON lines (the
//! protocol of `blender_scripts/worker.py`): spawn from an argument vector (no
//! shell), version handshake, requests with ids and timeouts, a dead or hung
//! worker reported with its last stderr lines. Dropping a worker kills it.
//! The scene and the mesh travel as contents, and a worker on another
//! machine (`ssh -T host blender`) sends its images inline: it shares
//! nothing with the client but its stdin and stdout.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use base64::Engine;
use serde::{Deserialize, Serialize};
use tgv_runtime::scratch::Scratch;
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::process::{Child, ChildStdin, Command};
use tokio::sync::mpsc;

use super::layout::Layout;

pub const PROTOCOL_VERSION: u32 = 4;
/// Prefix of every reply line; other lines on the channel are skipped.
pub const MARKER: &str = "@tgv-twin@ ";
const STDERR_LINES: usize = 40;
/// How long a worker asked to exit may take before it is killed.
const SHUTDOWN: Duration = Duration::from_secs(5);

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    // `cause`, not `source`: the message holds it already, and anyhow would print it twice.
    #[error("could not start worker `{command}`: {cause}")]
    Spawn { command: String, cause: std::io::Error },
    #[error("worker {pid} died ({status}); its last stderr lines:\n{stderr}")]
    Died { pid: u32, status: String, stderr: String },
    #[error("worker {pid} did not answer '{cmd}' within {seconds:.1} s and was killed; its last stderr lines:\n{stderr}")]
    Hung { pid: u32, cmd: String, seconds: f64, stderr: String },
    #[error("worker `{command}` speaks protocol {got}, this tgv-twin speaks {PROTOCOL_VERSION}: its blender_scripts/ come from another tgv-twin version (install this version's on that host)")]
    Version { command: String, got: u64 },
    #[error("worker reply is not understood: {0}")]
    Protocol(String),
    #[error("worker refused '{cmd}': {message}")]
    Refused { cmd: String, message: String },
    #[error("{}: parameter '{name}': unknown target '{target}' (Blender {blender}'s worker knows {known})", scene.display())]
    UnknownTarget { scene: PathBuf, name: String, target: String, blender: String, known: String },
    #[error("{}: could not write the worker's image: {source}", path.display())]
    Receive { path: PathBuf, source: std::io::Error },
}

impl WorkerError {
    /// Whether the process is gone, so that a pool should start a new one.
    pub fn is_fatal(&self) -> bool {
        matches!(self, Self::Died { .. } | Self::Hung { .. } | Self::Spawn { .. } | Self::Protocol(_))
    }
}

/// A request; serialised as `{"id": N, "cmd": "...", ...}`.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "cmd", rename_all = "snake_case")]
pub enum Request {
    Hello,
    LoadScene {
        /// The effective scene file's contents.
        scene: serde_json::Value,
        mesh: MeshFile,
    },
    Render {
        params: BTreeMap<String, f64>,
        file: String,
        seed: u64,
        #[serde(skip_serializing_if = "Option::is_none")]
        samples: Option<u32>,
        /// Also render the hole mask to this file name.
        #[serde(skip_serializing_if = "Option::is_none")]
        mask: Option<String>,
        /// Also render the instance-ID pass to this file name.
        #[serde(skip_serializing_if = "Option::is_none")]
        ids: Option<String>,
        /// Width and height in pixels, instead of the scene's.
        #[serde(skip_serializing_if = "Option::is_none")]
        resolution: Option<[u32; 2]>,
        /// The substrate's geometry, instead of the scene's ideal array.
        #[serde(skip_serializing_if = "Option::is_none")]
        layout: Option<Layout>,
        /// The images come back in the reply, not as files the client reads.
        #[serde(skip_serializing_if = "std::ops::Not::not")]
        inline: bool,
    },
    Chatter {
        lines: u32,
    },
    Shutdown,
}

impl Request {
    fn name(&self) -> &'static str {
        match self {
            Self::Hello => "hello",
            Self::LoadScene { .. } => "load_scene",
            Self::Render { .. } => "render",
            Self::Chatter { .. } => "chatter",
            Self::Shutdown => "shutdown",
        }
    }
}

/// A via mesh as the worker receives it: its file name (for messages) and its OBJ text.
#[derive(Debug, Clone, Serialize)]
pub struct MeshFile {
    pub name: String,
    pub text: String,
}

/// A compute device a worker's Blender found.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct ComputeDevice {
    /// Cycles' type: CPU, CUDA, OPTIX, HIP, ONEAPI or METAL.
    #[serde(rename = "type")]
    pub kind: String,
    pub name: String,
    pub id: String,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct Features {
    pub denoiser: bool,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct Hello {
    pub protocol: u32,
    pub blender: String,
    /// `scene_builder.MATERIALS` (empty from workers older than it).
    #[serde(default)]
    pub materials: String,
    pub features: Features,
    pub scene_loaded: bool,
    /// The parameter targets the worker's setter table knows
    /// (`scene_builder.SETTERS`): the one list of them.
    pub targets: Vec<String>,
    /// Every compute device its Blender found, the CPU first.
    pub devices: Vec<ComputeDevice>,
    /// The cores of the machine it runs on.
    pub cores: usize,
}

impl Hello {
    /// What renders the twin: the Blender build and the materials' version,
    /// as recorded beside aligned parameters and in datasets ("3.4.1 (surface/1)").
    pub fn build(&self) -> String {
        match self.materials.as_str() {
            "" => self.blender.clone(),
            materials => format!("{} ({materials})", self.blender),
        }
    }
}

#[derive(Debug, Clone, Default, Deserialize, Serialize)]
pub struct Rendered {
    pub path: PathBuf,
    /// Seconds of the render itself, measured inside Blender.
    pub render_s: f64,
    pub applied: BTreeMap<String, f64>,
    /// The hole mask, when the job asked for one.
    #[serde(default)]
    pub mask: Option<PathBuf>,
    /// The instance-ID pass, when the job asked for one.
    #[serde(default)]
    pub ids: Option<PathBuf>,
    /// Seconds of the mask and ID passes, measured inside Blender.
    #[serde(default)]
    pub labels_s: f64,
    /// Seconds spent setting the parameters and building the job's geometry
    /// (a new layout rebuilds the substrate), measured inside Blender.
    #[serde(default)]
    pub build_s: f64,
    /// Inline images, base64 by file name (written out by the client, then dropped).
    #[serde(default, skip_serializing)]
    files: BTreeMap<String, String>,
}

impl Rendered {
    /// A render taken from a [`super::RenderCache`]: no time in Blender.
    pub(crate) fn from_cache(path: PathBuf, applied: BTreeMap<String, f64>) -> Self {
        Self { path, applied, ..Self::default() }
    }

    /// Writes the reply's inline images into `dir` and points the paths there.
    fn receive(&mut self, dir: &Path) -> Result<(), WorkerError> {
        for (name, data) in std::mem::take(&mut self.files) {
            if Path::new(&name).file_name().is_none_or(|n| n != name.as_str()) {
                return Err(WorkerError::Protocol(format!("inline image with a path for a name: {name:?}")));
            }
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(&data)
                .map_err(|e| WorkerError::Protocol(format!("inline image {name}: {e}")))?;
            let path = dir.join(&name);
            tgv_metrology::io_util::write_atomically(&path, |w| std::io::Write::write_all(w, &bytes))
                .map_err(|source| WorkerError::Receive { path: path.clone(), source })?;
        }
        self.path = in_dir(dir, &self.path);
        self.mask = self.mask.as_deref().map(|p| in_dir(dir, p));
        self.ids = self.ids.as_deref().map(|p| in_dir(dir, p));
        Ok(())
    }
}

/// `p`'s file name in `dir` (`p` itself where it has none).
fn in_dir(dir: &Path, p: &Path) -> PathBuf {
    p.file_name().map_or_else(|| p.to_owned(), |n| dir.join(n))
}

/// One render: physical parameters, output file names (plain names inside
/// the worker's out dir), Cycles seed; optionally the sample count, the hole
/// mask, the ID pass, another resolution and the geometry of this image.
#[derive(Debug, Clone)]
pub struct RenderJob {
    pub params: BTreeMap<String, f64>,
    pub file: String,
    pub seed: u64,
    pub samples: Option<u32>,
    pub mask: Option<String>,
    pub ids: Option<String>,
    pub resolution: Option<[u32; 2]>,
    pub layout: Option<Layout>,
}

impl RenderJob {
    pub fn new(params: BTreeMap<String, f64>, file: impl Into<String>, seed: u64) -> Self {
        Self {
            params,
            file: file.into(),
            seed,
            samples: None,
            mask: None,
            ids: None,
            resolution: None,
            layout: None,
        }
    }
}

/// What a worker builds once it has said hello: the effective scene (every
/// default filled in: they live in Rust only) and the mesh, as contents.
#[derive(Debug, Clone)]
pub struct SceneLoad {
    pub spec: Arc<super::SceneSpec>,
    /// The user's scene file, named in errors.
    pub scene_path: PathBuf,
    pub mesh: Arc<MeshFile>,
}

impl SceneLoad {
    pub fn new(spec: super::SceneSpec, scene_path: &Path, mesh_path: &Path) -> std::io::Result<Self> {
        let text = std::fs::read_to_string(mesh_path)?;
        let name = mesh_path
            .file_name()
            .map_or_else(|| mesh_path.display().to_string(), |n| n.to_string_lossy().into());
        Ok(Self {
            spec: Arc::new(spec),
            scene_path: scene_path.to_owned(),
            mesh: Arc::new(MeshFile { name, text }),
        })
    }
}

/// How to start a worker: an argument vector, never a shell line (anything
/// that speaks the protocol on stdin/stdout works, `ssh host blender …` too),
/// the scene it builds once it has said hello, and where its images arrive.
#[derive(Debug, Clone)]
pub struct WorkerCommand {
    pub argv: Vec<String>,
    pub scene: Option<SceneLoad>,
    /// None: the worker writes into a folder the client reads (a local
    /// worker's `--out-dir`). Some(dir): it sends its images inline and the
    /// client writes them here (a worker that shares no disk with the client).
    pub receive_into: Option<PathBuf>,
}

impl WorkerCommand {
    /// A local worker: `blender` may be a Blender executable or a Python with
    /// the `bpy` module (a file name starting with "python"); it writes into
    /// `out_dir`, which the client reads.
    pub fn blender(blender: &Path, worker_py: &Path, out_dir: &Path, scene: Option<SceneLoad>) -> Self {
        let mut argv = worker_argv(vec![blender.display().to_string()], worker_py);
        argv.extend(["--out-dir".to_string(), out_dir.display().to_string()]);
        Self { argv, scene, receive_into: None }
    }

    /// A worker started by `start` (the words of a `--worker` line: `ssh -T
    /// host blender`), running `worker_py` as that host sees it, in a folder
    /// of its own; its images arrive inline into `receive_into`.
    pub fn remote(
        start: Vec<String>,
        worker_py: &Path,
        receive_into: &Path,
        scene: Option<SceneLoad>,
    ) -> Self {
        Self { argv: worker_argv(start, worker_py), scene, receive_into: Some(receive_into.to_owned()) }
    }

    /// Fixes the worker's Cycles threads (appended as `--threads N`).
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.argv.extend(["--threads".to_string(), threads.to_string()]);
        self
    }

    /// The command as a person would type it, for messages.
    pub fn display(&self) -> String {
        self.argv.join(" ")
    }
}

/// `start` (a Blender, or a Python with `bpy`: its last word's file name
/// starts with "python") running the worker script, up to the worker's own
/// arguments after `--`.
fn worker_argv(mut start: Vec<String>, worker_py: &Path) -> Vec<String> {
    let script = worker_py.display().to_string();
    let is_python = start
        .last()
        .and_then(|exe| Path::new(exe).file_name())
        .is_some_and(|n| n.to_string_lossy().starts_with("python"));
    if is_python {
        start.push(script);
    } else {
        start.extend(["-b", "--factory-startup", "--python-exit-code", "1", "-P"].map(String::from));
        start.push(script);
    }
    start.push("--".into());
    start
}

pub struct Worker {
    child: Child,
    /// Its TMPDIR: after `child`, so that the process is killed before its folder goes.
    scratch: Scratch,
    pid: u32,
    stdin: ChildStdin,
    replies: mpsc::UnboundedReceiver<serde_json::Value>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    next_id: u64,
    receive_into: Option<PathBuf>,
    pub hello: Hello,
    /// The devices its scene renders on (empty until a scene is loaded).
    pub devices: Vec<ComputeDevice>,
}

impl Worker {
    /// Starts the worker, waits (up to `startup`) for its handshake, checks
    /// the scene's parameter targets against the worker's setters, and has it
    /// build the scene (up to `startup` again).
    ///
    /// Long on purpose: the process, its three pipes, the reader tasks and the
    /// handshake are set up together, and each failure says which step of the
    /// start it was.
    pub async fn spawn(command: &WorkerCommand, startup: Duration) -> Result<Self, WorkerError> {
        let program = command.argv.first().cloned().unwrap_or_default();
        let scratch = Scratch::new("tgv-twin-worker")
            .map_err(|cause| WorkerError::Spawn { command: command.display(), cause })?;
        let mut child = Command::new(&program)
            .args(&command.argv[1..])
            // Blender's and Python's temp folders in one that goes with the worker, killed or not.
            .env("TMPDIR", scratch.path())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .kill_on_drop(true)
            // Its own process group: a Ctrl-C at the terminal reaches tgv-twin,
            // which then shuts the workers down, instead of killing them mid-render.
            .process_group(0)
            .spawn()
            .map_err(|cause| WorkerError::Spawn { command: command.display(), cause })?;
        let pid = child.id().unwrap_or(0);
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = child.stdout.take().expect("piped stdout");
        let stderr_pipe = child.stderr.take().expect("piped stderr");
        let (tx, replies) = mpsc::unbounded_channel();
        tokio::spawn(async move {
            let mut lines = BufReader::new(stdout).lines();
            while let Ok(Some(line)) = lines.next_line().await {
                match line.strip_prefix(MARKER).map(serde_json::from_str::<serde_json::Value>) {
                    Some(Ok(v)) => {
                        if tx.send(v).is_err() {
                            break;
                        }
                    }
                    Some(Err(e)) => tracing::warn!(pid, "unparsable reply skipped: {e}: {line}"),
                    None => tracing::debug!(pid, "stray line on the protocol channel skipped: {line}"),
                }
            }
        });
        let stderr = Arc::new(Mutex::new(VecDeque::with_capacity(STDERR_LINES)));
        let tail = stderr.clone();
        tokio::spawn(async move {
            let mut lines = BufReader::new(stderr_pipe).lines();
            while let Ok(Some(line)) = lines.next_line().await {
                tracing::trace!(pid, "blender: {line}");
                let mut t = tail.lock().expect("stderr tail");
                if t.len() == STDERR_LINES {
                    t.pop_front();
                }
                t.push_back(line);
            }
        });
        let placeholder = Hello {
            protocol: 0,
            blender: String::new(),
            materials: String::new(),
            features: Features { denoiser: false },
            scene_loaded: false,
            targets: Vec::new(),
            devices: Vec::new(),
            cores: 0,
        };
        let receive_into = command.receive_into.clone();
        let mut worker = Self {
            child,
            scratch,
            pid,
            stdin,
            replies,
            stderr,
            next_id: 1,
            receive_into,
            hello: placeholder,
            devices: Vec::new(),
        };
        // The version first: an older worker's hello lacks fields this one has.
        let hello = worker.request(Request::Hello, startup).await?;
        let got = hello.get("protocol").and_then(|v| v.as_u64()).unwrap_or(0);
        if got != u64::from(PROTOCOL_VERSION) {
            return Err(WorkerError::Version { command: command.display(), got });
        }
        worker.hello = serde_json::from_value(hello.clone())
            .map_err(|e| WorkerError::Protocol(format!("{e}: {hello}")))?;
        if let Some(load) = &command.scene {
            worker.check_targets(load)?;
            let json =
                serde_json::to_value(load.spec.as_ref()).map_err(|e| WorkerError::Protocol(e.to_string()))?;
            let request = Request::LoadScene { scene: json, mesh: load.mesh.as_ref().clone() };
            let loaded = worker.request(request, startup).await?;
            worker.devices = serde_json::from_value(loaded["devices"].clone())
                .map_err(|e| WorkerError::Protocol(format!("load_scene's devices: {e}: {loaded}")))?;
            worker.hello.scene_loaded = true;
        }
        let on: Vec<&str> = worker.devices.iter().map(|d| d.name.as_str()).collect();
        tracing::info!(pid, blender = %worker.hello.blender, denoiser = worker.hello.features.denoiser, cores = worker.hello.cores, devices = %on.join(", "), "worker ready");
        Ok(worker)
    }

    /// Every target the scene's parameters name must be one the worker can set.
    fn check_targets(&self, load: &SceneLoad) -> Result<(), WorkerError> {
        let known = &self.hello.targets;
        match load.spec.parameters.iter().find(|p| !known.contains(&p.target)) {
            None => Ok(()),
            Some(p) => Err(WorkerError::UnknownTarget {
                scene: load.scene_path.clone(),
                name: p.name.clone(),
                target: p.target.clone(),
                blender: self.hello.blender.clone(),
                known: known.join(", "),
            }),
        }
    }

    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// Its TMPDIR, where Blender and its Python keep their temp files; removed with the worker.
    pub fn temp_dir(&self) -> &Path {
        self.scratch.path()
    }

    fn stderr_tail(&self) -> String {
        self.stderr.lock().expect("stderr tail").iter().cloned().collect::<Vec<_>>().join("\n")
    }

    async fn died(&mut self) -> WorkerError {
        // Give the stderr reader a moment to drain the last lines.
        tokio::time::sleep(Duration::from_millis(50)).await;
        let status = match tokio::time::timeout(Duration::from_secs(2), self.child.wait()).await {
            Ok(Ok(s)) => s.to_string(),
            _ => "no exit status".into(),
        };
        WorkerError::Died { pid: self.pid, status, stderr: self.stderr_tail() }
    }

    /// Sends a request and waits for the reply with the same id.
    pub async fn request(
        &mut self,
        request: Request,
        timeout: Duration,
    ) -> Result<serde_json::Value, WorkerError> {
        let id = self.next_id;
        self.next_id += 1;
        let cmd = request.name().to_string();
        let mut line = serde_json::to_value(&request).map_err(|e| WorkerError::Protocol(e.to_string()))?;
        line["id"] = id.into();
        self.exchange(&line.to_string(), Some(id), cmd, timeout).await
    }

    /// Sends one raw line (anything, valid JSON or not) and returns the next
    /// reply that has no id: how a worker answers a line it could not parse.
    /// For protocol tests and fuzzing.
    pub async fn request_raw(
        &mut self,
        line: &str,
        timeout: Duration,
    ) -> Result<serde_json::Value, WorkerError> {
        self.exchange(line, None, "raw line".into(), timeout).await
    }

    async fn exchange(
        &mut self,
        line: &str,
        id: Option<u64>,
        cmd: String,
        timeout: Duration,
    ) -> Result<serde_json::Value, WorkerError> {
        let text = format!("{}\n", line.replace('\n', " "));
        if self.stdin.write_all(text.as_bytes()).await.is_err() || self.stdin.flush().await.is_err() {
            return Err(self.died().await);
        }
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            match tokio::time::timeout_at(deadline, self.replies.recv()).await {
                Err(_) => {
                    let _ = self.child.start_kill();
                    return Err(WorkerError::Hung {
                        pid: self.pid,
                        cmd,
                        seconds: timeout.as_secs_f64(),
                        stderr: self.stderr_tail(),
                    });
                }
                Ok(None) => return Err(self.died().await),
                Ok(Some(reply)) => {
                    if reply.get("id").and_then(|v| v.as_u64()) != id {
                        // A late reply to a request that timed out earlier, or an
                        // error about a line we did not send: not ours.
                        tracing::debug!(pid = self.pid, "reply for another request skipped: {reply}");
                        continue;
                    }
                    if reply.get("ok").and_then(|v| v.as_bool()) == Some(true) {
                        return Ok(reply);
                    }
                    let message =
                        reply.get("error").and_then(|v| v.as_str()).unwrap_or("no message").to_string();
                    return Err(WorkerError::Refused { cmd, message });
                }
            }
        }
    }

    async fn call<T: for<'de> Deserialize<'de>>(
        &mut self,
        request: Request,
        timeout: Duration,
    ) -> Result<T, WorkerError> {
        let reply = self.request(request, timeout).await?;
        serde_json::from_value(reply.clone()).map_err(|e| WorkerError::Protocol(format!("{e}: {reply}")))
    }

    /// Applies the job's parameters and renders it, as Cycles made it (the
    /// camera model is `twin::Renderer`'s).
    pub async fn render(&mut self, job: &RenderJob, timeout: Duration) -> Result<Rendered, WorkerError> {
        let request = Request::Render {
            params: job.params.clone(),
            file: job.file.clone(),
            seed: job.seed,
            samples: job.samples,
            mask: job.mask.clone(),
            ids: job.ids.clone(),
            resolution: job.resolution,
            layout: job.layout.clone(),
            inline: self.receive_into.is_some(),
        };
        let mut rendered: Rendered = self.call(request, timeout).await?;
        if let Some(dir) = &self.receive_into {
            rendered.receive(dir)?;
        }
        Ok(rendered)
    }

    /// Asks the worker to exit, and kills it if it does not within [`SHUTDOWN`].
    pub async fn shutdown(mut self) {
        let _ = self.request(Request::Shutdown, SHUTDOWN).await;
        if tokio::time::timeout(SHUTDOWN, self.child.wait()).await.is_err() {
            let _ = self.child.kill().await;
        }
    }
}
