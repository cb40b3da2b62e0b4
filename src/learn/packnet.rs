//! PackNet (Mallya & Lazebnik 2018; the paper's baseline, METHOD.md §8): full
//! fine-tuning in which every weight element belongs to at most one task.
//!
//! - Task K trains the still-free elements of every masked tensor; elements owned by
//!   earlier tasks keep their values bit for bit ([`super::train::ElementMask`]).
//! - After task K, per tensor: the `keep` (the paper: 25%) largest-magnitude free
//!   elements become task K's, the other free ones are set to 0 and stay free for later
//!   tasks; the kept set is then retrained briefly (every other element fixed) and frozen.
//! - Masked tensors are the policy's tensors of rank ≥ 2 (weight matrices, position and
//!   token-kind embeddings). Biases and norm parameters (rank 1) are shared by every
//!   task, so no mask can give them to one: [`Shared`] says who trains them. By default
//!   the first task does, with its weights (PackNet trains the whole network on its
//!   first task), and they are fixed from then on; `Shared::Frozen` keeps the
//!   pretrained values (`train_bias = train_bn = False` throughout).
//! - Task i is evaluated with the elements owned by tasks ≤ i, every other element 0
//!   ([`SlotWeights`]): PackNet needs the task id at evaluation, like TAIL. A checkpoint
//!   of the task in training (an epoch before its pruning, slot = the number of masks)
//!   also keeps its free elements.
//!
//! Masks: one file per task, `<run>/packnet/mask-KK.bin`, bit-packed:
//!
//! ```text
//! "DMPELPNM"   8 bytes
//! version      u32 LE (1)
//! task         u32 LE
//! header       u32 LE length, then JSON [{"name": …, "shape": […]}, …] (sorted by name)
//! bits         per tensor in header order, ⌈n/8⌉ bytes: bit e%8 of byte e/8 set when
//!              element e (row-major) is the task's
//! ```

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::train::ElementMask;
use super::{shape_err, LearnError, Result};

const MAGIC: &[u8; 8] = b"DMPELPNM";
const VERSION: u32 = 1;
/// The owner of an element no task has taken.
const FREE: u16 = u16::MAX;

/// The paper's share of a task's free elements that it keeps.
pub const KEEP: f64 = 0.25;

/// Task `k`'s mask file in run folder `run`.
pub fn mask_path(run: &Path, k: usize) -> PathBuf {
    run.join("packnet").join(format!("mask-{k:02}.bin"))
}

/// The tensors PackNet masks: every var of `vm` of rank ≥ 2, sorted by name.
pub fn masked_vars(vm: &VarMap) -> Result<Vec<(String, Var)>> {
    let data = vm.data().lock().map_err(|_| shape_err("packnet", "var map lock poisoned"))?;
    let mut v: Vec<(String, Var)> =
        data.iter().filter(|(_, v)| v.rank() >= 2).map(|(n, v)| (n.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// Who trains the parameters no mask splits (rank < 2: biases, norm gains and shifts),
/// which every task shares.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Shared {
    /// The first task, with its free weights and in its retraining; fixed after it.
    FirstTask,
    /// No task: they keep the pretrained values.
    Frozen,
}

impl Shared {
    /// Whether the task at position `slot` trains the shared parameters.
    pub fn trains(self, slot: usize) -> bool {
        self == Shared::FirstTask && slot == 0
    }
}

/// The parameters every task shares: every var of `vm` of rank < 2, sorted by name.
pub fn shared_vars(vm: &VarMap) -> Result<Vec<(String, Var)>> {
    let data = vm.data().lock().map_err(|_| shape_err("packnet", "var map lock poisoned"))?;
    let mut v: Vec<(String, Var)> =
        data.iter().filter(|(_, v)| v.rank() < 2).map(|(n, v)| (n.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// Which elements a training phase trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Trains {
    /// The still-free elements (a task's training).
    Free,
    /// The elements of task k (its retraining after pruning).
    Owned(usize),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct TensorEntry {
    name: String,
    shape: Vec<usize>,
}

/// The owner of every element of every masked tensor.
#[derive(Clone, Debug)]
pub struct PackNet {
    tensors: Vec<TensorEntry>,
    /// Per tensor, per element: the owning task, or [`FREE`].
    owner: Vec<Vec<u16>>,
    tasks: usize,
}

impl PackNet {
    /// Every element of `named` (from [`masked_vars`]) free.
    pub fn new(named: &[(String, Var)]) -> Self {
        let tensors: Vec<TensorEntry> =
            named.iter().map(|(n, v)| TensorEntry { name: n.clone(), shape: v.dims().to_vec() }).collect();
        let owner = tensors.iter().map(|t| vec![FREE; t.shape.iter().product()]).collect();
        PackNet { tensors, owner, tasks: 0 }
    }

    /// Tasks that own elements (pruned so far).
    pub fn tasks(&self) -> usize {
        self.tasks
    }

    /// Elements no task owns.
    pub fn free(&self) -> usize {
        self.owner.iter().flatten().filter(|&&o| o == FREE).count()
    }

    /// Elements task `k` owns.
    pub fn owned(&self, k: usize) -> usize {
        self.owner.iter().flatten().filter(|&&o| usize::from(o) == k).count()
    }

    /// Every masked element.
    pub fn elements(&self) -> usize {
        self.owner.iter().map(Vec::len).sum()
    }

    /// Bytes of one task's mask file.
    pub fn file_bytes(&self) -> Result<usize> {
        let header = serde_json::to_vec(&self.tensors).map_err(|e| shape_err("packnet", e.to_string()))?;
        Ok(MAGIC.len() + 12 + header.len() + self.owner.iter().map(|o| o.len().div_ceil(8)).sum::<usize>())
    }

    fn check(&self, named: &[(String, Var)]) -> Result<()> {
        let same = named.len() == self.tensors.len()
            && named.iter().zip(&self.tensors).all(|((n, v), t)| *n == t.name && v.dims() == t.shape.as_slice());
        if same {
            Ok(())
        } else {
            Err(shape_err("packnet", "the masks were made for other tensors than the policy's"))
        }
    }

    /// u8 masks (1 = the element is in) of every tensor, from `pick(owner)`.
    fn masks(&self, named: &[(String, Var)], pick: impl Fn(u16) -> bool) -> Result<Vec<Tensor>> {
        self.check(named)?;
        named
            .iter()
            .zip(&self.owner)
            .map(|((_, v), o)| {
                let m: Vec<u8> = o.iter().map(|&x| u8::from(pick(x))).collect();
                Ok(Tensor::from_vec(m, v.dims(), v.device())?)
            })
            .collect()
    }

    /// The trainer's element masks for a phase (every var of `named` is stepped).
    pub fn element_masks(&self, named: &[(String, Var)], trains: Trains) -> Result<Vec<ElementMask>> {
        let pick = |o: u16| match trains {
            Trains::Free => o == FREE,
            Trains::Owned(k) => o != FREE && usize::from(o) == k,
        };
        let masks = self.masks(named, pick)?;
        named.iter().zip(masks).map(|((_, v), m)| Ok(ElementMask::new(v.clone(), m)?)).collect()
    }

    /// Ends a task: in every tensor the `keep` share (rounded) of the free elements with
    /// the largest magnitude (ties: the lower index) become the next task's; the other
    /// free elements are set to 0. Returns the number of elements kept.
    pub fn prune(&mut self, named: &[(String, Var)], keep: f64) -> Result<usize> {
        self.check(named)?;
        if !(0.0..=1.0).contains(&keep) {
            return Err(shape_err("packnet prune", format!("keep {keep} is not a share in [0, 1]")));
        }
        let task = u16::try_from(self.tasks)
            .ok()
            .filter(|&t| t != FREE)
            .ok_or_else(|| shape_err("packnet prune", format!("{} tasks is more than masks hold", self.tasks)))?;
        let mut kept = 0;
        for ((_, var), owner) in named.iter().zip(&mut self.owner) {
            let mut w: Vec<f32> = var.as_tensor().to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            let mut free: Vec<usize> = (0..w.len()).filter(|&e| owner[e] == FREE).collect();
            free.sort_by(|&a, &b| w[b].abs().total_cmp(&w[a].abs()).then(a.cmp(&b)));
            let n = (keep * free.len() as f64).round() as usize;
            for (i, &e) in free.iter().enumerate() {
                if i < n {
                    owner[e] = task;
                } else {
                    w[e] = 0.0;
                }
            }
            kept += n;
            var.set(&Tensor::from_vec(w, var.dims(), var.device())?.to_dtype(var.dtype())?)?;
        }
        self.tasks += 1;
        Ok(kept)
    }

    /// `tensor` (the full values of masked tensor `index`) as task `slot` sees it.
    fn view(&self, index: usize, tensor: &Tensor, slot: usize) -> Result<Tensor> {
        let o = &self.owner[index];
        let m: Vec<u8> =
            o.iter().map(|&x| u8::from(if x == FREE { slot >= self.tasks } else { usize::from(x) <= slot })).collect();
        let m = Tensor::from_vec(m, tensor.dims(), tensor.device())?;
        Ok(m.where_cond(tensor, &tensor.zeros_like()?)?)
    }

    /// Writes task `k`'s mask (temporary file, then rename).
    pub fn write_task(&self, k: usize, path: &Path) -> Result<()> {
        let ferr = |msg: String| LearnError::File { path: path.to_path_buf(), msg };
        if k >= self.tasks {
            return Err(ferr(format!("task {k} has no mask yet ({} pruned)", self.tasks)));
        }
        let header = serde_json::to_vec(&self.tensors).map_err(|e| ferr(e.to_string()))?;
        let mut out = Vec::with_capacity(self.file_bytes()?);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        out.extend_from_slice(&(k as u32).to_le_bytes());
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(&header);
        for o in &self.owner {
            let mut bytes = vec![0u8; o.len().div_ceil(8)];
            for (e, _) in o.iter().enumerate().filter(|(_, &x)| usize::from(x) == k) {
                bytes[e / 8] |= 1 << (e % 8);
            }
            out.extend_from_slice(&bytes);
        }
        let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        std::fs::create_dir_all(dir).map_err(|e| ferr(format!("cannot create {}: {e}", dir.display())))?;
        crate::atomic::write_atomic(path, &out).map_err(|e| ferr(format!("cannot write: {e}")))?;
        Ok(())
    }

    /// Reads the masks of tasks 0, 1, … from `paths` (in task order) for the tensors
    /// `named`: each file must name those tensors and its task, and no element may
    /// belong to two tasks.
    pub fn read(paths: &[PathBuf], named: &[(String, Var)]) -> Result<Self> {
        let mut p = PackNet::new(named);
        for (k, path) in paths.iter().enumerate() {
            let ferr = |msg: String| LearnError::File { path: path.clone(), msg };
            let bytes = std::fs::read(path).map_err(|e| ferr(format!("cannot read: {e}")))?;
            let u32_at = |at: usize| -> Result<u32> {
                let b = bytes.get(at..at + 4).ok_or_else(|| ferr("truncated header".into()))?;
                Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            };
            if bytes.get(..MAGIC.len()) != Some(MAGIC.as_slice()) {
                return Err(ferr("not a PackNet mask file".into()));
            }
            let version = u32_at(8)?;
            if version != VERSION {
                return Err(ferr(format!("mask format version {version}, expected {VERSION}")));
            }
            let task = u32_at(12)? as usize;
            if task != k {
                return Err(ferr(format!("holds the mask of task {task}, expected task {k}")));
            }
            let len = u32_at(16)? as usize;
            let header = bytes.get(20..20 + len).ok_or_else(|| ferr("truncated header".into()))?;
            let tensors: Vec<TensorEntry> =
                serde_json::from_slice(header).map_err(|e| ferr(format!("header is not JSON: {e}")))?;
            if tensors != p.tensors {
                return Err(ferr("its tensors (names, shapes) are not the policy's".into()));
            }
            let mut at = 20 + len;
            for (t, o) in p.tensors.iter().zip(&mut p.owner) {
                let n = o.len().div_ceil(8);
                let bits = bytes.get(at..at + n).ok_or_else(|| ferr(format!("truncated in `{}`", t.name)))?;
                for (e, owner) in o.iter_mut().enumerate() {
                    if bits[e / 8] >> (e % 8) & 1 == 1 {
                        if *owner != FREE {
                            return Err(ferr(format!("`{}` element {e} already belongs to task {owner}", t.name)));
                        }
                        *owner = k as u16;
                    }
                }
                at += n;
            }
            if at != bytes.len() {
                return Err(ferr(format!("{} bytes after the last tensor", bytes.len() - at)));
            }
            p.tasks = k + 1;
        }
        Ok(p)
    }
}

/// A checkpoint's masked weights as any task up to `last` sees them: the full values,
/// and the owners to select them by.
pub struct SlotWeights {
    pack: PackNet,
    full: Vec<(Var, Tensor)>,
    last: usize,
}

impl SlotWeights {
    /// `named` from [`masked_vars`], holding the checkpoint's values; `last` = the
    /// checkpoint's slot.
    pub fn new(pack: PackNet, named: &[(String, Var)], last: usize) -> Result<Self> {
        pack.check(named)?;
        let full =
            named.iter().map(|(_, v)| Ok((v.clone(), v.as_tensor().detach().copy()?))).collect::<Result<Vec<_>>>()?;
        Ok(SlotWeights { pack, full, last })
    }

    /// Sets the vars to what task `slot` sees.
    pub fn select(&self, slot: usize) -> Result<()> {
        if slot > self.last {
            return Err(shape_err("packnet", format!("task slot {slot}: the checkpoint has tasks 0..={}", self.last)));
        }
        for (i, (var, full)) in self.full.iter().enumerate() {
            var.set(&self.pack.view(i, full, slot)?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn var(v: &[f32], shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).expect("t")).expect("var")
    }

    fn vals(v: &Var) -> Vec<f32> {
        v.as_tensor().flatten_all().expect("flat").to_vec1().expect("vec")
    }

    fn named() -> Vec<(String, Var)> {
        vec![
            ("a.weight".into(), var(&[0.5, -3.0, 1.0, 2.0, -0.1, 0.2, 4.0, -0.3], &[2, 4])),
            ("b.weight".into(), var(&[1.0, -1.0, 2.0, 0.0], &[2, 2])),
        ]
    }

    #[test]
    fn prune_keeps_the_largest_free_magnitudes_and_zeroes_the_rest() {
        let n = named();
        let mut p = PackNet::new(&n);
        assert_eq!((p.elements(), p.free(), p.tasks()), (12, 12, 0));
        // 25% of 8 = 2 (4.0, -3.0); of 4 = 1 (2.0)
        assert_eq!(p.prune(&n, KEEP).expect("prune"), 3);
        assert_eq!(vals(&n[0].1), [0.0, -3.0, 0.0, 0.0, 0.0, 0.0, 4.0, 0.0]);
        assert_eq!(vals(&n[1].1), [0.0, 0.0, 2.0, 0.0]);
        assert_eq!((p.owned(0), p.free()), (3, 9));
        // task 1 gets 25% of the 6 and 3 free ones: round(1.5) = 2, round(0.75) = 1; ties: lower index
        n[0].1
            .set(&Tensor::new(&[[1f32, -3.0, 1.0, -1.0], [0.5, 0.5, 4.0, 0.5]], &Device::Cpu).expect("t"))
            .expect("s");
        n[1].1.set(&Tensor::new(&[[0.5f32, 0.5], [2.0, 0.5]], &Device::Cpu).expect("t")).expect("set");
        assert_eq!(p.prune(&n, KEEP).expect("prune"), 3);
        assert_eq!(vals(&n[0].1), [1.0, -3.0, 1.0, 0.0, 0.0, 0.0, 4.0, 0.0]);
        assert_eq!(vals(&n[1].1), [0.5, 0.0, 2.0, 0.0]);
        assert_eq!((p.owned(0), p.owned(1), p.free(), p.tasks()), (3, 3, 6, 2));
        assert!(p.prune(&n, 1.5).is_err());
        assert!(p.prune(&n[..1], KEEP).is_err());
    }

    #[test]
    fn element_masks_train_only_their_phase() {
        let n = named();
        let mut p = PackNet::new(&n);
        p.prune(&n, KEEP).expect("prune");
        let free: usize = p.element_masks(&n, Trains::Free).expect("m").iter().map(|m| m.count().expect("count")).sum();
        let owned: usize =
            p.element_masks(&n, Trains::Owned(0)).expect("m").iter().map(|m| m.count().expect("count")).sum();
        assert_eq!((free, owned), (9, 3));
    }

    #[test]
    fn files_round_trip_and_slots_see_their_weights() {
        let dir = tempfile::tempdir().expect("tmp");
        let n = named();
        let mut p = PackNet::new(&n);
        p.prune(&n, KEEP).expect("prune");
        let after0: Vec<Vec<f32>> = n.iter().map(|(_, v)| vals(v)).collect();
        // task 1 trains the free elements (owned ones unchanged), keeps half of them
        n[0].1.set(&Tensor::new(&[[1f32, -3.0, 2.0, 3.0], [4.0, 5.0, 4.0, 6.0]], &Device::Cpu).expect("t")).expect("s");
        n[1].1.set(&Tensor::new(&[[1f32, 2.0], [2.0, 3.0]], &Device::Cpu).expect("t")).expect("set");
        p.prune(&n, 0.5).expect("prune");
        let paths = [mask_path(dir.path(), 0), mask_path(dir.path(), 1)];
        for (k, path) in paths.iter().enumerate() {
            p.write_task(k, path).expect("write");
            assert_eq!(std::fs::metadata(path).expect("meta").len() as usize, p.file_bytes().expect("bytes"));
        }
        let back = PackNet::read(&paths, &n).expect("read");
        assert_eq!(back.owner, p.owner);
        assert_eq!(back.tasks(), 2);
        // slot 0 sees exactly the weights after task 0 (owned by 0, the rest 0), slot 1 all
        let w = SlotWeights::new(back, &n, 1).expect("slots");
        let full: Vec<Vec<f32>> = n.iter().map(|(_, v)| vals(v)).collect();
        w.select(0).expect("slot 0");
        assert_eq!(n.iter().map(|(_, v)| vals(v)).collect::<Vec<_>>(), after0);
        w.select(1).expect("slot 1");
        assert_eq!(n.iter().map(|(_, v)| vals(v)).collect::<Vec<_>>(), full);
        assert!(w.select(2).is_err());
        // bad files: wrong order, another policy's tensors, truncated, overlapping
        let msg = PackNet::read(&[paths[1].clone()], &n).expect_err("order").to_string();
        assert!(msg.contains("mask-01.bin") && msg.contains("expected task 0"), "{msg}");
        let msg = PackNet::read(&paths[..1], &n[..1]).expect_err("tensors").to_string();
        assert!(msg.contains("not the policy's"), "{msg}");
        let bytes = std::fs::read(&paths[0]).expect("read");
        let cut = dir.path().join("cut.bin");
        std::fs::write(&cut, &bytes[..bytes.len() - 1]).expect("write");
        assert!(PackNet::read(&[cut], &n).expect_err("cut").to_string().contains("truncated"));
        let mut p2 = PackNet::new(&n);
        p2.prune(&n, 1.0).expect("prune");
        let all = dir.path().join("all.bin");
        p2.write_task(0, &all).expect("write");
        let mut twice = std::fs::read(&all).expect("read");
        twice[12] = 1; // claims task 1 with every element: overlaps task 0
        let dup = dir.path().join("dup.bin");
        std::fs::write(&dup, &twice).expect("write");
        assert!(PackNet::read(&[all, dup], &n).expect_err("overlap").to_string().contains("already belongs"));
    }
}
