//! dmpel: lifelong robot learning (DMPEL and baselines) on LIBERO and LeRobot data
//! stored as MCAP. See ARCHITECTURE.md for the map of modules.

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
