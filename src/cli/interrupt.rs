//! Ctrl-C and `kill` (SIGINT, SIGTERM) as a request, not a death: commands that drive an arm
//! install [`install`] and check [`requested`] at every control step, so they stop the arm
//! cleanly (the motion ramps to zero and finishes) before they exit.

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_signal(_: libc::c_int) {
    // Only an atomic store: all a signal handler may safely do.
    REQUESTED.store(true, Ordering::SeqCst);
}

/// Turns SIGINT and SIGTERM into [`requested`] for the rest of the process (no-op off Unix).
pub fn install() {
    #[cfg(unix)]
    {
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        // SAFETY: installing a handler that only stores to an atomic.
        unsafe {
            libc::signal(libc::SIGINT, handler);
            libc::signal(libc::SIGTERM, handler);
        }
    }
}

/// Whether a stop was asked for since [`install`].
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}
