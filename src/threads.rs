//! The CPU thread defaults of dmpel's programs.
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

/// Sets `RAYON_NUM_THREADS` to candle's own default thread count unless the user set it,
/// so every matrix product gets the same count without looking it up. candle 0.11 asks
/// for the count on every matrix product, and without the variable it counts the
/// physical cores by reading and parsing `/proc/cpuinfo` (`num_cpus`) each time: about
/// 10% of a `cpu`-preset training step went to the kernel formatting that file, and the
/// policy's acting step (small products) was about 3× slower (README, "Thread pools").
/// Applied first thing by `dmpel-learn`, `dmpel-data`, the benchmarks and the Python
/// module; the count (and so every result) is the one candle would use. Returns the
/// value in effect.
pub fn pin_matmul_threads() -> String {
    match std::env::var_os("RAYON_NUM_THREADS") {
        Some(v) => v.to_string_lossy().into_owned(),
        None => {
            let n = candle_core::utils::get_num_threads().to_string();
            // Called before any other thread of ours exists (and before rayon's pool).
            std::env::set_var("RAYON_NUM_THREADS", &n);
            n
        }
    }
}
