//! The one tokio runtime of the library. The twin's workers are async
//! processes; everything above the twin's `Renderer` is synchronous and
//! reaches them through this runtime, so no command builds its own.

use std::future::Future;
use std::sync::OnceLock;

use tokio::runtime::Runtime;

/// Threads of the runtime: it only waits on worker pipes and signals.
const WORKER_THREADS: usize = 2;

pub fn get() -> &'static Runtime {
    static RUNTIME: OnceLock<Runtime> = OnceLock::new();
    RUNTIME.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(WORKER_THREADS)
            .thread_name("tgv-twin-io")
            .enable_all()
            .build()
            .expect("the tokio runtime starts")
    })
}

/// Runs `future` to completion on the runtime, from synchronous code.
pub fn block_on<F: Future>(future: F) -> F::Output {
    get().block_on(future)
}
