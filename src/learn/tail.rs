//! TAIL as the paper defines it (`tail-paper`; Liu et al. 2024, the paper's appendix
//! "Baselines"): every task gets its own LoRA set in the image and text paths and the
//! temporal transformer ([`ADAPTED`], one-hot at the task id, as `tail`), and its own
//! full copy of the state encoder, the fusion module and the action head ([`COPIED`]),
//! fine-tuned from the pretrained weights. `tail` instead adapts those three with LoRA
//! sets too.
//!
//! The copies: one file per task, `<run>/tail/copy-KK.safetensors`, holding every tensor
//! of the three sub-modules under its policy name. Task i is evaluated with copy i
//! ([`TaskCopies`]): TAIL needs the task id at evaluation. A checkpoint of the task in
//! training (an epoch, before its copy is written) is its own copy for its slot.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;

use super::policy::{FUSION, HEAD, STATE, SUBMODULES, TEMPORAL, TEXT, VISION};
use super::{shape_err, LearnError, Result};

/// Sub-modules with a full copy per task.
pub const COPIED: [usize; 3] = [STATE, FUSION, HEAD];
/// Sub-modules with a LoRA set per task.
pub const ADAPTED: [usize; 3] = [VISION, TEXT, TEMPORAL];

/// Task `k`'s copy in run folder `run`.
pub fn copy_path(run: &Path, k: usize) -> PathBuf {
    run.join("tail").join(format!("copy-{k:02}.safetensors"))
}

/// The vars of the copied sub-modules (every tensor named `state.…`, `fusion.…`,
/// `head.…`), sorted by name.
pub fn copied_vars(vm: &VarMap) -> Result<Vec<(String, Var)>> {
    let data = vm.data().lock().map_err(|_| shape_err("tail", "var map lock poisoned"))?;
    let copied = |n: &str| COPIED.iter().any(|&g| n.split('.').next() == Some(SUBMODULES[g]));
    let mut v: Vec<(String, Var)> =
        data.iter().filter(|(n, _)| copied(n)).map(|(n, v)| (n.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// Sets every var of `named` from `tensors` (by name, same shape); `what` names the source.
pub fn set_vars(named: &[(String, Var)], tensors: &HashMap<String, Tensor>, what: &Path) -> Result<()> {
    for (name, var) in named {
        let t = tensors
            .get(name)
            .ok_or_else(|| LearnError::File { path: what.to_path_buf(), msg: format!("no tensor `{name}`") })?;
        if t.dims() != var.dims() {
            return Err(LearnError::File {
                path: what.to_path_buf(),
                msg: format!("`{name}` is {:?}, the policy's is {:?}", t.dims(), var.dims()),
            });
        }
        var.set(&t.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// Writes the current values of `named` as one task's copy (temporary file, then rename).
pub fn write_copy(named: &[(String, Var)], path: &Path) -> Result<()> {
    let ferr = |msg: String| LearnError::File { path: path.to_path_buf(), msg };
    let tensors: HashMap<String, Tensor> =
        named.iter().map(|(n, v)| Ok((n.clone(), v.as_tensor().detach().copy()?))).collect::<Result<_>>()?;
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| ferr(format!("cannot create {}: {e}", dir.display())))?;
    let tmp = path.with_extension("tmp");
    candle_core::safetensors::save(&tensors, &tmp).map_err(|e| ferr(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| ferr(format!("cannot rename into place: {e}")))?;
    Ok(())
}

/// Every task's copy, to set the policy's copied sub-modules to the one of a slot.
pub struct TaskCopies {
    named: Vec<(String, Var)>,
    copies: Vec<HashMap<String, Tensor>>,
    paths: Vec<PathBuf>,
    /// The checkpoint's own values (slots past the copies, up to `last`).
    own: HashMap<String, Tensor>,
    last: usize,
}

impl TaskCopies {
    /// Reads the copies of tasks 0, 1, … from `paths` for the vars `named` (from
    /// [`copied_vars`], holding the checkpoint's values; `last` = its slot): each file must
    /// hold exactly those tensors, of their shapes.
    pub fn read(paths: &[PathBuf], named: &[(String, Var)], last: usize) -> Result<Self> {
        let mut copies = Vec::new();
        for path in paths {
            let ferr = |msg: String| LearnError::File { path: path.clone(), msg };
            let t = candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| ferr(e.to_string()))?;
            if t.len() != named.len() {
                return Err(ferr(format!("{} tensors, the policy copies {}", t.len(), named.len())));
            }
            for (name, var) in named {
                match t.get(name) {
                    Some(x) if x.dims() == var.dims() => {}
                    Some(x) => {
                        return Err(ferr(format!("`{name}` is {:?}, the policy's is {:?}", x.dims(), var.dims())))
                    }
                    None => return Err(ferr(format!("no tensor `{name}`"))),
                }
            }
            let dev = named.first().map(|(_, v)| v.device().clone()).unwrap_or(Device::Cpu);
            copies.push(t.into_iter().map(|(k, v)| Ok((k, v.to_device(&dev)?))).collect::<Result<_>>()?);
        }
        let own = named.iter().map(|(n, v)| Ok((n.clone(), v.as_tensor().detach().copy()?))).collect::<Result<_>>()?;
        Ok(TaskCopies { named: named.to_vec(), copies, paths: paths.to_vec(), own, last })
    }

    /// Sets the copied sub-modules to task `slot`'s copy.
    pub fn select(&self, slot: usize) -> Result<()> {
        if slot > self.last {
            return Err(shape_err("tail", format!("task slot {slot}: the checkpoint has tasks 0..={}", self.last)));
        }
        match (self.copies.get(slot), self.paths.get(slot)) {
            (Some(copy), Some(path)) => set_vars(&self.named, copy, path),
            _ => set_vars(&self.named, &self.own, Path::new("the checkpoint")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarBuilder;

    fn vals(v: &Var) -> Vec<f32> {
        v.as_tensor().flatten_all().expect("flat").to_vec1().expect("vec")
    }

    #[test]
    fn copies_round_trip_and_select_by_slot() {
        let dir = tempfile::tempdir().expect("tmp");
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        for name in ["state.joint.weight", "head.out.bias", "temporal.pos", "fusion.l1.weight"] {
            vb.get(2, name).expect("var");
        }
        let named = copied_vars(&vm).expect("copied");
        let names: Vec<&str> = named.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["fusion.l1.weight", "head.out.bias", "state.joint.weight"]);
        let paths = [copy_path(dir.path(), 0), copy_path(dir.path(), 1)];
        for (k, path) in paths.iter().enumerate() {
            for (_, v) in &named {
                v.set(&Tensor::new(&[k as f32, 10.0 + k as f32], &Device::Cpu).expect("t")).expect("set");
            }
            write_copy(&named, path).expect("write");
        }
        // the checkpoint of task 2 in training: its own values for slot 2
        for (_, v) in &named {
            v.set(&Tensor::new(&[2f32, 12.0], &Device::Cpu).expect("t")).expect("set");
        }
        let copies = TaskCopies::read(&paths, &named, 2).expect("read");
        copies.select(0).expect("slot 0");
        assert!(named.iter().all(|(_, v)| vals(v) == [0.0, 10.0]));
        copies.select(1).expect("slot 1");
        assert!(named.iter().all(|(_, v)| vals(v) == [1.0, 11.0]));
        copies.select(2).expect("slot 2");
        assert!(named.iter().all(|(_, v)| vals(v) == [2.0, 12.0]));
        assert!(copies.select(3).is_err());
        let msg = TaskCopies::read(&paths, &named[..2], 2).err().expect("other tensors").to_string();
        assert!(msg.contains("copy-00.safetensors") && msg.contains("3 tensors"), "{msg}");
    }
}
