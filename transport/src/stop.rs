//! SIGINT and SIGTERM, never lost. iceoryx2 remembers only the last signal of any kind it
//! catches, and forgets it once read: a SIGCONT or SIGCHLD right after a SIGTERM overwrites it.
//! Slurm sends SIGCONT with every SIGTERM, to every process of a job at once, so the children
//! stopping on the same SIGTERM send SIGCHLD too; a run under Slurm then missed its own stop and
//! restarted its children instead. [`install`] puts a handler in front of iceoryx2's that keeps
//! the request for the process's life ([`requested`]) and one wake-up for the next wait
//! ([`take_wake`]), then hands the signal on to iceoryx2's.

use std::sync::Once;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);
static WAKE: AtomicBool = AtomicBool::new(false);
/// The handlers found before ours (iceoryx2's), for SIGINT and SIGTERM.
static PREVIOUS: [AtomicUsize; 2] = [AtomicUsize::new(0), AtomicUsize::new(0)];
const SIGNALS: [libc::c_int; 2] = [libc::SIGINT, libc::SIGTERM];

extern "C" fn on_stop(signal: libc::c_int) {
    REQUESTED.store(true, Ordering::SeqCst);
    WAKE.store(true, Ordering::SeqCst);
    let Some(i) = SIGNALS.iter().position(|&s| s == signal) else {
        return;
    };
    let previous = PREVIOUS[i].load(Ordering::SeqCst);
    if previous != libc::SIG_DFL && previous != libc::SIG_IGN && previous != 0 {
        // SAFETY: a plain handler (installed without SA_SIGINFO, checked in `install`), called
        // as the kernel would have; it is async-signal-safe as any handler must be.
        let handler: extern "C" fn(libc::c_int) = unsafe { std::mem::transmute(previous) };
        handler(signal);
    }
}

/// Installs the handler once (every binary does, first thing); iceoryx2's own is set up first,
/// so that it does not replace ours later.
pub fn install() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // Creates iceoryx2's signal handler, which registers itself on first use.
        let _ = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
        for (i, &signal) in SIGNALS.iter().enumerate() {
            // SAFETY: sigaction with zeroed structs and a valid handler; nothing else in this
            // process changes these signals' handlers concurrently at start.
            unsafe {
                let mut action: libc::sigaction = std::mem::zeroed();
                action.sa_sigaction = on_stop as *const () as libc::sighandler_t;
                libc::sigemptyset(&mut action.sa_mask);
                let mut old: libc::sigaction = std::mem::zeroed();
                if libc::sigaction(signal, &action, &mut old) == 0
                    && old.sa_flags & libc::SA_SIGINFO == 0
                {
                    PREVIOUS[i].store(old.sa_sigaction, Ordering::SeqCst);
                }
            }
        }
    });
}

/// A SIGINT or SIGTERM arrived since the process started.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

/// Whether a SIGINT or SIGTERM arrived since the last call: one wake-up per signal.
pub fn take_wake() -> bool {
    WAKE.swap(false, Ordering::SeqCst)
}
