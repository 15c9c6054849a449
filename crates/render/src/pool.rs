//! A pool of workers, one per command (local or anywhere), that renders a
//! batch of jobs in parallel. A worker that dies or hangs is replaced by a
//! fresh one from the same command, and its job in flight is retried
//! (`retries` times), so a crash loses at most that one render.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use futures::future::join_all;
use tokio::sync::Mutex;

use super::worker::{ComputeDevice, Hello, RenderJob, Rendered, Worker, WorkerCommand, WorkerError};

/// How long a worker may take, with named defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timeouts {
    /// Start-up, scene build included.
    pub startup: Duration,
    /// One render.
    pub render: Duration,
}

impl Timeouts {
    /// Blender's start and a full-size scene's build, with room for a slow machine.
    pub const STARTUP: Duration = Duration::from_secs(300);
    /// The slowest shipped render (full size, 64 samples) takes a few minutes.
    pub const RENDER: Duration = Duration::from_secs(600);

    /// The same limit for start-up and render (`--render-timeout`).
    pub fn both(limit: Duration) -> Self {
        Self { startup: limit, render: limit }
    }
}

impl Default for Timeouts {
    fn default() -> Self {
        Self { startup: Self::STARTUP, render: Self::RENDER }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct PoolOptions {
    /// Start-up, scene build included.
    pub startup_timeout: Duration,
    pub render_timeout: Duration,
    pub retries: usize,
}

impl Default for PoolOptions {
    fn default() -> Self {
        Self { startup_timeout: Timeouts::STARTUP, render_timeout: Timeouts::RENDER, retries: 2 }
    }
}

pub struct WorkerPool {
    options: PoolOptions,
    /// Each worker's command and the worker, None while it is to be (re)started.
    slots: Vec<(WorkerCommand, Arc<Mutex<Option<Worker>>>)>,
    restarts: Arc<std::sync::atomic::AtomicUsize>,
    repeats: Arc<std::sync::atomic::AtomicUsize>,
    hello: Hello,
    devices: Vec<ComputeDevice>,
}

impl WorkerPool {
    /// Starts one worker per command (in parallel: each builds the scene).
    pub async fn start(commands: Vec<WorkerCommand>, options: PoolOptions) -> Result<Self, WorkerError> {
        assert!(!commands.is_empty(), "a pool needs a worker");
        let started = join_all(commands.iter().map(|c| Worker::spawn(c, options.startup_timeout))).await;
        // A worker lost while starting is started again at its first job; a
        // command that cannot start (a wrong --worker line), another protocol
        // or a refused scene is an error, as is a pool in which none starts.
        let is_setup = |e: &WorkerError| !matches!(e, WorkerError::Died { .. } | WorkerError::Hung { .. });
        let setup_error = started.iter().position(|w| w.as_ref().is_err_and(is_setup));
        if let Some(i) = setup_error.or(started.iter().all(Result::is_err).then_some(0)) {
            return Err(started.into_iter().nth(i).and_then(Result::err).expect("an error at i"));
        }
        let first = started.iter().find_map(|w| w.as_ref().ok()).expect("one started");
        let (hello, devices) = (first.hello.clone(), first.devices.clone());
        let slots = commands
            .into_iter()
            .zip(started)
            .map(|(command, w)| {
                if let Err(e) = &w {
                    tracing::warn!("{e}");
                }
                (command, Arc::new(Mutex::new(w.ok())))
            })
            .collect();
        Ok(Self { options, slots, restarts: Default::default(), repeats: Default::default(), hello, devices })
    }

    /// The handshake of the first worker that started.
    pub fn hello(&self) -> &Hello {
        &self.hello
    }

    /// The devices the first worker that started renders on.
    pub fn devices(&self) -> &[ComputeDevice] {
        &self.devices
    }

    pub fn size(&self) -> usize {
        self.slots.len()
    }

    /// Workers started to replace dead or hung ones so far.
    pub fn restarts(&self) -> usize {
        self.restarts.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Jobs sent again after their worker died or hung: each fault repeats at
    /// most the one job its worker had in flight.
    pub fn repeats(&self) -> usize {
        self.repeats.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Pids of the live workers (for tests and fault injection).
    pub async fn pids(&self) -> Vec<u32> {
        let mut pids = Vec::new();
        for (_, slot) in &self.slots {
            if let Some(w) = slot.lock().await.as_ref() {
                pids.push(w.pid());
            }
        }
        pids
    }

    /// Renders every job; results come back in the jobs' order.
    pub async fn render_batch(&self, jobs: Vec<RenderJob>) -> Vec<Result<Rendered, WorkerError>> {
        let total = jobs.len();
        let queue = Arc::new(Mutex::new(jobs.into_iter().enumerate().collect::<VecDeque<_>>()));
        let runs = self.slots.iter().map(|(command, slot)| {
            let (slot, queue) = (slot.clone(), queue.clone());
            async move {
                let mut done = Vec::new();
                loop {
                    let Some((index, job)) = queue.lock().await.pop_front() else { break };
                    done.push((index, self.render_on(command, &slot, &job).await));
                }
                done
            }
        });
        let mut results: Vec<Option<Result<Rendered, WorkerError>>> = (0..total).map(|_| None).collect();
        for (index, result) in join_all(runs).await.into_iter().flatten() {
            results[index] = Some(result);
        }
        results.into_iter().map(|r| r.expect("every job ran")).collect()
    }

    async fn render_on(
        &self,
        command: &WorkerCommand,
        slot: &Mutex<Option<Worker>>,
        job: &RenderJob,
    ) -> Result<Rendered, WorkerError> {
        let mut guard = slot.lock().await;
        let mut attempt = 0;
        loop {
            // A worker that dies while starting counts as a failed attempt too.
            let result = match guard.as_mut() {
                Some(worker) => worker.render(job, self.options.render_timeout).await,
                None => match Worker::spawn(command, self.options.startup_timeout).await {
                    Ok(w) => {
                        self.restarts.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        *guard = Some(w);
                        continue;
                    }
                    Err(e) => Err(e),
                },
            };
            match result {
                Ok(r) => return Ok(r),
                Err(e) if e.is_fatal() => {
                    tracing::warn!("{e}");
                    *guard = None;
                    if attempt >= self.options.retries {
                        return Err(e);
                    }
                    attempt += 1;
                    self.repeats.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    tracing::warn!(file = %job.file, attempt, "restarting the worker and retrying the render");
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Shuts every worker down cleanly.
    pub async fn shutdown(self) {
        for (_, slot) in self.slots {
            if let Some(w) = slot.lock().await.take() {
                w.shutdown().await;
            }
        }
    }
}
