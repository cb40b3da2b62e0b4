//! Online elastic weight consolidation (the EWC baseline, METHOD.md §8: γ = 0.9, λ = 5e4;
//! Schwarz et al. 2018's online form, as LIBERO's EWC).
//!
//! During task K, [`Ewc::accumulate`] sums the squared gradient of every parameter over
//! the task's batches (the empirical Fisher diagonal). At the end of the task,
//! [`Ewc::consolidate`] sets F ← γ·F_old + F_new / n_batches and θ* ← the current values.
//! While training later tasks, [`Ewc::penalty`] = λ/2 · Σ F·(θ − θ*)² is added to the
//! loss; it is differentiable with respect to the parameters (F and θ* are constants).
//!
//! State file: safetensors with `ewc.fisher.<name>` and `ewc.star.<name>` per parameter.
//! Only the consolidated state is saved, not the current task's running sums.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};

use super::{shape_err, LearnError, Result};

const FISHER: &str = "ewc.fisher.";
const STAR: &str = "ewc.star.";

#[derive(Clone, Debug)]
pub struct Ewc {
    pub gamma: f64,
    pub lambda: f64,
    /// Consolidated Fisher diagonal, per parameter name.
    fisher: BTreeMap<String, Tensor>,
    /// Parameter values at the end of the last consolidated task.
    star: BTreeMap<String, Tensor>,
    /// Summed squared gradients of the current task.
    running: BTreeMap<String, Tensor>,
}

impl Ewc {
    /// The paper's EWC baseline: `Ewc::new(0.9, 5e4)`.
    pub fn new(gamma: f64, lambda: f64) -> Self {
        Ewc { gamma, lambda, fisher: BTreeMap::new(), star: BTreeMap::new(), running: BTreeMap::new() }
    }

    /// Whether a task has been consolidated (the penalty is zero before).
    pub fn is_active(&self) -> bool {
        !self.fisher.is_empty()
    }

    pub fn fisher(&self, name: &str) -> Option<&Tensor> {
        self.fisher.get(name)
    }

    pub fn star(&self, name: &str) -> Option<&Tensor> {
        self.star.get(name)
    }

    /// Adds the squared gradient of each parameter in `grads` (one batch) to the current
    /// task's sums. Parameters without a gradient in `grads` contribute zero.
    pub fn accumulate(&mut self, grads: &GradStore, params: &[(String, Var)]) -> Result<()> {
        for (name, var) in params {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let sq = g.detach().sqr()?;
            let sum = match self.running.get(name) {
                Some(acc) => acc.add(&sq)?,
                None => sq,
            };
            self.running.insert(name.clone(), sum);
        }
        Ok(())
    }

    /// End of a task of `n_batches` batches: F ← γ·F_old + F_new / n_batches for every
    /// parameter (F_new = 0 for one that never had a gradient, F_old = 0 for a new one),
    /// θ* ← the parameters' current values; clears the running sums.
    pub fn consolidate(&mut self, params: &[(String, Var)], n_batches: usize) -> Result<()> {
        if n_batches == 0 {
            return Err(shape_err("ewc consolidate", "a task of 0 batches"));
        }
        let mut fisher = BTreeMap::new();
        let mut star = BTreeMap::new();
        for (name, var) in params {
            let theta = var.as_tensor().detach().copy()?;
            let new = match self.running.get(name) {
                Some(s) => (s / n_batches as f64)?,
                None => theta.zeros_like()?,
            };
            let f = match self.fisher.get(name) {
                Some(old) => {
                    if old.dims() != theta.dims() {
                        return Err(shape_err(
                            "ewc consolidate",
                            format!("{name}: Fisher is {:?}, the parameter is {:?}", old.dims(), theta.dims()),
                        ));
                    }
                    ((old * self.gamma)? + new)?
                }
                None => new,
            };
            fisher.insert(name.clone(), f);
            star.insert(name.clone(), theta);
        }
        self.fisher = fisher;
        self.star = star;
        self.running.clear();
        Ok(())
    }

    /// λ/2 · Σ F·(θ − θ*)² over the parameters that have a consolidated state: a scalar,
    /// differentiable with respect to the Vars (zero before the first consolidation).
    pub fn penalty(&self, params: &[(String, Var)]) -> Result<Tensor> {
        let first = params.first().ok_or_else(|| shape_err("ewc penalty", "no parameters"))?;
        let mut total = Tensor::zeros((), first.1.dtype(), first.1.device())?;
        for (name, var) in params {
            let (Some(f), Some(star)) = (self.fisher.get(name), self.star.get(name)) else { continue };
            let theta = var.as_tensor();
            if theta.dims() != star.dims() {
                return Err(shape_err(
                    "ewc penalty",
                    format!("{name}: consolidated as {:?}, the parameter is {:?}", star.dims(), theta.dims()),
                ));
            }
            let d = theta.sub(star)?;
            total = total.add(&(f * d.sqr()?)?.sum_all()?)?;
        }
        Ok((total * (self.lambda / 2.0))?)
    }

    /// Writes the consolidated state (temporary file, then rename).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let ferr = |msg: String| LearnError::File { path: path.to_path_buf(), msg };
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        for (name, f) in &self.fisher {
            tensors.insert(format!("{FISHER}{name}"), f.clone());
        }
        for (name, s) in &self.star {
            tensors.insert(format!("{STAR}{name}"), s.clone());
        }
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        // safetensors writes through a private temporary of its own: into a folder of ours.
        let tmp = crate::atomic::temp_dir(dir, ".dmpel-ewc-", ".tmp")
            .map_err(|e| ferr(format!("cannot create a temporary folder in {}: {e}", dir.display())))?;
        let staged = tmp.path().join("ewc.safetensors");
        candle_core::safetensors::save(&tensors, &staged).map_err(|e| ferr(e.to_string()))?;
        tmp.ordinary_modes().map_err(|e| ferr(e.to_string()))?;
        std::fs::rename(&staged, path).map_err(|e| ferr(e.to_string()))?;
        Ok(())
    }

    /// Reads a state written by [`Ewc::save`]: every tensor must be `ewc.fisher.<name>` or
    /// `ewc.star.<name>`, each name with both, of one shape.
    pub fn load(path: impl AsRef<Path>, gamma: f64, lambda: f64, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        let ferr = |msg: String| LearnError::File { path: path.to_path_buf(), msg };
        let tensors = candle_core::safetensors::load(path, device).map_err(|e| ferr(e.to_string()))?;
        let mut ewc = Ewc::new(gamma, lambda);
        for (key, t) in tensors {
            if let Some(name) = key.strip_prefix(FISHER) {
                ewc.fisher.insert(name.to_string(), t);
            } else if let Some(name) = key.strip_prefix(STAR) {
                ewc.star.insert(name.to_string(), t);
            } else {
                return Err(ferr(format!("tensor `{key}` is neither `{FISHER}<name>` nor `{STAR}<name>`")));
            }
        }
        for (name, f) in &ewc.fisher {
            let s = ewc.star.get(name).ok_or_else(|| ferr(format!("`{FISHER}{name}` has no `{STAR}{name}`")))?;
            if f.dims() != s.dims() || f.dtype() != s.dtype() {
                return Err(ferr(format!(
                    "`{FISHER}{name}` is {:?} {:?}, `{STAR}{name}` is {:?} {:?}",
                    f.dtype(),
                    f.dims(),
                    s.dtype(),
                    s.dims()
                )));
            }
        }
        if let Some(name) = ewc.star.keys().find(|n| !ewc.fisher.contains_key(*n)) {
            return Err(ferr(format!("`{STAR}{name}` has no `{FISHER}{name}`")));
        }
        Ok(ewc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;
    use candle_core::DType;

    fn var(v: &[f64], shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).expect("t")).expect("var")
    }

    fn vals(t: &Tensor) -> Vec<f64> {
        t.flatten_all().expect("flat").to_vec1::<f64>().expect("vec")
    }

    /// Gradients of loss = Σ w·p over both parameters (so grad p = w).
    fn grads_of(params: &[(String, Var)], weights: &[&[f64]]) -> GradStore {
        let mut loss = Tensor::zeros((), DType::F64, &Device::Cpu).expect("z");
        for ((_, p), w) in params.iter().zip(weights) {
            let w = Tensor::from_vec(w.to_vec(), p.shape(), &Device::Cpu).expect("w");
            loss = (loss + (p.as_tensor() * w).expect("m").sum_all().expect("s")).expect("a");
        }
        loss.backward().expect("backward")
    }

    #[test]
    fn consolidation_follows_the_online_formula() {
        let params = vec![("a".to_string(), var(&[1.0, 2.0], &[2])), ("b".to_string(), var(&[3.0], &[1]))];
        let mut ewc = Ewc::new(0.9, 5e4);
        // task 1: two batches, grads a = (1, 2) then (3, 0); b = 2 then 4
        ewc.accumulate(&grads_of(&params, &[&[1.0, 2.0], &[2.0]]), &params).expect("acc");
        ewc.accumulate(&grads_of(&params, &[&[3.0, 0.0], &[4.0]]), &params).expect("acc");
        ewc.consolidate(&params, 2).expect("consolidate");
        // F = (1 + 9, 4 + 0) / 2 = (5, 2); b: (4 + 16) / 2 = 10
        assert_eq!(vals(ewc.fisher("a").expect("a")), [5.0, 2.0]);
        assert_eq!(vals(ewc.fisher("b").expect("b")), [10.0]);
        assert_eq!(vals(ewc.star("a").expect("a")), [1.0, 2.0]);
        // θ* is a copy: moving the parameter does not move it
        params[0].1.set(&Tensor::new(&[1.5f64, 2.0], &Device::Cpu).expect("t")).expect("set");
        assert_eq!(vals(ewc.star("a").expect("a")), [1.0, 2.0]);
        // task 2: one batch, grads a = (2, 1), b none (only a in the store)
        let g = grads_of(&params[..1], &[&[2.0, 1.0]]);
        ewc.accumulate(&g, &params).expect("acc");
        ewc.consolidate(&params, 1).expect("consolidate");
        // F = 0.9·(5, 2) + (4, 1) = (8.5, 2.8); b = 0.9·10 + 0 = 9
        let fa = vals(ewc.fisher("a").expect("a"));
        assert!((fa[0] - 8.5).abs() < 1e-12 && (fa[1] - 2.8).abs() < 1e-12, "{fa:?}");
        assert!((vals(ewc.fisher("b").expect("b"))[0] - 9.0).abs() < 1e-12);
        assert_eq!(vals(ewc.star("a").expect("a")), [1.5, 2.0]);
        // penalty: λ/2 Σ F (θ − θ*)², here θ = θ* → 0; then move a by (1, −2)
        assert_eq!(ewc.penalty(&params).expect("p").to_scalar::<f64>().expect("s"), 0.0);
        params[0].1.set(&Tensor::new(&[2.5f64, 0.0], &Device::Cpu).expect("t")).expect("set");
        let p = ewc.penalty(&params).expect("p").to_scalar::<f64>().expect("s");
        let want = 5e4 / 2.0 * (8.5 * 1.0 + 2.8 * 4.0);
        assert!((p - want).abs() < 1e-6 * want, "{p} vs {want}");
        assert!(ewc.consolidate(&params, 0).is_err());
    }

    #[test]
    fn penalty_gradient_matches_finite_differences() {
        let mut rng = SplitMix64::new(5);
        let p = Var::from_tensor(&rng.normal_tensor((3, 4), DType::F64, &Device::Cpu).expect("t")).expect("v");
        let q = Var::from_tensor(&rng.normal_tensor(5, DType::F64, &Device::Cpu).expect("t")).expect("v");
        let params = vec![("p".to_string(), p.clone()), ("q".to_string(), q.clone())];
        let mut ewc = Ewc::new(0.9, 3.0);
        for _ in 0..3 {
            let wp: Vec<f64> = (0..12).map(|_| rng.normal()).collect();
            let wq: Vec<f64> = (0..5).map(|_| rng.normal()).collect();
            ewc.accumulate(&grads_of(&params, &[&wp, &wq]), &params).expect("acc");
        }
        ewc.consolidate(&params, 3).expect("consolidate");
        // move away from θ*
        for v in [&p, &q] {
            let noise = rng.normal_tensor(v.shape(), DType::F64, &Device::Cpu).expect("n");
            v.set(&(v.as_tensor() + noise).expect("a")).expect("set");
        }
        let grads = ewc.penalty(&params).expect("p").backward().expect("backward");
        let eps = 1e-6;
        for (name, v) in &params {
            let g = vals(grads.get(v.as_tensor()).expect("grad"));
            let base = vals(v.as_tensor());
            for i in 0..base.len() {
                let at = |d: f64| {
                    let mut x = base.clone();
                    x[i] += d;
                    v.set(&Tensor::from_vec(x, v.shape(), &Device::Cpu).expect("t")).expect("set");
                    ewc.penalty(&params).expect("p").to_scalar::<f64>().expect("s")
                };
                let fd = (at(eps) - at(-eps)) / (2.0 * eps);
                v.set(&Tensor::from_vec(base.clone(), v.shape(), &Device::Cpu).expect("t")).expect("set");
                assert!((fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()), "{name}[{i}]: fd {fd}, autograd {}", g[i]);
            }
        }
    }

    #[test]
    fn save_load_round_trip_and_bad_files() {
        let dir = tempfile::tempdir().expect("tmp");
        let params = vec![("l1.weight".to_string(), var(&[1.0, -2.0, 0.5, 4.0], &[2, 2]))];
        let mut ewc = Ewc::new(0.9, 5e4);
        ewc.accumulate(&grads_of(&params, &[&[1.0, 2.0, 3.0, 4.0]]), &params).expect("acc");
        ewc.consolidate(&params, 1).expect("consolidate");
        let path = dir.path().join("ewc.safetensors");
        ewc.save(&path).expect("save");
        let back = Ewc::load(&path, 0.9, 5e4, &Device::Cpu).expect("load");
        assert_eq!(vals(back.fisher("l1.weight").expect("f")), [1.0, 4.0, 9.0, 16.0]);
        assert_eq!(vals(back.star("l1.weight").expect("s")), [1.0, -2.0, 0.5, 4.0]);
        let raw = candle_core::safetensors::load(&path, &Device::Cpu).expect("raw");
        let mut names: Vec<_> = raw.keys().cloned().collect();
        names.sort();
        assert_eq!(names, ["ewc.fisher.l1.weight", "ewc.star.l1.weight"]);

        let bad = dir.path().join("bad.safetensors");
        let t = Tensor::new(&[1f64], &Device::Cpu).expect("t");
        candle_core::safetensors::save(&HashMap::from([("ewc.fisher.x".to_string(), t.clone())]), &bad).expect("save");
        let msg = Ewc::load(&bad, 0.9, 5e4, &Device::Cpu).expect_err("no star").to_string();
        assert!(msg.contains("bad.safetensors") && msg.contains("`ewc.star.x`"), "{msg}");
        candle_core::safetensors::save(&HashMap::from([("weight".to_string(), t)]), &bad).expect("save");
        let msg = Ewc::load(&bad, 0.9, 5e4, &Device::Cpu).expect_err("stray").to_string();
        assert!(msg.contains("`weight`"), "{msg}");
    }
}
