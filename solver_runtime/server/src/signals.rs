//! SIGINT and SIGTERM stop the server: the handler only sets a flag a watcher thread polls.

#[cfg(unix)]
mod imp {
    use std::sync::atomic::{AtomicBool, Ordering};

    /// Set by the SIGINT/SIGTERM handler; storing to an atomic is async-signal-safe.
    pub(crate) static RECEIVED: AtomicBool = AtomicBool::new(false);

    extern "C" fn on_signal(_signum: i32) {
        RECEIVED.store(true, Ordering::SeqCst);
    }

    unsafe extern "C" {
        fn signal(signum: i32, handler: extern "C" fn(i32)) -> usize;
    }

    const SIGINT: i32 = 2;
    const SIGTERM: i32 = 15;

    pub(crate) fn install() {
        // SAFETY: `signal` from libc with a handler that only stores to an atomic.
        unsafe {
            signal(SIGINT, on_signal);
            signal(SIGTERM, on_signal);
        }
    }

    pub(crate) fn received() -> bool {
        RECEIVED.load(Ordering::SeqCst)
    }
}

#[cfg(not(unix))]
mod imp {
    pub(crate) fn install() {}
    pub(crate) fn received() -> bool {
        false
    }
}

pub(crate) use imp::{install, received};
