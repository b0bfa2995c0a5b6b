//! Where the module's computations run: without the GIL, in the pool of `set_num_threads`,
//! behind `catch_unwind`.

use std::panic::AssertUnwindSafe;
use std::sync::{Arc, Mutex};

use pyo3::prelude::*;

use crate::errors::{Se3etError, to_py_err};

/// The pool of `set_num_threads`; `None` runs in rayon's global pool.
static POOL: Mutex<Option<Arc<rayon::ThreadPool>>> = Mutex::new(None);

/// Runs `f` without the GIL, in the configured pool, turning a panic into `Se3etError`.
pub(crate) fn compute<T: Send>(
    py: Python<'_>,
    f: impl FnOnce() -> anyhow::Result<T> + Send,
) -> PyResult<T> {
    let pool = POOL.lock().ok().and_then(|p| p.clone());
    let outcome = py.detach(move || {
        let run = AssertUnwindSafe(move || match pool {
            Some(pool) => pool.install(f),
            None => f(),
        });
        std::panic::catch_unwind(run)
    });
    match outcome {
        Ok(result) => result.map_err(to_py_err),
        Err(panic) => {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Err(Se3etError::new_err(format!("internal error: {what}")))
        }
    }
}

/// Sets the number of threads of every later computation (a rayon pool of `n` threads);
/// `n = 0` goes back to rayon's global pool (one thread per core, or `RAYON_NUM_THREADS`).
#[pyfunction]
pub(crate) fn set_num_threads(n: usize) -> PyResult<()> {
    let pool = if n == 0 {
        None
    } else {
        Some(Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .map_err(|e| Se3etError::new_err(format!("cannot start {n} threads: {e}")))?,
        ))
    };
    *POOL
        .lock()
        .map_err(|_| Se3etError::new_err("thread pool lock poisoned"))? = pool;
    Ok(())
}

/// The number of threads computations run on.
#[pyfunction]
pub(crate) fn get_num_threads() -> usize {
    POOL.lock()
        .ok()
        .and_then(|p| p.as_ref().map(|p| p.current_num_threads()))
        .unwrap_or_else(rayon::current_num_threads)
}
