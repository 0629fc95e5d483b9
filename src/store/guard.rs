//! Panics that damaged stored bytes cause in code we do not own (the embedded database's
//! page parsing asserts and indexes; a replay of records that passed their checksum but
//! were written by a broken build), turned into typed errors. Our own decoding never
//! panics ([`crate::store::codec`], [`crate::store::keys`]); this is the net under the
//! database engine, so a damaged page costs the sessions stored in it, not the process.

use std::cell::Cell;
use std::panic::AssertUnwindSafe;
use std::sync::Once;

thread_local! {
    /// How many [`quietly`] calls are running on this thread.
    static QUIET: Cell<u32> = const { Cell::new(0) };
}

/// Runs `f`, turning a panic into `Err(its message)` without the panic hook printing it (a
/// damaged file must give one error line or one log line, not a backtrace). Panics on other
/// threads, and outside `quietly`, still reach the previous hook.
pub fn quietly<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if QUIET.with(|q| q.get()) == 0 {
                previous(info);
            }
        }));
    });
    QUIET.with(|q| q.set(q.get() + 1));
    let out = std::panic::catch_unwind(AssertUnwindSafe(f));
    QUIET.with(|q| q.set(q.get().saturating_sub(1)));
    out.map_err(|payload| {
        payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown failure".into())
    })
}

#[cfg(test)]
mod tests {
    use super::quietly;

    #[test]
    fn a_panic_becomes_its_message_and_nesting_keeps_the_hook_quiet() {
        assert_eq!(quietly(|| 7), Ok(7));
        assert_eq!(quietly(|| -> u8 { panic!("bad page") }), Err("bad page".to_string()));
        let inner = quietly(|| {
            let first = quietly(|| -> u8 { panic!("inner {}", 1) });
            // Still inside the outer call: this one must be quiet too.
            let second = quietly(|| -> u8 { panic!("inner 2") });
            (first, second)
        });
        assert_eq!(inner, Ok((Err("inner 1".into()), Err("inner 2".into()))));
    }
}
