//! `results.json` (format `dmpel.results`, `pipelines/RUNS.md`): the serde types, the
//! loader and the checks that make the numbers safe to plot and to feed to [`metrics`].
//!
//! Unknown keys are ignored; the fields a method may not have (`submodules`, `experts`,
//! `replay_bytes`, `er_bytes`, `storage_bytes`, `activation`, `trajectory`) are optional. A run that is
//! still going (`matrix` shorter than `tasks`) loads as a partial run: its metrics cover
//! the finished tasks.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::ReportError;
use crate::metrics::{self, Entry, Metrics, MetricsError, SuccessData};

/// The value of `format`.
pub const FORMAT: &str = "dmpel.results";

/// What `dmpel-learn` writes into `RUN/results.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Results {
    pub format: String,
    /// `dmpel`, `seqft-full`, `seqft-frozen`, `seqft-lora`, `er`, `ewc`, `tail`, `tail-paper`, `packnet`, `iscil`, `multitask`, …
    pub method: String,
    pub suite: String,
    /// κ task names in learning order.
    pub tasks: Vec<String>,
    /// Suite task ids, same order.
    pub task_ids: Vec<u32>,
    pub selection: Selection,
    /// S_{l,K}: row l = after task l, entry K ≤ l, report set. Multitask: one row of κ.
    pub matrix: Vec<Vec<f64>>,
    /// Episodes per task behind every `matrix` entry.
    pub report_episodes: u32,
    pub params: Params,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub submodules: Option<Vec<String>>,
    /// Experts per sub-module after task K.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub experts: Option<Vec<Vec<u32>>>,
    /// Coefficient-replay storage after task K (cumulative bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay_bytes: Option<Vec<u64>>,
    /// What experience replay (20% of the samples) would store after task K (bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub er_bytes: Option<Vec<u64>>,
    /// What the method stores beyond the policy's weights after task K (PackNet: every
    /// task's mask so far; IsCiL: every skill's prototypes; tail-paper: every task's copy of
    /// state, fusion and head), bytes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub storage_bytes: Option<Vec<u64>>,
    /// `activation[K][m][j]`: mean coefficient of expert j of sub-module m on task K's data.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub activation: Option<Vec<Vec<Vec<f64>>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<Trajectory>,
    /// Wall time per stage of the run (`task-00`, …), in seconds, in file order.
    pub wall_s: Seconds,
}

/// How the checkpoint of every task was chosen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    pub source: SelectionSource,
    /// The evaluated epochs E.
    pub epochs: Vec<u32>,
    /// S_{K,K,e}: one row per task, one entry per evaluated epoch.
    pub success: Vec<Vec<f64>>,
    /// Index into `epochs` of e*_K, the earliest best.
    pub chosen: Vec<usize>,
    /// Episodes per task behind every `success` entry.
    pub episodes: u32,
}

/// What the selection numbers are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SelectionSource {
    /// Closed-loop success in the simulator on the selection set of initial states.
    ClosedLoop,
    /// exp(−NLL) on held-out demonstrations: a proxy, never called success.
    HeldoutNll,
}

impl SelectionSource {
    pub fn describe(self) -> &'static str {
        match self {
            SelectionSource::ClosedLoop => "closed-loop success on the selection set of initial states",
            SelectionSource::HeldoutNll => "exp(−NLL) on held-out demonstrations (a proxy, not a success rate)",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Params {
    /// Trainable parameters while learning task K.
    pub trainable: Vec<u64>,
    /// All parameters of the policy.
    pub total: u64,
}

/// Router coefficients over one evaluation episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Position of the task in the learning order.
    pub task: usize,
    pub init_state: u32,
    /// Per step, the (M, D) coefficients flattened row-major.
    pub coefficients: Vec<Vec<f64>>,
}

/// Named durations in seconds, kept in the order of the file (a JSON object whose keys
/// must be unique). Used for `wall_s` and for the main job's stages file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Seconds(pub Vec<(String, f64)>);

impl Seconds {
    pub fn total(&self) -> f64 {
        self.0.iter().map(|(_, s)| s).sum()
    }
}

impl Serialize for Seconds {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (name, seconds) in &self.0 {
            map.serialize_entry(name, seconds)?;
        }
        map.end()
    }
}

impl<'de> Deserialize<'de> for Seconds {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct SecondsVisitor;
        impl<'de> Visitor<'de> for SecondsVisitor {
            type Value = Seconds;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an object of stage name → seconds")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Seconds, A::Error> {
                let mut out: Vec<(String, f64)> = Vec::new();
                while let Some((name, seconds)) = map.next_entry::<String, f64>()? {
                    if out.iter().any(|(n, _)| *n == name) {
                        return Err(serde::de::Error::custom(format!("duplicate key `{name}`")));
                    }
                    if !seconds.is_finite() || seconds < 0.0 {
                        return Err(serde::de::Error::custom(format!(
                            "`{name}`: {seconds} is not a duration in seconds"
                        )));
                    }
                    out.push((name, seconds));
                }
                Ok(Seconds(out))
            }
        }
        deserializer.deserialize_map(SecondsVisitor)
    }
}

/// A loaded, checked run.
#[derive(Debug, Clone)]
pub struct Run {
    /// The `results.json` it came from.
    pub path: PathBuf,
    pub results: Results,
    pub metrics: Metrics,
    /// Tasks with a finished row in `matrix` (κ, unless the run is still going).
    pub finished: usize,
}

impl Run {
    pub fn is_multitask(&self) -> bool {
        self.results.method == "multitask"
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
    let text = std::fs::read_to_string(path).map_err(|source| ReportError::Read { path: path.into(), source })?;
    let mut de = serde_json::Deserializer::from_str(&text);
    let value: T = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let field = e.path().to_string();
        ReportError::Field { path: path.into(), field, msg: e.into_inner().to_string() }
    })?;
    de.end().map_err(|e| ReportError::Field { path: path.into(), field: ".".into(), msg: e.to_string() })?;
    Ok(value)
}

/// Loads and checks a run (a run directory or a `results.json`) and computes its metrics.
pub fn load_run(path: &Path) -> Result<Run, ReportError> {
    let path = results_path(path);
    let results: Results = read_json(&path)?;
    let field_err = |field: String, msg: String| ReportError::Field { path: path.clone(), field, msg };
    let finished = check(&results).map_err(|(field, msg)| field_err(field, msg))?;
    let metrics = if results.method == "multitask" {
        metrics::multitask(&results.matrix[0])
    } else {
        metrics::lifelong(&SuccessData { curves: results.selection.success.clone(), matrix: results.matrix.clone() })
    }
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
    let multitask = r.method == "multitask";
    // Finished tasks: every per-task array has one entry per finished task.
    let finished = if multitask {
        match r.matrix.as_slice() {
            [row] if row.len() == kappa => {}
            [row] => return bad("matrix[0]", format!("{} entries for {kappa} tasks", row.len())),
            rows => return bad("matrix", format!("{} rows, a multitask run has one", rows.len())),
        }
        1
    } else {
        let finished = r.matrix.len();
        if finished == 0 {
            return bad("matrix", "no rows: no finished task");
        }
        if finished > kappa {
            return bad("matrix", format!("{finished} rows for {kappa} tasks"));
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

    let sel = &r.selection;
    if sel.epochs.is_empty() {
        return bad("selection.epochs", "no evaluated epochs");
    }
    if !sel.epochs.windows(2).all(|w| w[0] < w[1]) {
        return bad("selection.epochs", "not strictly increasing");
    }
    // A multitask run has its own selection curve only.
    if !multitask {
        count("selection.success", sel.success.len(), finished)?;
    } else if sel.success.is_empty() {
        return bad("selection.success", "no selection curve");
    }
    count("selection.chosen", sel.chosen.len(), sel.success.len())?;
    for (k, curve) in sel.success.iter().enumerate() {
        count(&format!("selection.success[{k}]"), curve.len(), sel.epochs.len())?;
        for (e, &v) in curve.iter().enumerate() {
            rate(format!("selection.success[{k}][{e}]"), v)?;
        }
        let earliest = metrics::chosen_epoch(curve).unwrap_or(0);
        if sel.chosen[k] != earliest {
            return bad(
                format!("selection.chosen[{k}]"),
                format!("{} but the earliest best of selection.success[{k}] is index {earliest}", sel.chosen[k]),
            );
        }
    }
    if sel.episodes == 0 {
        return bad("selection.episodes", "0 episodes");
    }
    if r.report_episodes == 0 {
        return bad("report_episodes", "0 episodes");
    }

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
    let needs_submodules = r.experts.is_some() || r.activation.is_some() || r.trajectory.is_some();
    let m = match &r.submodules {
        Some(names) if names.is_empty() => return bad("submodules", "empty"),
        Some(names) => names.len(),
        None if needs_submodules => {
            return bad("submodules", "missing, but experts, activation or trajectory is given")
        }
        None => 0,
    };
    if let Some(experts) = &r.experts {
        count("experts", experts.len(), finished)?;
        for (k, row) in experts.iter().enumerate() {
            count(&format!("experts[{k}]"), row.len(), m)?;
        }
    }
    if let Some(activation) = &r.activation {
        count("activation", activation.len(), finished)?;
        for (k, per_module) in activation.iter().enumerate() {
            count(&format!("activation[{k}]"), per_module.len(), m)?;
            for (j, row) in per_module.iter().enumerate() {
                let at = format!("activation[{k}][{j}]");
                if row.is_empty() {
                    return bad(at, "no experts");
                }
                if let Some(d) = r.experts.as_ref().and_then(|e| e.get(k)).and_then(|e| e.get(j)) {
                    if row.len() > *d as usize {
                        return bad(at, format!("{} coefficients but experts[{k}][{j}] = {d}", row.len()));
                    }
                }
                for (i, &c) in row.iter().enumerate() {
                    coefficient(format!("{at}[{i}]"), c)?;
                }
            }
        }
    }
    if let Some(t) = &r.trajectory {
        // A multitask run may record any task's episode; a lifelong run a finished task's.
        let limit = if multitask { kappa } else { finished };
        if t.task >= limit {
            return bad("trajectory.task", format!("{} but the run has {limit} finished tasks", t.task));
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
