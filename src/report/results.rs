//! `results.json` (format `dmpel.results`, `pipelines/RUNS.md`): the loader and the
//! checks that make the numbers safe to plot and to feed to [`metrics`]. The serde types
//! are [`crate::results`]'s, shared with the learner that writes the file.
//!
//! Unknown keys are ignored; the fields a method may not have (`submodules`, `experts`,
//! `replay_bytes`, `er_bytes`, `storage_bytes`, `activation`, `routing`, `trajectory`) are optional,
//! and so is the closed-loop evaluation (`matrix`, `report_episodes`): a run without it
//! loads without metrics. A run that is still going (fewer finished tasks than `tasks`)
//! loads as a partial run: its metrics cover the finished tasks.

use std::path::{Path, PathBuf};

use super::ReportError;
use crate::learn::method::Method;
use crate::metrics::{self, Entry, Metrics, MetricsError, SuccessData};
use crate::results::JsonError;
pub use crate::results::{Params, Results, Seconds, Selection, SelectionSource, Trajectory, FORMAT};

/// A loaded, checked run.
#[derive(Debug, Clone)]
pub struct Run {
    /// The `results.json` it came from.
    pub path: PathBuf,
    pub results: Results,
    /// None: the run was not evaluated in closed loop (no `matrix`). FWT and AUC also need
    /// closed-loop selection curves.
    pub metrics: Option<Metrics>,
    /// Finished tasks (κ, unless the run is still going).
    pub finished: usize,
}

impl Run {
    pub fn is_multitask(&self) -> bool {
        self.results.method == Method::Multitask
    }

    pub fn is_partial(&self) -> bool {
        !self.is_multitask() && self.finished < self.results.tasks.len()
    }
}

/// Where a run's `results.json` is: `path` itself if it is a file, `path/results.json`
/// if it is a run directory.
pub fn results_path(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join("results.json")
    } else {
        path.to_path_buf()
    }
}

/// Reads one JSON file into `T`; errors name the file and the field (`selection.success[1][0]`).
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, ReportError> {
    crate::results::read_json(path).map_err(|e| match e {
        JsonError::Read { path, source } => ReportError::Read { path, source },
        JsonError::Field { path, field, msg } => ReportError::Field { path, field, msg },
    })
}

/// Loads and checks a run (a run directory or a `results.json`) and computes its metrics.
pub fn load_run(path: &Path) -> Result<Run, ReportError> {
    let path = results_path(path);
    let results: Results = read_json(&path)?;
    let field_err = |field: String, msg: String| ReportError::Field { path: path.clone(), field, msg };
    let finished = check(&results).map_err(|(field, msg)| field_err(field, msg))?;
    let metrics = match (&results.matrix[..], &results.selection.success) {
        ([], _) => None,
        (matrix, _) if results.method == Method::Multitask => Some(metrics::multitask(&matrix[0])),
        (matrix, Some(curves)) if results.selection.source == SelectionSource::ClosedLoop => {
            Some(metrics::lifelong(&SuccessData { curves: curves.clone(), matrix: matrix.to_vec() }))
        }
        (matrix, _) => Some(metrics::lifelong_without_curves(matrix)),
    }
    .transpose()
    .map_err(|e| {
        let (field, msg) = metrics_field(&e);
        field_err(field, msg)
    })?;
    Ok(Run { path, results, metrics, finished })
}

type Checked<T> = Result<T, (String, String)>;

fn bad<T>(field: impl Into<String>, msg: impl Into<String>) -> Checked<T> {
    Err((field.into(), msg.into()))
}

/// The checks of the contract beyond types; returns the number of finished tasks.
fn check(r: &Results) -> Checked<usize> {
    if r.format != FORMAT {
        return bad("format", format!("expected \"{FORMAT}\", found \"{}\"", r.format));
    }
    let kappa = r.tasks.len();
    if kappa == 0 {
        return bad("tasks", "no tasks");
    }
    if r.task_ids.len() != kappa {
        return bad("task_ids", format!("{} ids for {kappa} tasks", r.task_ids.len()));
    }
    let multitask = r.method == Method::Multitask;
    // Finished tasks: every per-task array has one entry per finished task; `matrix` one
    // row per finished task when the run was evaluated in closed loop.
    let finished = if multitask {
        match r.matrix.as_slice() {
            [] => {}
            [row] if row.len() == kappa => {}
            [row] => return bad("matrix[0]", format!("{} entries for {kappa} tasks", row.len())),
            rows => return bad("matrix", format!("{} rows, a multitask run has one", rows.len())),
        }
        1
    } else {
        let (finished, what) = if r.matrix.is_empty() {
            (r.params.trainable.len(), "params.trainable")
        } else {
            (r.matrix.len(), "matrix")
        };
        if finished == 0 {
            return bad(what, "no entries: no finished task");
        }
        if finished > kappa {
            return bad(what, format!("{finished} entries for {kappa} tasks"));
        }
        for (l, row) in r.matrix.iter().enumerate() {
            if row.len() != l + 1 {
                return bad(
                    format!("matrix[{l}]"),
                    format!("{} entries, expected {} (row l holds tasks 0..=l)", row.len(), l + 1),
                );
            }
        }
        finished
    };
    for (l, row) in r.matrix.iter().enumerate() {
        for (k, &v) in row.iter().enumerate() {
            rate(format!("matrix[{l}][{k}]"), v)?;
        }
    }
    match (r.matrix.is_empty(), r.report_episodes) {
        (false, None) => return bad("report_episodes", "missing, but `matrix` is given"),
        (true, Some(_)) => return bad("report_episodes", "given, but there is no `matrix`"),
        (false, Some(0)) => return bad("report_episodes", "0 episodes"),
        _ => {}
    }

    if let Some(failures) = &r.failures {
        if failures.len() != r.matrix.len() {
            return bad("failures", format!("{} rows, `matrix` has {}", failures.len(), r.matrix.len()));
        }
        for (l, (row, rates)) in failures.iter().zip(&r.matrix).enumerate() {
            if row.len() != rates.len() {
                return bad(
                    format!("failures[{l}]"),
                    format!("{} entries, `matrix[{l}]` has {}", row.len(), rates.len()),
                );
            }
            let episodes = r.report_episodes.unwrap_or(0);
            for (k, f) in row.iter().enumerate() {
                let n = f.map_or(0, |f| f.total());
                if n > episodes {
                    return bad(format!("failures[{l}][{k}]"), format!("{n} failed episodes of {episodes}"));
                }
            }
        }
    }

    check_selection(&r.selection, if multitask { None } else { Some(finished) })?;

    count("params.trainable", r.params.trainable.len(), finished)?;
    if let Some(bytes) = &r.replay_bytes {
        count("replay_bytes", bytes.len(), finished)?;
    }
    if let Some(bytes) = &r.er_bytes {
        count("er_bytes", bytes.len(), finished)?;
    }
    if let Some(bytes) = &r.storage_bytes {
        count("storage_bytes", bytes.len(), finished)?;
    }
    for (field, n) in [
        ("losses", r.losses.as_ref().map(Vec::len)),
        ("grad_norm", r.grad_norm.as_ref().map(Vec::len)),
        ("replay_loss", r.replay_loss.as_ref().map(Vec::len)),
    ] {
        if let Some(n) = n {
            count(field, n, finished)?;
        }
    }
    let needs_submodules =
        r.experts.is_some() || r.activation.is_some() || r.routing.is_some() || r.trajectory.is_some();
    let m = match &r.submodules {
        Some(names) if names.is_empty() => return bad("submodules", "empty"),
        Some(names) => names.len(),
        None if needs_submodules => {
            return bad("submodules", "missing, but experts, activation, routing or trajectory is given")
        }
        None => 0,
    };
    if let Some(experts) = &r.experts {
        count("experts", experts.len(), finished)?;
        for (k, row) in experts.iter().enumerate() {
            count(&format!("experts[{k}]"), row.len(), m)?;
        }
    }
    let experts_at = |k: usize, j: usize| r.experts.as_ref()?.get(k)?.get(j).map(|&d| d as usize);
    if let Some(activation) = &r.activation {
        // the library while task k trained: experts[k], or, when task k pruned, one more
        // than after task k − 1 (the activations are taken before pruning)
        let trained = |k: usize, j: usize| {
            let prev = k.checked_sub(1).map_or(Some(0), |p| experts_at(p, j));
            let d = experts_at(k, j)?.max(prev? + 1);
            Some((d, format!("task {k} trained with {d} experts")))
        };
        coefficient_table("activation", activation, finished, m, trained)?;
    }
    if let Some(routing) = &r.routing {
        // the router after the last finished task, on each finished task's samples
        let last = |_: usize, j: usize| {
            let d = experts_at(finished.checked_sub(1)?, j)?;
            Some((d, format!("the last task has {d} experts")))
        };
        coefficient_table("routing", routing, finished, m, last)?;
    }
    if let Some(t) = &r.trajectory {
        // A multitask run may record any task's episode; a lifelong run a finished task's.
        let limit = if multitask { kappa } else { finished };
        if t.task >= limit {
            return bad("trajectory.task", format!("{} but the run has {limit} finished tasks", t.task));
        }
        if let Some(id) = t.task_id {
            if r.task_ids[t.task] != id {
                return bad(
                    "trajectory.task_id",
                    format!("{id} but the task at position {} has id {}", t.task, r.task_ids[t.task]),
                );
            }
        }
        let Some(first) = t.coefficients.first() else {
            return bad("trajectory.coefficients", "no steps");
        };
        if first.is_empty() || first.len() % m != 0 {
            return bad(
                "trajectory.coefficients[0]",
                format!("{} values, not a multiple of {m} sub-modules", first.len()),
            );
        }
        for (s, step) in t.coefficients.iter().enumerate() {
            count(&format!("trajectory.coefficients[{s}]"), step.len(), first.len())?;
            for (i, &c) in step.iter().enumerate() {
                coefficient(format!("trajectory.coefficients[{s}][{i}]"), c)?;
            }
        }
    }
    Ok(finished)
}

/// The selection record: the curves its source has and only those, one per finished task
/// (`finished`; None: multitask, one curve of its own), and e* the earliest best of each.
fn check_selection(sel: &Selection, finished: Option<usize>) -> Checked<()> {
    if sel.epochs.is_empty() {
        return bad("selection.epochs", "no evaluated epochs");
    }
    if !sel.epochs.windows(2).all(|w| w[0] < w[1]) {
        return bad("selection.epochs", "not strictly increasing");
    }
    let source = sel.source.name();
    let absent = |field: &str, given: bool| -> Checked<()> {
        if given {
            bad(format!("selection.{field}"), format!("given, but selection.source is \"{source}\""))
        } else {
            Ok(())
        }
    };
    let rows = |field: &str, n: usize| -> Checked<()> {
        match finished {
            Some(f) => count(field, n, f),
            None if n == 0 => bad(field, "no selection curve"),
            None => Ok(()),
        }
    };
    let missing =
        |field: &str| bad(format!("selection.{field}"), format!("missing, but selection.source is \"{source}\""));
    // e* per task: the earliest best of its curve (`last`: the last epoch)
    let earliest: Vec<usize> = match sel.source {
        SelectionSource::ClosedLoop => {
            absent("nll", sel.nll.is_some())?;
            let Some(success) = &sel.success else { return missing("success") };
            match sel.episodes {
                None => return missing("episodes"),
                Some(0) => return bad("selection.episodes", "0 episodes"),
                Some(_) => {}
            }
            rows("selection.success", success.len())?;
            for (k, curve) in success.iter().enumerate() {
                count(&format!("selection.success[{k}]"), curve.len(), sel.epochs.len())?;
                for (e, &v) in curve.iter().enumerate() {
                    rate(format!("selection.success[{k}][{e}]"), v)?;
                }
            }
            success.iter().map(|c| metrics::chosen_epoch(c).unwrap_or(0)).collect()
        }
        SelectionSource::HeldoutNll => {
            absent("success", sel.success.is_some())?;
            absent("episodes", sel.episodes.is_some())?;
            let Some(nll) = &sel.nll else { return missing("nll") };
            rows("selection.nll", nll.len())?;
            for (k, curve) in nll.iter().enumerate() {
                count(&format!("selection.nll[{k}]"), curve.len(), sel.epochs.len())?;
                for (e, &v) in curve.iter().enumerate() {
                    if !v.is_finite() {
                        return bad(format!("selection.nll[{k}][{e}]"), format!("{v} is not a finite NLL"));
                    }
                }
            }
            // the earliest lowest NLL: the earliest best of the negated curve
            nll.iter().map(|c| metrics::chosen_epoch(&c.iter().map(|v| -v).collect::<Vec<_>>()).unwrap_or(0)).collect()
        }
        SelectionSource::Last => {
            absent("success", sel.success.is_some())?;
            absent("nll", sel.nll.is_some())?;
            absent("episodes", sel.episodes.is_some())?;
            rows("selection.chosen", sel.chosen.len())?;
            vec![sel.epochs.len() - 1; sel.chosen.len()]
        }
    };
    count("selection.chosen", sel.chosen.len(), earliest.len())?;
    for (k, (&chosen, &e)) in sel.chosen.iter().zip(&earliest).enumerate() {
        if chosen != e {
            let what = match sel.source {
                SelectionSource::ClosedLoop => format!("the earliest best of selection.success[{k}]"),
                SelectionSource::HeldoutNll => format!("the earliest lowest of selection.nll[{k}]"),
                SelectionSource::Last => "the last epoch".to_string(),
            };
            return bad(format!("selection.chosen[{k}]"), format!("{chosen} but {what} is index {e}"));
        }
    }
    Ok(())
}

fn count(field: &str, found: usize, expected: usize) -> Checked<()> {
    if found == expected {
        Ok(())
    } else {
        bad(field, format!("{found} entries, expected {expected}"))
    }
}

fn rate(field: String, v: f64) -> Checked<()> {
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        bad(field, format!("{v} is not a success rate in [0, 1]"))
    }
}

/// A `[task][sub-module][expert]` table of coefficients (`activation`, `routing`): one row
/// per finished task, one entry per sub-module, each non-empty, no longer than `limit(k,
/// j)` says (its bound and how to name it), and every value a coefficient.
fn coefficient_table(
    field: &str,
    table: &[Vec<Vec<f64>>],
    finished: usize,
    m: usize,
    limit: impl Fn(usize, usize) -> Option<(usize, String)>,
) -> Checked<()> {
    count(field, table.len(), finished)?;
    for (k, per_module) in table.iter().enumerate() {
        count(&format!("{field}[{k}]"), per_module.len(), m)?;
        for (j, row) in per_module.iter().enumerate() {
            let at = format!("{field}[{k}][{j}]");
            if row.is_empty() {
                return bad(at, "no experts");
            }
            if let Some((d, what)) = limit(k, j) {
                if row.len() > d {
                    return bad(at, format!("{} coefficients but {what}", row.len()));
                }
            }
            for (i, &c) in row.iter().enumerate() {
                coefficient(format!("{at}[{i}]"), c)?;
            }
        }
    }
    Ok(())
}

fn coefficient(field: String, v: f64) -> Checked<()> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        bad(field, format!("{v} is not a router coefficient (finite, ≥ 0)"))
    }
}

/// A metrics error in the names of `results.json`.
fn metrics_field(e: &MetricsError) -> (String, String) {
    let at = |entry: &Entry| match entry {
        Entry::Curve { task, epoch } => format!("selection.success[{task}][{epoch}]"),
        Entry::Matrix { row, task } => format!("matrix[{row}][{task}]"),
    };
    match e {
        MetricsError::NoTasks => ("matrix".into(), "no tasks".into()),
        MetricsError::CurveCount { curves, tasks } => {
            ("selection.success".into(), format!("{curves} entries, expected {tasks}"))
        }
        MetricsError::EmptyCurve { task } => (format!("selection.success[{task}]"), "empty".into()),
        MetricsError::RaggedRow { row, expected, found } => {
            (format!("matrix[{row}]"), format!("{found} entries, expected {expected}"))
        }
        MetricsError::OutOfRange { at: entry, value } => {
            (at(entry), format!("{value} is not a success rate in [0, 1]"))
        }
    }
}
