//! `results.json` (pipelines/RUNS.md) from the finished tasks' states and report
//! evaluations, as [`crate::results::Results`]: the type the report reads.

use std::path::PathBuf;

use anyhow::Context;

use super::config::{LifelongConfig, Method};
use super::evaluator::{eval_tasks, read_report};
use super::rundir::{task_dir, write_atomic, TaskState};
use super::Ctx;
use crate::learn::data::{Manifest, TaskData};
use crate::learn::policy::SUBMODULES;
use crate::results::{self, EvalReport, Params, Results, Seconds, SelectionSource};

/// Gathers every finished task's records into `results.json` (pipelines/RUNS.md).
pub fn write_results(ctx: &Ctx, all: &[TaskData], manifest: &Manifest) -> anyhow::Result<PathBuf> {
    let cfg = ctx.cfg;
    let ids: Vec<(u32, usize)> =
        eval_tasks(&all.iter().enumerate().map(|(k, t)| (t.spec.task_id, k)).collect::<Vec<_>>())?;
    let mut states: Vec<TaskState> = Vec::new();
    let mut reports: Vec<EvalReport> = Vec::new();
    for k in 0..all.len() {
        let dir = task_dir(ctx.run, k);
        let state = dir.join("state.json");
        if !state.exists() {
            continue;
        }
        states.push(results::read_json(&state)?);
        if cfg.eval.is_some() {
            // the report evaluation after the task at position k: tasks 0..=k (multitask: all)
            let seen = if cfg.method == Method::Multitask { &ids[..] } else { &ids[..=k] };
            reports.push(read_report(&dir, seen)?);
        }
    }
    let res = build_results(cfg, manifest, &states, &reports)?;
    let path = ctx.run.join("results.json");
    write_atomic(&path, &serde_json::to_string_pretty(&res)?)?;
    Ok(path)
}

/// `results.json` from the finished tasks' states (in learning order) and, with a
/// closed-loop evaluator, their report evaluations (one per state).
fn build_results(
    cfg: &LifelongConfig,
    manifest: &Manifest,
    states: &[TaskState],
    reports: &[EvalReport],
) -> anyhow::Result<Results> {
    let u32s = |v: &[usize]| v.iter().map(|&n| u32::try_from(n)).collect::<Result<Vec<u32>, _>>();
    let u64s = |f: fn(&TaskState) -> usize| states.iter().map(|s| f(s) as u64).collect::<Vec<_>>();
    let per_task = |f: fn(&TaskState) -> Vec<f64>| states.iter().map(f).collect::<Vec<_>>();
    let source = cfg.selection.source();
    let chosen: Vec<usize> = match source {
        SelectionSource::Last => vec![0; states.len()],
        _ => states
            .iter()
            .map(|s| {
                s.evaluated_epochs
                    .iter()
                    .position(|&e| e == s.chosen_epoch)
                    .with_context(|| format!("task {}: chosen epoch {} was not evaluated", s.slot, s.chosen_epoch))
            })
            .collect::<anyhow::Result<_>>()?,
    };
    let epochs = match (source, states.first()) {
        (_, None) => Vec::new(),
        (SelectionSource::Last, Some(s)) => vec![u32::try_from(s.chosen_epoch)?],
        (_, Some(s)) => u32s(&s.evaluated_epochs)?,
    };
    let closed = source == SelectionSource::ClosedLoop;
    let selection = results::Selection {
        source,
        epochs,
        success: closed.then(|| per_task(|s| s.scores.clone())),
        nll: (source == SelectionSource::HeldoutNll).then(|| per_task(|s| s.scores.clone())),
        chosen,
        episodes: if closed {
            let eval = cfg.eval.as_ref().context("--selection closed-loop needs the evaluator")?;
            Some(u32::try_from(eval.selection_episodes)?)
        } else {
            None
        },
    };
    let matrix: Vec<Vec<f64>> = reports.iter().map(EvalReport::rates).collect();
    let failures: Vec<Vec<_>> = reports.iter().map(EvalReport::failures).collect();
    // present once a failed report episode says how it ended
    let failures = failures.iter().flatten().any(|f| f.is_some_and(|f| f.total() > 0)).then_some(failures);
    let report_episodes = match (&cfg.eval, matrix.is_empty()) {
        (Some(eval), false) => Some(u32::try_from(eval.report_episodes)?),
        _ => None,
    };
    let experts = cfg.method.uses_experts().then(|| {
        states
            .iter()
            .map(|s| {
                let sizes = if s.experts_per_group.is_empty() {
                    vec![s.experts; SUBMODULES.len()]
                } else {
                    s.experts_per_group.clone()
                };
                sizes.iter().map(|&n| n as u32).collect()
            })
            .collect()
    });
    let dmpel = cfg.method == Method::Dmpel;
    Ok(Results {
        format: results::FORMAT.into(),
        method: cfg.method,
        suite: manifest.suite.clone(),
        tasks: manifest.tasks.iter().map(|t| t.name.clone()).collect(),
        task_ids: u32s(&manifest.tasks.iter().map(|t| t.task_id).collect::<Vec<_>>())?,
        selection,
        matrix,
        report_episodes,
        failures,
        params: Params { trainable: u64s(|s| s.trainable), total: states.last().map_or(0, |s| s.total as u64) },
        submodules: cfg.method.uses_experts().then(|| SUBMODULES.iter().map(|s| s.to_string()).collect()),
        experts,
        replay_bytes: dmpel.then(|| u64s(|s| s.replay_bytes)),
        er_bytes: dmpel.then(|| u64s(|s| s.er_bytes)),
        storage_bytes: matches!(cfg.method, Method::Packnet | Method::Iscil | Method::TailPaper | Method::L2m)
            .then(|| u64s(|s| s.storage_bytes)),
        activation: matches!(cfg.method, Method::Dmpel | Method::L2m)
            .then(|| states.iter().map(|s| s.activation.clone()).collect()),
        routing: states.last().filter(|s| dmpel && !s.routing.is_empty()).map(|s| s.routing.clone()),
        // the report evaluation after the last finished task records the episode
        trajectory: if dmpel { reports.last().and_then(EvalReport::trajectory) } else { None },
        losses: Some(per_task(|s| s.losses.clone())),
        grad_norm: Some(states.iter().map(|s| s.grad_norms.clone()).collect()),
        replay_loss: dmpel.then(|| per_task(|s| s.replay_loss.clone())),
        wall_s: Seconds(states.iter().map(|s| (format!("task-{:02}", s.slot), s.wall_s)).collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::super::config::{EvalConfig, Selection};
    use super::*;
    use crate::learn::data::{TaskSpec, MANIFEST_FORMAT};
    use crate::results::{EvalCoefficients, EvalTask, EVAL_FORMAT};

    /// Suite tasks 2 then 0: positions and suite ids differ.
    fn manifest() -> Manifest {
        let task = |task_id: usize, name: &str| TaskSpec {
            task_id,
            name: name.into(),
            prepared: PathBuf::from(format!("{name}.mcap")),
            cache: None,
        };
        Manifest {
            format: MANIFEST_FORMAT.into(),
            suite: "libero_object".into(),
            tasks: vec![task(2, "task two"), task(0, "task zero")],
        }
    }

    fn state(slot: usize, scores: [f64; 2], chosen_epoch: usize) -> TaskState {
        let d = slot + 1;
        TaskState {
            slot,
            epochs: 2,
            losses: vec![1.0, 0.5],
            evaluated_epochs: vec![1, 2],
            scores: scores.to_vec(),
            chosen_epoch,
            trainable: 100 + slot,
            total: 1000,
            experts: d,
            experts_per_group: vec![d; SUBMODULES.len()],
            replay_bytes: 64 * d,
            er_bytes: 1000 * d,
            replay_loss: vec![0.1],
            activation: vec![vec![0.5; d]; SUBMODULES.len()],
            wall_s: 10.0 + slot as f64,
            ..Default::default()
        }
    }

    /// The evaluator's report after the task at position `k`: tasks 0..=k of the order
    /// with their slots; the episode recorded is the first task's (as `tools/dmpel-sim` does).
    fn report(k: usize, rates: &[f64]) -> EvalReport {
        let ids = [2, 0];
        EvalReport {
            format: EVAL_FORMAT.into(),
            suite: "libero_object".into(),
            split: crate::results::Split::Report,
            episodes_per_task: 4,
            tasks: (0..=k)
                .map(|j| EvalTask { task_id: ids[j], slot: j, success_rate: rates[j], episodes: Vec::new() })
                .collect(),
            coefficients: Some(EvalCoefficients {
                task_id: ids[0],
                init_state: 25,
                steps: vec![vec![0.5; SUBMODULES.len() * (k + 1)]; 3],
            }),
        }
    }

    fn closed_loop_config() -> LifelongConfig {
        let mut cfg = LifelongConfig::new(Method::Dmpel);
        cfg.selection = Selection::ClosedLoop;
        cfg.eval = Some(EvalConfig {
            program: PathBuf::from("tools/dmpel-sim"),
            suite: "libero_object".into(),
            workers: 1,
            selection_episodes: 3,
            report_episodes: 4,
            max_steps: None,
            action: None,
            render_meshes: None,
        });
        cfg
    }

    #[test]
    fn closed_loop_results_round_trip_through_the_report_loader() {
        let cfg = closed_loop_config();
        let states = [state(0, [0.2, 0.6], 2), state(1, [0.4, 0.4], 1)];
        let reports = [report(0, &[0.5]), report(1, &[0.25, 0.75])];
        let res = build_results(&cfg, &manifest(), &states, &reports).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let text = serde_json::to_string_pretty(&res).unwrap();
        std::fs::write(dir.path().join("results.json"), &text).unwrap();
        let run = crate::report::load_run(dir.path()).unwrap();
        assert_eq!(run.results, res, "what is read is what was written");
        assert_eq!((run.finished, run.is_partial()), (2, false));

        // the fields a closed-loop DMPEL run has always written, and their values
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        let mut want = vec![
            "activation",
            "er_bytes",
            "experts",
            "format",
            "grad_norm",
            "losses",
            "matrix",
            "method",
            "params",
            "replay_bytes",
            "replay_loss",
            "report_episodes",
            "selection",
            "submodules",
            "suite",
            "task_ids",
            "tasks",
            "trajectory",
            "wall_s",
        ];
        want.sort_unstable();
        let mut keys = keys;
        keys.sort_unstable();
        assert_eq!(keys, want);
        assert_eq!(
            v["selection"],
            serde_json::json!({"source": "closed-loop", "epochs": [1, 2], "success": [[0.2, 0.6], [0.4, 0.4]],
                               "chosen": [1, 0], "episodes": 3})
        );
        assert_eq!(v["matrix"], serde_json::json!([[0.5], [0.25, 0.75]]));
        assert_eq!(v["task_ids"], serde_json::json!([2, 0]));
        assert_eq!(v["tasks"], serde_json::json!(["task two", "task zero"]));
        assert_eq!(v["report_episodes"], 4);
        assert_eq!(v["wall_s"], serde_json::json!({"task-00": 10.0, "task-01": 11.0}));
        assert_eq!(v["experts"], serde_json::json!([vec![1; 6], vec![2; 6]]));

        // the recorded episode is of suite task 2, the task at position 0
        let t = run.results.trajectory.as_ref().unwrap();
        assert_eq!((t.task, t.task_id, t.init_state), (0, Some(2), 25));
        assert_eq!(t.coefficients.len(), 3);

        // metrics over positions: e* = 1, 0; S(0,0) = 0.5, S(1,1) = 0.75, S(1,0) = 0.25
        // FWT = ((0.2 + 0.5)/2 + (0.75 + 0.75)/2)/2 = 0.55, NBT = (0.5 − 0.25)/2 = 0.125,
        // Final SR = (0.25 + 0.75)/2 = 0.5
        let m = run.metrics.unwrap();
        assert!((m.fwt.unwrap() - 0.55).abs() < 1e-12, "{m:?}");
        assert!((m.nbt.unwrap() - 0.125).abs() < 1e-12, "{m:?}");
        assert!((m.final_sr - 0.5).abs() < 1e-12, "{m:?}");
    }

    #[test]
    fn failed_episodes_by_class_reach_results_and_the_report() {
        use crate::results::{EvalEpisode, Failure, Failures};
        let cfg = closed_loop_config();
        let states = [state(0, [0.2, 0.6], 2), state(1, [0.4, 0.4], 1)];
        let ep = |init_state, failure: Option<Failure>| EvalEpisode {
            init_state,
            success: failure.is_none(),
            steps: if failure.is_none() { 100 } else { 280 },
            failure,
        };
        let mut reports = [report(0, &[0.5]), report(1, &[0.25, 0.75])];
        reports[1].tasks[0].episodes = vec![
            ep(25, Some(Failure::NotLifted)),
            ep(26, Some(Failure::NotLifted)),
            ep(27, Some(Failure::Held)),
            ep(28, None),
        ];
        reports[1].tasks[1].episodes = vec![ep(25, None), ep(26, Some(Failure::Dropped)), ep(27, None), ep(28, None)];
        let res = build_results(&cfg, &manifest(), &states, &reports).unwrap();
        let f = |not_lifted, dropped, held| Some(Failures { not_lifted, dropped, held, other: 0 });
        // the first report's task has no episodes listed: nothing failed there
        assert_eq!(res.failures, Some(vec![vec![f(0, 0, 0)], vec![f(2, 0, 1), f(0, 1, 0)]]));
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("results.json"), serde_json::to_string(&res).unwrap()).unwrap();
        let run = crate::report::load_run(dir.path()).unwrap();
        let (md, _) = crate::report::render(std::slice::from_ref(&run), None);
        assert!(md.contains("failed at S(last,K)"), "{md}");
        assert!(md.contains("| 2 not lifted, 1 held |") && md.contains("| 1 dropped |"), "{md}");

        // more failures than report episodes is refused, naming the entry
        let mut bad = res.clone();
        bad.failures.as_mut().unwrap()[1][0] = f(3, 1, 1);
        std::fs::write(dir.path().join("results.json"), serde_json::to_string(&bad).unwrap()).unwrap();
        let msg = crate::report::load_run(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("failures[1][0]: 5 failed episodes of 4"), "{msg}");

        // an evaluator that does not classify: no `failures`
        let res = build_results(&cfg, &manifest(), &states, &[report(0, &[0.5]), report(1, &[0.25, 0.75])]).unwrap();
        assert_eq!(res.failures, None);
    }

    #[test]
    fn a_partial_run_lists_every_task_and_loads_as_partial() {
        let cfg = closed_loop_config();
        let res = build_results(&cfg, &manifest(), &[state(0, [0.2, 0.6], 2)], &[report(0, &[0.5])]).unwrap();
        assert_eq!(res.tasks.len(), 2);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("results.json"), serde_json::to_string(&res).unwrap()).unwrap();
        let run = crate::report::load_run(dir.path()).unwrap();
        assert_eq!((run.finished, run.is_partial()), (1, true));
    }

    #[test]
    fn heldout_and_last_selection_record_their_own_curves() {
        let mut cfg = LifelongConfig::new(Method::Er);
        cfg.selection = Selection::HeldoutNll;
        // NLL: lower is better; task 1's ties keep the earliest
        let states = [state(0, [-1.5, -2.0], 2), state(1, [0.3, 0.3], 1)];
        let res = build_results(&cfg, &manifest(), &states, &[]).unwrap();
        let sel = &res.selection;
        assert_eq!(sel.source, SelectionSource::HeldoutNll);
        assert_eq!(sel.nll, Some(vec![vec![-1.5, -2.0], vec![0.3, 0.3]]));
        assert_eq!((sel.success.as_ref(), sel.episodes, &sel.chosen), (None, None, &vec![1, 0]));
        assert!(res.matrix.is_empty() && res.report_episodes.is_none());

        cfg.selection = Selection::Last;
        let states = [state(0, [0.0, 0.0], 2), state(1, [0.0, 0.0], 2)];
        let res = build_results(&cfg, &manifest(), &states, &[]).unwrap();
        let sel = &res.selection;
        assert_eq!((sel.source, &sel.epochs, &sel.chosen), (SelectionSource::Last, &vec![2], &vec![0, 0]));
        assert!(sel.success.is_none() && sel.nll.is_none() && sel.episodes.is_none());
    }
}
