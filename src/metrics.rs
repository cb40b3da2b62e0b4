//! The paper's lifelong-learning metrics (METHOD.md §6, paper §3.2): FWT, NBT, AUC and
//! Final SR, from the selection curves S_{K,K,e} and the success matrix S_{l,K}.
//!
//! Conventions (`pipelines/RUNS.md`), with tasks numbered 0..κ here:
//! - e*_K is the EARLIEST index of the maximum of task K's selection curve;
//! - S_{K,K} = `matrix[K][K]`, the chosen checkpoint measured on the report set;
//! - the curve used in FWT and AUC is the selection curve for e < e*_K and S_{K,K} for
//!   e ≥ e*_K (held at the chosen checkpoint);
//! - S_{l,K} = `matrix[l][K]` for l > K.
//!
//! ```text
//! FWT      = 1/κ Σ_K mean_e held_K[e]
//! NBT      = 1/κ Σ_K 1/(κ−1−K) Σ_{l>K} (S_{K,K} − S_{l,K})     (K = κ−1 contributes 0, still divided by κ)
//! AUC      = 1/κ Σ_K 1/(κ−K) (mean_e held_K[e] + Σ_{l>K} S_{l,K})
//! Final SR = 1/κ Σ_K S_{κ−1,K}
//! ```
//!
//! (The paper numbers tasks from 1, so its 1/(κ−K) and 1/(κ−K+1) are the 1/(κ−1−K) and
//! 1/(κ−K) above.) The public release's forward transfer counts only the epochs that
//! improved and can exceed 1; this module never does that.

use std::fmt;

/// The success rates a lifelong run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct SuccessData {
    /// `curves[K][e]` = S_{K,K,e}: success on task K at evaluated epoch e while training
    /// task K, on the selection set. One non-empty curve per task.
    pub curves: Vec<Vec<f64>>,
    /// `matrix[l][K]` = S_{l,K}: success on task K ≤ l after training task l, report set.
    /// Row l has l + 1 entries.
    pub matrix: Vec<Vec<f64>>,
}

/// The paper's four numbers. FWT, NBT and AUC are `None` for multitask training, where
/// only Final SR is defined.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Metrics {
    pub fwt: Option<f64>,
    pub nbt: Option<f64>,
    pub auc: Option<f64>,
    pub final_sr: f64,
}

/// One number of the input, for error messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Entry {
    /// `curves[task][epoch]`
    Curve { task: usize, epoch: usize },
    /// `matrix[row][task]`
    Matrix { row: usize, task: usize },
}

impl fmt::Display for Entry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Entry::Curve { task, epoch } => write!(f, "curves[{task}][{epoch}]"),
            Entry::Matrix { row, task } => write!(f, "matrix[{row}][{task}]"),
        }
    }
}

/// Input that does not describe a lifelong run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    #[error("matrix: no tasks")]
    NoTasks,
    #[error("curves: {curves} selection curves for {tasks} tasks, expected one per task")]
    CurveCount { curves: usize, tasks: usize },
    #[error("curves[{task}]: empty selection curve")]
    EmptyCurve { task: usize },
    #[error("matrix[{row}]: {found} entries, expected {expected} (row l holds tasks 0..=l)")]
    RaggedRow { row: usize, expected: usize, found: usize },
    #[error("{at}: {value} is not a success rate in [0, 1]")]
    OutOfRange { at: Entry, value: f64 },
}

/// e*: the earliest index of the maximum of a selection curve (`None` when empty).
pub fn chosen_epoch(curve: &[f64]) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for (e, &v) in curve.iter().enumerate() {
        match best {
            Some((_, b)) if v <= b => {}
            _ => best = Some((e, v)),
        }
    }
    best.map(|(e, _)| e)
}

/// The curve FWT and AUC use: `curve[e]` for e < e*, `s_kk` (the chosen checkpoint on
/// the report set) for e ≥ e*.
pub fn held_curve(curve: &[f64], s_kk: f64) -> Vec<f64> {
    let Some(chosen) = chosen_epoch(curve) else {
        return Vec::new();
    };
    curve.iter().enumerate().map(|(e, &v)| if e < chosen { v } else { s_kk }).collect()
}

/// The four metrics of a lifelong run.
pub fn lifelong(data: &SuccessData) -> Result<Metrics, MetricsError> {
    validate(data)?;
    let kappa = data.matrix.len();
    let k_f = kappa as f64;
    let m = &data.matrix;
    let (mut fwt, mut nbt, mut auc) = (0.0, 0.0, 0.0);
    // `validate` made every index below exist: row l has l + 1 entries, one curve per task.
    for (k, curve) in data.curves.iter().enumerate() {
        let s_kk = m[k][k];
        let held = held_curve(curve, s_kk);
        let mean_e = held.iter().sum::<f64>() / held.len() as f64;
        fwt += mean_e;
        // S_{l,K} for l > K: entry K of every later row.
        let later: Vec<f64> = m[k + 1..].iter().map(|row| row[k]).collect();
        if !later.is_empty() {
            nbt += later.iter().map(|s_lk| s_kk - s_lk).sum::<f64>() / later.len() as f64;
        }
        auc += (mean_e + later.iter().sum::<f64>()) / (kappa - k) as f64;
    }
    let final_sr = m[kappa - 1].iter().sum::<f64>() / k_f;
    Ok(Metrics { fwt: Some(fwt / k_f), nbt: Some(nbt / k_f), auc: Some(auc / k_f), final_sr })
}

/// A lifelong run without closed-loop selection curves (selected by held-out NLL or
/// the last epoch): NBT and Final SR from the matrix; FWT and AUC, which need S_{K,K,e},
/// are `None`.
pub fn lifelong_without_curves(matrix: &[Vec<f64>]) -> Result<Metrics, MetricsError> {
    validate_matrix(matrix)?;
    let kappa = matrix.len();
    let mut nbt = 0.0;
    for k in 0..kappa {
        let later: Vec<f64> = matrix[k + 1..].iter().map(|row| row[k]).collect();
        if !later.is_empty() {
            nbt += later.iter().map(|s_lk| matrix[k][k] - s_lk).sum::<f64>() / later.len() as f64;
        }
    }
    let final_sr = matrix[kappa - 1].iter().sum::<f64>() / kappa as f64;
    Ok(Metrics { fwt: None, nbt: Some(nbt / kappa as f64), auc: None, final_sr })
}

/// Multitask training: one evaluation of every task after training on all at once;
/// only Final SR (the mean of `row`) is defined.
pub fn multitask(row: &[f64]) -> Result<Metrics, MetricsError> {
    if row.is_empty() {
        return Err(MetricsError::NoTasks);
    }
    for (task, &value) in row.iter().enumerate() {
        check_rate(Entry::Matrix { row: 0, task }, value)?;
    }
    Ok(Metrics { fwt: None, nbt: None, auc: None, final_sr: row.iter().sum::<f64>() / row.len() as f64 })
}

fn validate(data: &SuccessData) -> Result<(), MetricsError> {
    validate_matrix(&data.matrix)?;
    let kappa = data.matrix.len();
    if data.curves.len() != kappa {
        return Err(MetricsError::CurveCount { curves: data.curves.len(), tasks: kappa });
    }
    for (task, curve) in data.curves.iter().enumerate() {
        if curve.is_empty() {
            return Err(MetricsError::EmptyCurve { task });
        }
        for (epoch, &value) in curve.iter().enumerate() {
            check_rate(Entry::Curve { task, epoch }, value)?;
        }
    }
    Ok(())
}

/// At least one row, row l with l + 1 success rates.
fn validate_matrix(matrix: &[Vec<f64>]) -> Result<(), MetricsError> {
    if matrix.is_empty() {
        return Err(MetricsError::NoTasks);
    }
    for (row, entries) in matrix.iter().enumerate() {
        if entries.len() != row + 1 {
            return Err(MetricsError::RaggedRow { row, expected: row + 1, found: entries.len() });
        }
        for (task, &value) in entries.iter().enumerate() {
            check_rate(Entry::Matrix { row, task }, value)?;
        }
    }
    Ok(())
}

fn check_rate(at: Entry, value: f64) -> Result<(), MetricsError> {
    // NaN is not contained in the range either.
    if (0.0..=1.0).contains(&value) {
        Ok(())
    } else {
        Err(MetricsError::OutOfRange { at, value })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TOL: f64 = 1e-12;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < TOL
    }

    fn assert_metrics(m: Metrics, fwt: f64, nbt: f64, auc: f64, final_sr: f64) {
        let (Some(f), Some(n), Some(a)) = (m.fwt, m.nbt, m.auc) else {
            panic!("lifelong metrics missing: {m:?}");
        };
        assert!(close(f, fwt), "FWT {f} != {fwt}");
        assert!(close(n, nbt), "NBT {n} != {nbt}");
        assert!(close(a, auc), "AUC {a} != {auc}");
        assert!(close(m.final_sr, final_sr), "Final SR {} != {final_sr}", m.final_sr);
    }

    #[test]
    fn chosen_is_the_earliest_maximum() {
        assert_eq!(chosen_epoch(&[0.1, 0.5, 0.3, 0.5, 0.5]), Some(1));
        assert_eq!(chosen_epoch(&[0.0, 0.0, 0.0]), Some(0));
        assert_eq!(chosen_epoch(&[0.2, 0.4, 0.9]), Some(2));
        assert_eq!(chosen_epoch(&[]), None);
    }

    #[test]
    fn one_task() {
        // curve [0.2, 0.6, 0.6, 0.4]: e* = 1 (earliest of the two 0.6); S_00 = 0.5.
        // held = [0.2, 0.5, 0.5, 0.5], mean = 1.7 / 4 = 0.425.
        // FWT = 0.425; NBT: the only term is the last task's, 0, / κ = 0;
        // AUC = 1/1 · (0.425 + 0) = 0.425; Final SR = 0.5.
        let data = SuccessData { curves: vec![vec![0.2, 0.6, 0.6, 0.4]], matrix: vec![vec![0.5]] };
        assert_metrics(lifelong(&data).unwrap(), 0.425, 0.0, 0.425, 0.5);
    }

    #[test]
    fn two_tasks_the_contract_example() {
        // The example of pipelines/RUNS.md.
        // task 0: curve [0.1, 0.3, 0.3, 0.5, 0.4], e* = 3, S_00 = 0.5
        //   held [0.1, 0.3, 0.3, 0.5, 0.5] → sum 1.7, mean 0.34
        // task 1: curve [0.0, 0.2, 0.4, 0.4, 0.4], e* = 2, S_11 = 0.4
        //   held [0.0, 0.2, 0.4, 0.4, 0.4] → sum 1.4, mean 0.28
        // FWT = (0.34 + 0.28) / 2 = 0.31
        // NBT = (1/1 · (0.5 − 0.4) + 0) / 2 = 0.05   (not 0.1: the last task still counts in κ)
        // AUC = (1/2 · (0.34 + 0.4) + 1/1 · 0.28) / 2 = (0.37 + 0.28) / 2 = 0.325
        // Final SR = (0.4 + 0.4) / 2 = 0.4
        let data = SuccessData {
            curves: vec![vec![0.1, 0.3, 0.3, 0.5, 0.4], vec![0.0, 0.2, 0.4, 0.4, 0.4]],
            matrix: vec![vec![0.5], vec![0.4, 0.4]],
        };
        assert_metrics(lifelong(&data).unwrap(), 0.31, 0.05, 0.325, 0.4);
    }

    #[test]
    fn three_tasks_with_positive_backward_transfer() {
        // task 0: curve [0.2, 0.4, 0.8, 0.8, 0.6], e* = 2, S_00 = 0.7
        //   held [0.2, 0.4, 0.7, 0.7, 0.7] → sum 2.7, mean 0.54
        // task 1: curve [0.5, 0.3, 0.5, 0.1, 0.0], e* = 0, S_11 = 0.6
        //   held [0.6; 5] → mean 0.6
        // task 2: curve [0.0, 0.0, 0.0, 0.0, 1.0], e* = 4, S_22 = 0.9
        //   held [0, 0, 0, 0, 0.9] → mean 0.18
        // matrix [[0.7], [0.5, 0.6], [0.8, 0.7, 0.9]]
        // FWT = (0.54 + 0.6 + 0.18) / 3 = 0.44
        // NBT terms: task 0: 1/2 · ((0.7 − 0.5) + (0.7 − 0.8)) = 0.05
        //            task 1: 1/1 · (0.6 − 0.7) = −0.1   (it got better: negative forgetting)
        //            task 2: 0
        //   NBT = (0.05 − 0.1 + 0) / 3 = −0.05 / 3
        // AUC terms: task 0: 1/3 · (0.54 + 0.5 + 0.8) = 1.84 / 3
        //            task 1: 1/2 · (0.6 + 0.7) = 0.65
        //            task 2: 1/1 · 0.18 = 0.18
        //   AUC = (1.84/3 + 0.65 + 0.18) / 3
        // Final SR = (0.8 + 0.7 + 0.9) / 3 = 0.8
        let data = SuccessData {
            curves: vec![vec![0.2, 0.4, 0.8, 0.8, 0.6], vec![0.5, 0.3, 0.5, 0.1, 0.0], vec![0.0, 0.0, 0.0, 0.0, 1.0]],
            matrix: vec![vec![0.7], vec![0.5, 0.6], vec![0.8, 0.7, 0.9]],
        };
        let m = lifelong(&data).unwrap();
        assert_metrics(m, 0.44, -0.05 / 3.0, (1.84 / 3.0 + 0.65 + 0.18) / 3.0, 0.8);
        assert!(m.nbt.unwrap() < 0.0);
    }

    #[test]
    fn held_curve_replaces_epochs_from_the_chosen_one() {
        // curve [0.0, 1.0, 1.0] but the chosen checkpoint reaches only 0.2 on the report set:
        // e* = 1 (the earlier 1.0), held [0.0, 0.2, 0.2]: the later 1.0 does not count.
        // FWT = AUC = 0.4 / 3; the raw curve's mean would be 2/3.
        assert_eq!(held_curve(&[0.0, 1.0, 1.0], 0.2), vec![0.0, 0.2, 0.2]);
        let data = SuccessData { curves: vec![vec![0.0, 1.0, 1.0]], matrix: vec![vec![0.2]] };
        let m = lifelong(&data).unwrap();
        assert!(close(m.fwt.unwrap(), 0.4 / 3.0));
        assert!(close(m.auc.unwrap(), 0.4 / 3.0));
        // A curve that dips after its best: [0.3, 0.9, 0.1, 0.0] with S_00 = 0.8
        // e* = 1, held [0.3, 0.8, 0.8, 0.8] → mean 2.7 / 4 = 0.675 (the dip is not counted).
        let data = SuccessData { curves: vec![vec![0.3, 0.9, 0.1, 0.0]], matrix: vec![vec![0.8]] };
        assert!(close(lifelong(&data).unwrap().fwt.unwrap(), 0.675));
    }

    #[test]
    fn last_task_contributes_nothing_to_nbt() {
        // Same as the contract example with S_11 changed from 0.4 to 1.0: NBT stays 0.05,
        // Final SR becomes (0.4 + 1.0) / 2 = 0.7, and FWT uses the new S_11 in task 1's held
        // part: held [0.0, 0.2, 1.0, 1.0, 1.0] → sum 3.2, mean 0.64, FWT = (0.34 + 0.64) / 2 = 0.49.
        let data = SuccessData {
            curves: vec![vec![0.1, 0.3, 0.3, 0.5, 0.4], vec![0.0, 0.2, 0.4, 0.4, 0.4]],
            matrix: vec![vec![0.5], vec![0.4, 1.0]],
        };
        let m = lifelong(&data).unwrap();
        assert!(close(m.nbt.unwrap(), 0.05));
        assert!(close(m.final_sr, 0.7));
        assert!(close(m.fwt.unwrap(), 0.49));
    }

    #[test]
    fn without_curves_nbt_and_final_sr_come_from_the_matrix() {
        // matrix of three_tasks_with_positive_backward_transfer: NBT −0.05/3, Final SR 0.8
        let matrix = vec![vec![0.7], vec![0.5, 0.6], vec![0.8, 0.7, 0.9]];
        let m = lifelong_without_curves(&matrix).unwrap();
        assert_eq!((m.fwt, m.auc), (None, None));
        assert!(close(m.nbt.unwrap(), -0.05 / 3.0), "{m:?}");
        assert!(close(m.final_sr, 0.8), "{m:?}");
        assert_eq!(
            lifelong_without_curves(&[vec![0.7], vec![0.5]]),
            Err(MetricsError::RaggedRow { row: 1, expected: 2, found: 1 })
        );
    }

    #[test]
    fn multitask_has_only_final_sr() {
        let m = multitask(&[0.9, 0.7, 0.8]).unwrap();
        assert_eq!((m.fwt, m.nbt, m.auc), (None, None, None));
        assert!(close(m.final_sr, 0.8));
        assert_eq!(multitask(&[]), Err(MetricsError::NoTasks));
        assert!(matches!(
            multitask(&[0.5, 1.5]),
            Err(MetricsError::OutOfRange { at: Entry::Matrix { row: 0, task: 1 }, .. })
        ));
    }

    #[test]
    fn bad_input_is_an_error_naming_the_entry() {
        let good = SuccessData { curves: vec![vec![0.5], vec![0.5]], matrix: vec![vec![0.5], vec![0.5, 0.5]] };
        assert!(lifelong(&good).is_ok());

        let empty = SuccessData { curves: vec![], matrix: vec![] };
        assert_eq!(lifelong(&empty), Err(MetricsError::NoTasks));

        let ragged = SuccessData { matrix: vec![vec![0.5], vec![0.5]], ..good.clone() };
        let err = lifelong(&ragged).unwrap_err();
        assert_eq!(err, MetricsError::RaggedRow { row: 1, expected: 2, found: 1 });
        assert_eq!(err.to_string(), "matrix[1]: 1 entries, expected 2 (row l holds tasks 0..=l)");

        let curves = SuccessData { curves: vec![vec![0.5]], ..good.clone() };
        assert_eq!(lifelong(&curves), Err(MetricsError::CurveCount { curves: 1, tasks: 2 }));

        let empty_curve = SuccessData { curves: vec![vec![0.5], vec![]], ..good.clone() };
        assert_eq!(lifelong(&empty_curve), Err(MetricsError::EmptyCurve { task: 1 }));

        let range = SuccessData { curves: vec![vec![0.5], vec![0.5, -0.1]], ..good.clone() };
        let err = lifelong(&range).unwrap_err();
        assert_eq!(err.to_string(), "curves[1][1]: -0.1 is not a success rate in [0, 1]");

        let nan = SuccessData { matrix: vec![vec![0.5], vec![f64::NAN, 0.5]], ..good };
        assert!(matches!(lifelong(&nan), Err(MetricsError::OutOfRange { at: Entry::Matrix { row: 1, task: 0 }, .. })));
    }
}
