//! Choosing a task's epoch, shared by the lifelong methods and multitask: every
//! `eval_every` epochs (and at the last) the candidate is scored (closed-loop success on
//! the selection set, held-out NLL, or nothing for `last`) and its checkpoint written;
//! the earliest best is kept (highest success, lowest NLL; `last`: the last epoch) and
//! reloaded when it is not the last epoch's.

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::Device;

use super::config::{EvalConfig, LifelongConfig, Method, Selection};
use crate::learn::checkpoint::{load_lifelong, Loaded};
use crate::learn::coefficients::coefficients;
use crate::learn::data::{cache_batch, Sample, TaskData};

/// The state after an epoch, as the selection sees it.
pub trait Candidate {
    /// Writes its checkpoint to `dir` (what the evaluator loads, or what the choice reloads).
    fn save(&self, dir: &Path) -> anyhow::Result<()>;
    /// Closed-loop success of the checkpoint saved in `dir` on the selection set.
    fn success(&mut self, eval: &EvalConfig, dir: &Path) -> anyhow::Result<f64>;
    /// Mean NLL per action step on the held-out demos.
    fn heldout_nll(&self) -> anyhow::Result<f64>;
}

/// The evaluated epochs of one training stage and the earliest best so far.
pub struct EpochSelector {
    selection: Selection,
    eval: Option<EvalConfig>,
    eval_every: usize,
    epochs: usize,
    /// The evaluated epochs' checkpoints (`epoch-EE/`), removed by [`EpochSelector::discard`].
    dir: PathBuf,
    evaluated: Vec<usize>,
    /// Success or NLL per evaluated epoch, as measured.
    scores: Vec<f64>,
    /// (score with higher better, epoch).
    best: Option<(f64, usize)>,
}

impl EpochSelector {
    /// Over `cfg.epochs` epochs, the checkpoints in `dir` (emptied first).
    pub fn new(cfg: &LifelongConfig, dir: PathBuf) -> anyhow::Result<Self> {
        let eval = match cfg.selection {
            Selection::ClosedLoop => {
                Some(cfg.eval.clone().context("--selection closed-loop needs the evaluator (--sim)")?)
            }
            Selection::HeldoutNll | Selection::Last => None,
        };
        let _ = std::fs::remove_dir_all(&dir);
        Ok(EpochSelector {
            selection: cfg.selection,
            eval,
            eval_every: cfg.eval_every.max(1),
            epochs: cfg.epochs,
            dir,
            evaluated: Vec::new(),
            scores: Vec::new(),
            best: None,
        })
    }

    fn checkpoint(&self, epoch: usize) -> PathBuf {
        self.dir.join(format!("epoch-{epoch:02}"))
    }

    /// After epoch `epoch` (1-based): scores `candidate` when the epoch is evaluated.
    pub fn after_epoch(&mut self, epoch: usize, candidate: &mut impl Candidate) -> anyhow::Result<()> {
        if !(epoch.is_multiple_of(self.eval_every) || epoch == self.epochs) {
            return Ok(());
        }
        let dir = self.checkpoint(epoch);
        let score = match (self.selection, &self.eval) {
            (Selection::ClosedLoop, Some(eval)) => {
                candidate.save(&dir)?;
                candidate.success(eval, &dir)?
            }
            (Selection::HeldoutNll, _) => {
                let nll = candidate.heldout_nll()?;
                candidate.save(&dir)?;
                nll
            }
            (Selection::ClosedLoop, None) | (Selection::Last, _) => 0.0,
        };
        self.evaluated.push(epoch);
        self.scores.push(score);
        let key = if self.selection == Selection::HeldoutNll { -score } else { score };
        // strictly better: the earliest best is kept; `last` keeps every newer epoch
        if self.selection == Selection::Last || self.best.is_none_or(|(s, _)| key > s) {
            self.best = Some((key, epoch));
        }
        Ok(())
    }

    /// The chosen epoch.
    pub fn chosen(&self) -> usize {
        self.best.map(|b| b.1).unwrap_or(self.epochs)
    }

    /// (evaluated epochs, their scores), for `state.json`.
    pub fn curves(&self) -> (Vec<usize>, Vec<f64>) {
        (self.evaluated.clone(), self.scores.clone())
    }

    /// The chosen epoch's state when it is not the last epoch's (reloaded from its checkpoint).
    pub fn reload(&self, dev: &Device, log: &dyn Fn(String)) -> anyhow::Result<Option<Loaded>> {
        let chosen = self.chosen();
        if chosen == self.epochs || self.selection == Selection::Last {
            return Ok(None);
        }
        let (_, l) = load_lifelong(&self.checkpoint(chosen), dev)?;
        log(format!("  chose epoch {chosen}"));
        Ok(Some(l))
    }

    /// Removes the evaluated epochs' checkpoints.
    pub fn discard(self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Held-out NLL of `st` (its policy, router and keys) under `method`'s coefficients.
pub fn heldout_nll(
    st: &Loaded,
    method: Method,
    tasks: &[&TaskData],
    slots: &[usize],
    held: &[Sample],
    dev: &Device,
) -> anyhow::Result<f64> {
    let policy = &st.policy;
    let (mut sum, mut n) = (0.0, 0.0);
    for chunk in held.chunks(64) {
        let b = cache_batch(tasks, chunk, slots, &policy.cfg, dev)?;
        let (c, _) = coefficients(
            method,
            st.router.as_ref(),
            st.keys.as_ref().map(|k| (policy, k)),
            &b,
            policy.experts(),
            None,
        )?;
        let out = policy.forward(&b.inputs, c.as_ref(), None)?;
        let (s, k) = out.nll_sum(&b.actions, &b.mask)?;
        sum += s;
        n += k;
    }
    Ok(sum / n.max(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Scores by epoch; no checkpoint is written.
    struct Fixed(Vec<f64>, usize);

    impl Candidate for Fixed {
        fn save(&self, _: &Path) -> anyhow::Result<()> {
            Ok(())
        }
        fn success(&mut self, _: &EvalConfig, _: &Path) -> anyhow::Result<f64> {
            Ok(self.0[self.1])
        }
        fn heldout_nll(&self) -> anyhow::Result<f64> {
            Ok(self.0[self.1])
        }
    }

    fn select(selection: Selection, scores: &[f64]) -> (usize, Vec<usize>, Vec<f64>) {
        let mut cfg = LifelongConfig::new(Method::Dmpel);
        cfg.selection = selection;
        cfg.epochs = scores.len();
        cfg.eval_every = 1;
        cfg.eval = Some(EvalConfig {
            program: PathBuf::from("sim"),
            suite: "s".into(),
            workers: 1,
            selection_episodes: 1,
            report_episodes: 1,
            max_steps: None,
            action: None,
            render_meshes: None,
        });
        let dir = tempfile::tempdir().unwrap();
        let mut sel = EpochSelector::new(&cfg, dir.path().join("epochs")).unwrap();
        for e in 1..=scores.len() {
            sel.after_epoch(e, &mut Fixed(scores.to_vec(), e - 1)).unwrap();
        }
        let (ev, sc) = sel.curves();
        (sel.chosen(), ev, sc)
    }

    #[test]
    fn the_earliest_best_is_kept_highest_success_lowest_nll() {
        assert_eq!(select(Selection::ClosedLoop, &[0.2, 0.6, 0.6, 0.4]).0, 2);
        let (chosen, epochs, scores) = select(Selection::HeldoutNll, &[1.5, 0.7, 0.7, 0.9]);
        assert_eq!((chosen, epochs), (2, vec![1, 2, 3, 4]));
        assert_eq!(scores, vec![1.5, 0.7, 0.7, 0.9], "the NLL is recorded as measured");
        assert_eq!(select(Selection::Last, &[0.0, 0.0, 0.0]).0, 3);
    }

    #[test]
    fn closed_loop_selection_needs_the_evaluator() {
        let mut cfg = LifelongConfig::new(Method::Dmpel);
        cfg.selection = Selection::ClosedLoop;
        let err = EpochSelector::new(&cfg, PathBuf::from("unused")).err().unwrap();
        assert!(err.to_string().contains("needs the evaluator"), "{err}");
    }
}
