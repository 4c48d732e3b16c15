//! The exit code a child process (learner, actor, evaluator) ends with when a restart cannot cure
//! what stopped it, so its supervisor stops instead of restarting it into the same failure.

use std::io::ErrorKind;

/// The run dir (or another file the child must write) cannot be written for a reason that
/// outlives the process: no space left, a read-only filesystem, a quota. The child's last log
/// line says what and where; the orchestrator puts that line in its stop reason.
pub const INCURABLE: u8 = 4;

/// Whether `error`, or any error it was caused by, is an I/O failure no restart cures.
pub fn is_incurable(error: &(dyn std::error::Error + 'static)) -> bool {
    let mut next = Some(error);
    while let Some(e) = next {
        if let Some(io) = e.downcast_ref::<std::io::Error>()
            && matches!(
                io.kind(),
                ErrorKind::StorageFull | ErrorKind::ReadOnlyFilesystem | ErrorKind::QuotaExceeded
            )
        {
            return true;
        }
        next = e.source();
    }
    false
}

#[cfg(test)]
mod tests {
    use super::is_incurable;

    #[derive(Debug, thiserror::Error)]
    #[error("cannot write checkpoint")]
    struct Wrapped {
        source: std::io::Error,
    }

    #[test]
    fn a_full_or_read_only_disk_is_incurable_however_deep_it_is_wrapped() {
        for errno in [libc_enospc(), 30, 122] {
            let io = std::io::Error::from_raw_os_error(errno);
            let wrapped = Wrapped { source: io };
            assert!(is_incurable(&wrapped), "errno {errno}");
        }
        let other = Wrapped {
            source: std::io::Error::from_raw_os_error(5),
        };
        assert!(!is_incurable(&other), "EIO may pass");
        let refused = std::io::Error::from(std::io::ErrorKind::ConnectionRefused);
        assert!(!is_incurable(&refused));
    }

    /// ENOSPC on Linux.
    fn libc_enospc() -> i32 {
        28
    }
}
