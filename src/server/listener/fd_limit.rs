//! `--max-connections` kept under the process's open-file limit: a connection is a
//! descriptor, and so are the store, the weight files, a detector download and the
//! runtime's own. Past the limit `accept` fails with EMFILE and nobody gets in.

/// Descriptors left for everything but connections: at least this many, or an eighth of
/// the limit when that is more.
const RESERVED_MIN: u64 = 32;

/// The soft RLIMIT_NOFILE, None where there is none to read.
pub fn open_file_limit() -> Option<u64> {
    #[cfg(unix)]
    {
        let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit only writes the struct it is given.
        let rc = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) };
        // rlim_t is u64 on Linux, not on every unix.
        #[allow(clippy::unnecessary_cast)]
        let soft = limit.rlim_cur as u64;
        (rc == 0 && limit.rlim_cur != libc::RLIM_INFINITY).then_some(soft)
    }
    #[cfg(not(unix))]
    {
        None
    }
}

/// The connection cap for `requested` under an open-file limit of `limit`.
pub fn cap_under(requested: usize, limit: Option<u64>) -> usize {
    let requested = requested.max(1);
    let Some(limit) = limit else { return requested };
    let room = limit.saturating_sub(RESERVED_MIN.max(limit / 8)).max(1);
    requested.min(usize::try_from(room).unwrap_or(usize::MAX))
}

/// The cap this process can keep, logged when it is below what was asked.
pub fn connection_cap(requested: usize) -> usize {
    let limit = open_file_limit();
    let cap = cap_under(requested, limit);
    if cap < requested {
        tracing::warn!(
            requested,
            max_connections = cap,
            open_file_limit = limit,
            "--max-connections lowered to stay under the open-file limit (ulimit -n)"
        );
    }
    cap
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cap_leaves_room_under_the_limit() {
        assert_eq!(cap_under(512, Some(128)), 96);
        assert_eq!(cap_under(512, Some(1024)), 512);
        assert_eq!(cap_under(2000, Some(1024)), 896);
        assert_eq!(cap_under(512, None), 512);
        assert_eq!(cap_under(512, Some(10)), 1, "a tiny limit still serves one at a time");
        assert_eq!(cap_under(0, Some(1024)), 1);
    }
}
