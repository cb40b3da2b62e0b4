//! The allocator's settings for the learner.
//!
//! mimalloc (`dmpel::Allocator`) returns freed memory to the kernel after a delay
//! (`purge_delay`, 1 s in mimalloc 3). A training step frees and reallocates the same
//! large tensor buffers every step, so those pages were purged and page-faulted (and
//! zeroed) back in: a `paper`-preset `benches/learn` run took about 100,000 page faults
//! and 1.7 s of system time. With purging off it took about 800 and 1.0 s, and the step
//! was 6% faster (six alternating pairs, README "Benchmarks"). The cost is that the
//! process keeps its peak heap until it exits, which a training run reaches anyway.

use std::os::raw::{c_int, c_long};

/// `mi_option_purge_delay` in mimalloc's `mi_option_t` (the same index in mimalloc 2 and 3).
const MI_OPTION_PURGE_DELAY: c_int = 15;

#[allow(unsafe_code)]
mod ffi {
    use std::os::raw::{c_int, c_long};
    extern "C" {
        /// mimalloc's option setter (`mimalloc.h`), linked in with the allocator.
        pub fn mi_option_set(option: c_int, value: c_long);
    }
}

/// Turns mimalloc's purging of freed memory off for this process: the learner's
/// default, applied by `dmpel-learn` and `benches/learn.rs` first thing in `main`
/// (mimalloc's option setter is not thread-safe). `MIMALLOC_PURGE_DELAY` set by the user
/// wins. Returns the delay in effect, in ms (-1: never).
pub fn apply_learner_default() -> String {
    if let Some(v) = std::env::var_os("MIMALLOC_PURGE_DELAY") {
        return v.to_string_lossy().into_owned();
    }
    let never: c_long = -1;
    #[allow(unsafe_code)]
    // SAFETY: a plain setter of an integer option; called before other threads exist.
    unsafe {
        ffi::mi_option_set(MI_OPTION_PURGE_DELAY, never)
    };
    never.to_string()
}
