//! The CPU thread defaults of dmpel's learner.
//!
//! candle runs element-wise ops of 64K elements or more on a barrier pool of its own
//! (`CANDLE_NUM_THREADS`, falling back to `RAYON_NUM_THREADS`) whose workers spin between
//! ops, and matrix products on rayon's pool (`RAYON_NUM_THREADS`). On 2 cores, with other
//! work beside the learner (several runs, the simulator's workers), the spinning workers
//! take the cores from the ones doing the work: with three lifelong runs side by side an
//! epoch took about 30 s with candle's default pool and 3.2 s with a one-thread pool.
//! Alone on a quiet machine the one-thread pool costs nothing on the `cpu` preset and
//! up to about 11% on `paper` (README, "Thread pools").

/// Sets `CANDLE_NUM_THREADS=1` unless the user set it: the learner's default, applied by
/// `dmpel-learn` and by `benches/learn.rs` before any tensor op, so the benchmark times
/// what the program runs. Returns the value in effect.
pub fn apply_learner_default() -> String {
    match std::env::var_os("CANDLE_NUM_THREADS") {
        Some(v) => v.to_string_lossy().into_owned(),
        None => {
            // Called first thing in main, before any other thread exists.
            std::env::set_var("CANDLE_NUM_THREADS", "1");
            "1".to_string()
        }
    }
}
