//! The files a lifelong run shares between its programs (`pipelines/RUNS.md`), as serde
//! types with one owner: `RUN/results.json` ([`Results`], format `dmpel.results`), which
//! `dmpel-learn lifelong` writes and `dmpel-learn report` reads, and the evaluator's
//! report ([`EvalReport`], format `dmpel.eval`), which `tools/dmpel-sim eval` writes and
//! the learner reads.
//!
//! Both sides use these types, so a field the writer fills is a field the reader knows.
//! The checks beyond types (counts, ranges, the earliest best) live with the reader of
//! each file: [`crate::report::results`] for `results.json`, [`EvalReport::check`] for
//! the evaluator's report. Unknown keys are ignored on read.
//!
//! Tasks are named two ways: the suite's task id (`task_ids`, what the simulator calls
//! the task) and the position in the learning order (K, the index into `tasks`, the row
//! of `matrix`, the lifelong slot). A run need not learn tasks 0..κ−1 in that order.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::learn::method::Method;

/// The value of `results.json`'s `format`.
pub const FORMAT: &str = "dmpel.results";
/// The value of the evaluator's report's `format`.
pub const EVAL_FORMAT: &str = "dmpel.eval";

/// What `dmpel-learn lifelong` writes into `RUN/results.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Results {
    pub format: String,
    /// `dmpel`, `seqft-full`, `seqft-frozen`, `seqft-lora`, `er`, `ewc`, `tail`, `tail-paper`, `packnet`, `iscil`, `l2m`, `multitask`
    /// (a closed set: another name is an error naming the file and field)
    pub method: Method,
    pub suite: String,
    /// κ task names in learning order (every task of the run, finished or not).
    pub tasks: Vec<String>,
    /// Suite task ids, same order: `task_ids[K]` is the id of the task at position K.
    pub task_ids: Vec<u32>,
    pub selection: Selection,
    /// S_{l,K}: row l = after the task at position l, entry K ≤ l (positions), report set.
    /// Multitask: one row of κ. Empty (absent) when the run had no closed-loop evaluator.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub matrix: Vec<Vec<f64>>,
    /// Episodes per task behind every `matrix` entry; present exactly when `matrix` is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub report_episodes: Option<u32>,
    /// `failures[l][K]`: the failed report episodes behind `matrix[l][K]` by how they
    /// ended (null where the evaluator did not say); absent when no failed episode says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failures: Option<Vec<Vec<Option<Failures>>>>,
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
    /// state, fusion and head; L2M: its pool and keys), bytes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub storage_bytes: Option<Vec<u64>>,
    /// `activation[K][m][j]`: mean coefficient of expert j of sub-module m on task K's data.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub activation: Option<Vec<Vec<Vec<f64>>>>,
    /// DMPEL: `routing[l][m][j]`, the router after the last finished task (after its
    /// coefficient replay): mean coefficient of expert j of sub-module m on task l's
    /// replay samples. Whether one router routes different tasks to different experts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub routing: Option<Vec<Vec<Vec<f64>>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<Trajectory>,
    /// Mean training loss per task and epoch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub losses: Option<Vec<Vec<f64>>>,
    /// Gradient norms before clipping per task and epoch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_norm: Option<Vec<Vec<GradStats>>>,
    /// DMPEL: coefficient-replay loss per task and replay epoch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay_loss: Option<Vec<Vec<f64>>>,
    /// Wall time per stage of the run (`task-00`, …), in seconds, in file order.
    pub wall_s: Seconds,
}

/// How the checkpoint of every task was chosen. Which curves are present depends on
/// `source` (`pipelines/RUNS.md`): `success` and `episodes` for closed loop, `nll` for
/// held-out NLL, neither for the last epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    pub source: SelectionSource,
    /// The evaluated epochs E (`last`: the last epoch only).
    pub epochs: Vec<u32>,
    /// Closed loop: S_{K,K,e}, one row per task, one entry per evaluated epoch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success: Option<Vec<Vec<f64>>>,
    /// Held-out NLL: the mean NLL per action step on the held-out demos, one row per
    /// task, one entry per evaluated epoch (lower is better).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nll: Option<Vec<Vec<f64>>>,
    /// Index into `epochs` of e*_K: the earliest best (highest success, lowest NLL; `last`: the last).
    pub chosen: Vec<usize>,
    /// Closed loop: episodes per task behind every `success` entry.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes: Option<u32>,
}

/// What the selection numbers are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SelectionSource {
    /// Closed-loop success in the simulator on the selection set of initial states.
    ClosedLoop,
    /// NLL on held-out demonstrations: a proxy, never called success.
    HeldoutNll,
    /// No selection: the last epoch is kept.
    Last,
}

impl SelectionSource {
    pub fn name(self) -> &'static str {
        match self {
            SelectionSource::ClosedLoop => "closed-loop",
            SelectionSource::HeldoutNll => "heldout-nll",
            SelectionSource::Last => "last",
        }
    }

    pub fn describe(self) -> &'static str {
        match self {
            SelectionSource::ClosedLoop => "closed-loop success on the selection set of initial states",
            SelectionSource::HeldoutNll => "NLL on held-out demonstrations (a proxy, not a success rate)",
            SelectionSource::Last => "none: the last epoch is kept",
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

/// Gradient norms (before clipping) of the steps of one epoch: what the trainer counts
/// (`learn::train::Trainer::take_grad_stats`) and `results.json`'s `grad_norm` records.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GradStats {
    pub steps: usize,
    /// Mean and largest norm over the steps with a finite norm.
    pub mean: f64,
    pub max: f64,
    /// Steps whose norm exceeded the clip (scaled down).
    pub clipped: usize,
    /// Steps skipped for a non-finite norm.
    pub skipped: usize,
}

impl GradStats {
    /// `grad norm mean 3.2 max 41.0, clipped 2/120 steps` (and the skipped steps, if any).
    pub fn summary(&self) -> String {
        let skipped = if self.skipped > 0 { format!(", {} skipped (not finite)", self.skipped) } else { String::new() };
        format!(
            "grad norm mean {:.3} max {:.3}, clipped {}/{} steps{skipped}",
            self.mean, self.max, self.clipped, self.steps
        )
    }
}

/// Router coefficients over one evaluation episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Position of the task in the learning order (index into `tasks`).
    pub task: usize,
    /// The task's suite id (`task_ids[task]`). Absent in files written before it was
    /// recorded (their runs learned tasks 0..κ−1 in order).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task_id: Option<u32>,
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

/// Which fixed initial states an evaluation runs on (`tools/dmpel-sim eval --split`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// The selection set (LIBERO's states 0–24): choosing a task's epoch.
    Selection,
    /// The report set (states 25–49): the success matrix after every task.
    Report,
}

impl Split {
    /// The evaluator's `--split` and the report's `split`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Selection => "selection",
            Split::Report => "report",
        }
    }
}

/// What `tools/dmpel-sim eval --out FILE` writes (`pipelines/RUNS.md`): the fields the
/// learner uses; the others (policy, render meshes, videos, …) are ignored here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub format: String,
    pub suite: String,
    pub split: Split,
    pub episodes_per_task: u32,
    /// One entry per task asked, in the order of `--tasks`.
    pub tasks: Vec<EvalTask>,
    /// With `--record-coefficients`: the first episode of the first task.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coefficients: Option<EvalCoefficients>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalTask {
    /// The suite's task id (`--tasks`).
    pub task_id: u32,
    /// The lifelong slot it ran with (`--slots`): the learner passes the position in the
    /// learning order.
    pub slot: usize,
    pub success_rate: f64,
    #[serde(default)]
    pub episodes: Vec<EvalEpisode>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalEpisode {
    pub init_state: u32,
    pub success: bool,
    pub steps: u32,
    /// How a failed episode ended (the evaluator's privileged view; pick-and-place goals
    /// of evaluators that record it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure: Option<Failure>,
}

/// How a failed episode ended (`pipelines/RUNS.md`, `tools/sim/dmpel_sim/outcome.py`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Failure {
    /// The goal object never rose 3 cm: the grasp failed or never happened.
    NotLifted,
    /// It rose, and is back down at the end.
    Dropped,
    /// It rose and is still up at the end.
    Held,
    /// A class this reader does not know (kept as a count, not refused).
    #[serde(other)]
    Other,
}

/// The failed report episodes of one success-matrix entry, by how they ended.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Failures {
    pub not_lifted: u32,
    pub dropped: u32,
    pub held: u32,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub other: u32,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

impl Failures {
    /// Failed episodes of every class.
    pub fn total(&self) -> u32 {
        self.not_lifted + self.dropped + self.held + self.other
    }

    /// "2 not lifted, 1 dropped" (classes with a count only; "none" without any).
    pub fn describe(&self) -> String {
        let parts: Vec<String> =
            [(self.not_lifted, "not lifted"), (self.dropped, "dropped"), (self.held, "held"), (self.other, "other")]
                .iter()
                .filter(|(n, _)| *n > 0)
                .map(|(n, what)| format!("{n} {what}"))
                .collect();
        if parts.is_empty() {
            "none".into()
        } else {
            parts.join(", ")
        }
    }
}

impl EvalTask {
    /// The failed episodes by class; None when a failed episode has no class (an evaluator
    /// that does not record outcomes).
    pub fn failures(&self) -> Option<Failures> {
        let mut f = Failures::default();
        for e in self.episodes.iter().filter(|e| !e.success) {
            match e.failure? {
                Failure::NotLifted => f.not_lifted += 1,
                Failure::Dropped => f.dropped += 1,
                Failure::Held => f.held += 1,
                Failure::Other => f.other += 1,
            }
        }
        Some(f)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalCoefficients {
    /// The suite's task id of the recorded episode.
    pub task_id: u32,
    pub init_state: u32,
    /// Per step, the (M, D) coefficients flattened row-major.
    pub steps: Vec<Vec<f64>>,
}

impl EvalReport {
    /// Checks the report against what was asked: `tasks` as (suite task id, slot) in
    /// order, the split. Errors are (field, message).
    pub fn check(&self, asked: &[(u32, usize)], split: Split) -> Result<(), (String, String)> {
        if self.format != EVAL_FORMAT {
            return Err(("format".into(), format!("expected \"{EVAL_FORMAT}\", found \"{}\"", self.format)));
        }
        if self.split != split {
            return Err(("split".into(), format!("\"{}\", but \"{}\" was asked", self.split.name(), split.name())));
        }
        if self.tasks.len() != asked.len() {
            return Err(("tasks".into(), format!("{} tasks evaluated, {} asked", self.tasks.len(), asked.len())));
        }
        for (i, (t, &(id, slot))) in self.tasks.iter().zip(asked).enumerate() {
            if t.task_id != id {
                return Err((format!("tasks[{i}].task_id"), format!("{}, but task {id} was asked", t.task_id)));
            }
            if t.slot != slot {
                return Err((format!("tasks[{i}].slot"), format!("{}, but slot {slot} was asked", t.slot)));
            }
            if !(0.0..=1.0).contains(&t.success_rate) {
                return Err((
                    format!("tasks[{i}].success_rate"),
                    format!("{} is not a success rate in [0, 1]", t.success_rate),
                ));
            }
        }
        if let Some(c) = &self.coefficients {
            if !self.tasks.iter().any(|t| t.task_id == c.task_id) {
                return Err(("coefficients.task_id".into(), format!("{}: not an evaluated task", c.task_id)));
            }
        }
        Ok(())
    }

    /// The success rates, in the order of `tasks`.
    pub fn rates(&self) -> Vec<f64> {
        self.tasks.iter().map(|t| t.success_rate).collect()
    }

    /// Every task's failures by class ([`EvalTask::failures`]), in the order of `tasks`.
    pub fn failures(&self) -> Vec<Option<Failures>> {
        self.tasks.iter().map(EvalTask::failures).collect()
    }

    /// The recorded episode as a `results.json` trajectory: the task's position is the
    /// slot it was evaluated with.
    pub fn trajectory(&self) -> Option<Trajectory> {
        let c = self.coefficients.as_ref()?;
        let t = self.tasks.iter().find(|t| t.task_id == c.task_id)?;
        Some(Trajectory {
            task: t.slot,
            task_id: Some(c.task_id),
            init_state: c.init_state,
            coefficients: c.steps.clone(),
        })
    }
}

/// Reads an evaluator's report and checks it against what was asked
/// ([`EvalReport::check`]); errors name the file and the field.
pub fn read_eval(path: &Path, asked: &[(u32, usize)], split: Split) -> Result<EvalReport, JsonError> {
    let text = std::fs::read_to_string(path).map_err(|source| JsonError::Read { path: path.into(), source })?;
    parse_eval(path, &text, asked, split)
}

/// [`read_eval`] on the text of `path`.
pub fn parse_eval(path: &Path, text: &str, asked: &[(u32, usize)], split: Split) -> Result<EvalReport, JsonError> {
    let report: EvalReport = parse_json(path, text)?;
    report.check(asked, split).map_err(|(field, msg)| JsonError::Field { path: path.into(), field, msg })?;
    Ok(report)
}

/// A JSON file that could not be read into its type.
#[derive(Debug, thiserror::Error)]
pub enum JsonError {
    #[error("cannot read {}: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    /// `field` is a path into the JSON (`selection.success[1][0]`), `.` for the whole file.
    #[error("{}", field_message(path, field, msg))]
    Field { path: PathBuf, field: String, msg: String },
}

/// `PATH: FIELD: MSG` (`PATH: MSG` for the whole file).
pub fn field_message(path: &Path, field: &str, msg: &str) -> String {
    if field.is_empty() || field == "." {
        format!("{}: {msg}", path.display())
    } else {
        format!("{}: {field}: {msg}", path.display())
    }
}

/// Reads one JSON file into `T`; errors name the file and the field (`selection.success[1][0]`).
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, JsonError> {
    let text = std::fs::read_to_string(path).map_err(|source| JsonError::Read { path: path.into(), source })?;
    parse_json(path, &text)
}

/// Parses `text` (the contents of `path`) into `T`; errors as [`read_json`]'s.
pub fn parse_json<T: serde::de::DeserializeOwned>(path: &Path, text: &str) -> Result<T, JsonError> {
    let mut de = serde_json::Deserializer::from_str(text);
    let value: T = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let field = e.path().to_string();
        JsonError::Field { path: path.into(), field, msg: e.into_inner().to_string() }
    })?;
    de.end().map_err(|e| JsonError::Field { path: path.into(), field: ".".into(), msg: e.to_string() })?;
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    const REPORT: &str = r#"{"format": "dmpel.eval", "policy": "run/task-01", "suite": "libero_object",
        "split": "report", "episodes_per_task": 2, "max_steps": 280, "wall_s": 3.5, "render_meshes": "simplified",
        "tasks": [
          {"task_id": 2, "slot": 0, "name": "a", "success_rate": 0.5,
           "episodes": [{"init_state": 25, "success": true, "steps": 10}, {"init_state": 26, "success": false, "steps": 280}]},
          {"task_id": 0, "slot": 1, "name": "b", "success_rate": 1.0, "episodes": []}],
        "coefficients": {"task_id": 2, "init_state": 25, "steps": [[0.5, 1.0]]}}"#;

    fn eval_err(text: &str, asked: &[(u32, usize)]) -> String {
        let path = Path::new("/run/task-01/eval-report.json");
        match parse_eval(path, text, asked, Split::Report) {
            Ok(r) => panic!("accepted: {r:?}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn an_eval_report_reads_as_asked_and_its_episode_is_placed_by_slot() {
        let r = parse_eval(Path::new("e.json"), REPORT, &[(2, 0), (0, 1)], Split::Report).unwrap();
        assert_eq!(r.rates(), [0.5, 1.0]);
        assert_eq!(r.tasks[0].episodes.len(), 2);
        let t = r.trajectory().unwrap();
        assert_eq!((t.task, t.task_id, t.init_state, t.coefficients), (0, Some(2), 25, vec![vec![0.5, 1.0]]));
    }

    #[test]
    fn failed_episodes_are_counted_by_how_they_ended_and_unknown_classes_are_kept() {
        // the fixture's failed episode has no class: an evaluator that does not record outcomes
        let r = parse_eval(Path::new("e.json"), REPORT, &[(2, 0), (0, 1)], Split::Report).unwrap();
        assert_eq!(r.failures(), [None, Some(Failures::default())]);
        let episodes = r#"[{"init_state": 25, "success": false, "steps": 280, "lift_m": 0.004, "failure": "not-lifted"},
            {"init_state": 26, "success": false, "steps": 280, "failure": "dropped"},
            {"init_state": 27, "success": false, "steps": 280, "failure": "held"},
            {"init_state": 28, "success": false, "steps": 280, "failure": "stuck-in-drawer"},
            {"init_state": 29, "success": false, "steps": 280, "failure": "not-lifted"},
            {"init_state": 30, "success": true, "steps": 99, "lift_m": 0.2}]"#;
        let text = REPORT.replacen(
            r#"[{"init_state": 25, "success": true, "steps": 10}, {"init_state": 26, "success": false, "steps": 280}]"#,
            episodes,
            1,
        );
        let r = parse_eval(Path::new("e.json"), &text, &[(2, 0), (0, 1)], Split::Report).unwrap();
        let f = r.failures()[0].unwrap();
        assert_eq!(f, Failures { not_lifted: 2, dropped: 1, held: 1, other: 1 });
        assert_eq!(f.describe(), "2 not lifted, 1 dropped, 1 held, 1 other");
        assert_eq!(Failures::default().describe(), "none");
    }

    #[test]
    fn a_bad_eval_report_names_the_file_and_the_field() {
        let msg = eval_err(REPORT, &[(0, 0), (2, 1)]);
        assert_eq!(msg, "/run/task-01/eval-report.json: tasks[0].task_id: 2, but task 0 was asked");
        let msg = eval_err(REPORT, &[(2, 1), (0, 1)]);
        assert!(msg.contains("tasks[0].slot"), "{msg}");
        let msg = eval_err(REPORT, &[(2, 0)]);
        assert!(msg.contains(": tasks: 2 tasks evaluated, 1 asked"), "{msg}");
        let msg = eval_err(&REPORT.replace("\"success_rate\": 1.0", "\"success_rate\": 1.5"), &[(2, 0), (0, 1)]);
        assert!(msg.contains("tasks[1].success_rate: 1.5 is not a success rate"), "{msg}");
        let msg = eval_err(&REPORT.replace("\"success_rate\": 0.5", "\"success_rate\": \"half\""), &[(2, 0), (0, 1)]);
        assert!(msg.starts_with("/run/task-01/eval-report.json: tasks[0].success_rate: invalid type"), "{msg}");
        let msg = eval_err(&REPORT.replace("\"split\": \"report\"", "\"split\": \"selection\""), &[(2, 0), (0, 1)]);
        assert!(msg.contains(": split: \"selection\", but \"report\" was asked"), "{msg}");
        let msg = eval_err(
            &REPORT.replace("\"task_id\": 2, \"init_state\"", "\"task_id\": 7, \"init_state\""),
            &[(2, 0), (0, 1)],
        );
        assert!(msg.contains("coefficients.task_id: 7: not an evaluated task"), "{msg}");
    }
}
