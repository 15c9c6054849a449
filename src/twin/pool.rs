//! A pool of N workers that renders a batch of jobs in parallel. A worker that
//! dies or hangs is replaced by a fresh one, and its job in flight is retried
//! (`retries` times), so a crash loses at most that one render.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use futures::future::join_all;
use tokio::sync::Mutex;

use super::renderer::Timeouts;
use super::worker::{Hello, RenderJob, Rendered, Worker, WorkerCommand, WorkerError};

#[derive(Debug, Clone, Copy)]
pub struct PoolOptions {
    pub workers: usize,
    /// Start-up, scene build included.
    pub startup_timeout: Duration,
    pub render_timeout: Duration,
    pub retries: usize,
}

impl Default for PoolOptions {
    fn default() -> Self {
        Self { workers: 1, startup_timeout: Timeouts::STARTUP, render_timeout: Timeouts::RENDER, retries: 2 }
    }
}

pub struct WorkerPool {
    command: WorkerCommand,
    options: PoolOptions,
    slots: Vec<Arc<Mutex<Option<Worker>>>>,
    restarts: Arc<std::sync::atomic::AtomicUsize>,
    repeats: Arc<std::sync::atomic::AtomicUsize>,
    hello: Hello,
}

impl WorkerPool {
    /// Starts all workers (in parallel: each builds the scene). With several
    /// workers each gets an equal share of the machine's cores for Cycles.
    pub async fn start(command: WorkerCommand, options: PoolOptions) -> Result<Self, WorkerError> {
        let n = options.workers.max(1);
        let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
        let command = if n > 1 { command.with_threads((cores / n).max(1)) } else { command };
        let started = join_all((0..n).map(|_| {
            let command = command.clone();
            async move { Worker::spawn(&command, options.startup_timeout).await }
        }))
        .await;
        // A worker lost while starting is started again at its first job; only
        // a pool in which no worker starts (a wrong command, say) is an error.
        if started.iter().all(Result::is_err) {
            return Err(started.into_iter().find_map(Result::err).expect("n ≥ 1"));
        }
        let hello = started.iter().find_map(|w| w.as_ref().ok()).expect("one started").hello.clone();
        let slots = started
            .into_iter()
            .map(|w| {
                if let Err(e) = &w {
                    tracing::warn!("{e}");
                }
                Arc::new(Mutex::new(w.ok()))
            })
            .collect();
        Ok(Self { command, options, slots, restarts: Default::default(), repeats: Default::default(), hello })
    }

    /// The handshake of the first worker that started.
    pub fn hello(&self) -> &Hello {
        &self.hello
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
        for slot in &self.slots {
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
        let runs = self.slots.iter().map(|slot| {
            let (slot, queue) = (slot.clone(), queue.clone());
            async move {
                let mut done = Vec::new();
                loop {
                    let Some((index, job)) = queue.lock().await.pop_front() else { break };
                    done.push((index, self.render_on(&slot, &job).await));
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
        slot: &Mutex<Option<Worker>>,
        job: &RenderJob,
    ) -> Result<Rendered, WorkerError> {
        let mut guard = slot.lock().await;
        let mut attempt = 0;
        loop {
            // A worker that dies while starting counts as a failed attempt too.
            let result = match guard.as_mut() {
                Some(worker) => worker.render(job, self.options.render_timeout).await,
                None => match Worker::spawn(&self.command, self.options.startup_timeout).await {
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
        for slot in self.slots {
            if let Some(w) = slot.lock().await.take() {
                w.shutdown().await;
            }
        }
    }
}
