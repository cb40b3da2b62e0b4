//! `dmpel_py._native`: the policy runtime ([`dmpel::learn::runtime::PolicyRuntime`]) as a Python
//! class, for closed-loop evaluation in LIBERO (`tools/dmpel-sim eval`).
//!
//! The Python package (`pysrc/dmpel_py`) checks numpy arrays and hands this module plain
//! buffers: images as `bytes` (H×W×3 u8, row-major), joint and gripper positions as lists. The
//! GIL is released while the runtime loads a checkpoint or computes an action, so the evaluation
//! loop's other threads keep running.

use std::path::Path;

use dmpel::learn::gmm::ActionChoice;
use dmpel::learn::runtime::{PolicyRuntime, RuntimeOptions};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

#[global_allocator]
static ALLOCATOR: dmpel::Allocator = dmpel::Allocator;

const JOINTS: usize = 7;
const GRIPPER: usize = 2;

fn runtime_err(e: anyhow::Error) -> PyErr {
    PyRuntimeError::new_err(format!("{e:#}"))
}

/// A loaded checkpoint and its episode state.
#[pyclass(module = "dmpel_py._native", name = "Policy")]
struct Policy {
    runtime: PolicyRuntime,
    checkpoint: String,
    action: ActionChoice,
}

#[pymethods]
impl Policy {
    #[new]
    #[pyo3(signature = (checkpoint_dir, t_syn = 1, top_k = None, action = "mode", seed = 0))]
    fn new(
        py: Python<'_>,
        checkpoint_dir: &str,
        t_syn: usize,
        top_k: Option<usize>,
        action: &str,
        seed: u64,
    ) -> PyResult<Self> {
        if t_syn == 0 {
            return Err(PyValueError::new_err("t_syn must be at least 1"));
        }
        if top_k == Some(0) {
            return Err(PyValueError::new_err("top_k must be at least 1"));
        }
        let action: ActionChoice = action.parse().map_err(PyValueError::new_err)?;
        let opts = RuntimeOptions { t_syn, top_k, action, seed, ..RuntimeOptions::default() };
        let runtime = py.detach(|| PolicyRuntime::load(Path::new(checkpoint_dir), opts)).map_err(runtime_err)?;
        Ok(Self { runtime, checkpoint: checkpoint_dir.to_string(), action })
    }

    /// Start an episode with the task instruction and the lifelong slot.
    fn reset(&mut self, instruction: &str, slot: usize) -> PyResult<()> {
        self.runtime.reset(instruction, slot).map_err(runtime_err)
    }

    /// One control step: two H×W×3 u8 images, 7 joint and 2 gripper positions; returns 7 floats.
    #[allow(clippy::too_many_arguments)]
    fn act(
        &mut self,
        py: Python<'_>,
        agentview: &[u8],
        eye_in_hand: &[u8],
        height: usize,
        width: usize,
        joint: Vec<f32>,
        gripper: Vec<f32>,
    ) -> PyResult<Vec<f32>> {
        let want = height * width * 3;
        for (name, buf) in [("agentview", agentview), ("eye_in_hand", eye_in_hand)] {
            if buf.len() != want {
                return Err(PyValueError::new_err(format!(
                    "{name} has {} bytes, expected {height}x{width}x3 = {want}",
                    buf.len()
                )));
            }
        }
        if joint.len() != JOINTS {
            return Err(PyValueError::new_err(format!("joint has {} values, expected {JOINTS}", joint.len())));
        }
        if gripper.len() != GRIPPER {
            return Err(PyValueError::new_err(format!("gripper has {} values, expected {GRIPPER}", gripper.len())));
        }
        let runtime = &mut self.runtime;
        let action =
            py.detach(|| runtime.act(agentview, eye_in_hand, height, width, &joint, &gripper)).map_err(runtime_err)?;
        Ok(action.to_vec())
    }

    /// Router coefficients of the last step, flattened (M, D) row-major; None without a router.
    fn last_coefficients(&self) -> Option<Vec<f32>> {
        self.runtime.last_coefficients()
    }

    /// The standardised router input of the last step (what training's batches hold as
    /// the router input; computed for every policy); None before an episode's first act().
    fn last_router_input(&self) -> Option<Vec<f32>> {
        self.runtime.last_router_input()
    }

    /// The policy's sub-module names (the rows of the router coefficients).
    #[getter]
    fn submodules(&self) -> Vec<String> {
        self.runtime.submodules()
    }

    /// How actions are read from the GMM: `mode`, `sample` or `gripper-sign`.
    #[getter]
    fn action(&self) -> &'static str {
        self.action.name()
    }

    fn __repr__(&self) -> String {
        format!("Policy({:?}, action={:?})", self.checkpoint, self.action.name())
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // the matrix products' thread count fixed once at import (dmpel::threads): without it
    // every product of the acting step re-reads /proc/cpuinfo
    dmpel::threads::pin_matmul_threads();
    m.add_class::<Policy>()?;
    Ok(())
}
