//! MuJoCo's log messages, routed into this process's tracing log.

/// Routes MuJoCo's messages (its warnings, e.g. of an unstable simulation or a deprecated model
/// attribute) into this process's log instead of MUJOCO_LOG.TXT in the working directory.
///
/// # Safety
/// Call it first in `main`, before any thread exists or any model is loaded: it writes MuJoCo's
/// global log handler.
pub unsafe fn route_mujoco_log() {
    use mujoco_rs::wrappers::mj_logging::{MjLogMessage, MjtLogLevel};
    fn handler(m: &MjLogMessage) {
        // MuJoCo formats its own text in ASCII; anything else is dropped rather than panicking
        // across the FFI boundary.
        let text = std::panic::catch_unwind(|| {
            let body = m.body().unwrap_or_default();
            format!(
                "{}{}{body}",
                m.subject(),
                if body.is_empty() { "" } else { ": " }
            )
        })
        .unwrap_or_else(|_| "(a message that is not UTF-8)".to_string());
        match m.level() {
            MjtLogLevel::mjLOG_ERROR => tracing::error!(target: "mujoco", "{text}"),
            // Gymnasium's own Humanoid models use a deprecated compiler attribute (settotalmass):
            // nothing a user can act on, so it is detail, not a warning on every actor's start.
            MjtLogLevel::mjLOG_WARNING if text.contains("is deprecated") => {
                tracing::debug!(target: "mujoco", "{text}")
            }
            MjtLogLevel::mjLOG_WARNING => tracing::warn!(target: "mujoco", "{text}"),
            // Its info messages are compile timings of every model load: debug detail here.
            MjtLogLevel::mjLOG_INFO | MjtLogLevel::mjLOG_DEBUG => {
                tracing::debug!(target: "mujoco", "{text}")
            }
        }
    }
    // SAFETY: the caller guarantees no other thread uses MuJoCo yet.
    unsafe { mujoco_rs::logging::set_log_handler(handler) }
}
