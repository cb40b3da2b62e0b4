//! dmpel: lifelong robot learning (DMPEL and baselines) on LIBERO and LeRobot data
//! stored as MCAP. See ARCHITECTURE.md for the map of modules.

pub mod alloc;
pub mod atomic;
pub mod check;
pub mod convert;
pub mod embed;
pub mod format;
pub mod hash;
pub mod learn;
pub mod lerobot;
pub mod libero;
pub mod metrics;
pub mod ops;
pub mod report;
pub mod results;
pub mod rng;
pub mod threads;

/// The memory allocator every dmpel program installs (`#[global_allocator] static A:
/// dmpel::Allocator = dmpel::Allocator;` in each binary, benchmark and the Python module):
/// mimalloc. With glibc's malloc the learner's tensor buffers go back to the kernel when
/// freed and are page-faulted (and zeroed) back on the next step; `cargo bench --bench
/// learn` spent about a fifth of its time there (README, "Benchmarks").
pub use mimalloc::MiMalloc as Allocator;
