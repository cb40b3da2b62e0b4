//! The closed-loop evaluator as a subprocess: `tools/dmpel-sim eval` on a checkpoint
//! folder (pipelines/RUNS.md), its report read back as a typed [`EvalReport`] checked
//! against the tasks and slots asked.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context};

use super::config::EvalConfig;
use super::Ctx;
use crate::results::{self, EvalReport, Split};

impl Split {
    /// Episodes per task on this split.
    fn episodes(self, eval: &EvalConfig) -> usize {
        match self {
            Split::Selection => eval.selection_episodes,
            Split::Report => eval.report_episodes,
        }
    }
}

/// One evaluation: the checked report, and the whole file as written (fields the
/// learner does not use too), which `eval-selection.json` keeps.
pub struct Evaluation {
    pub report: EvalReport,
    pub raw: serde_json::Value,
}

impl Evaluation {
    /// Success rate per task asked, in the order asked.
    pub fn rates(&self) -> Vec<f64> {
        self.report.rates()
    }
}

/// Closed-loop success of the checkpoint `ckpt` on tasks (suite id, slot) on `split`,
/// written to `ckpt/eval-<split>.json`; the coefficient trajectory too when `record`.
pub fn closed_loop(
    ctx: &Ctx,
    eval: &EvalConfig,
    ckpt: &Path,
    tasks: &[(usize, usize)],
    split: Split,
    record: bool,
) -> anyhow::Result<Evaluation> {
    let (seed, log) = (ctx.cfg.seed, ctx.log);
    let split_name = split.name();
    let out = ckpt.join(format!("eval-{split_name}.json"));
    let ids: Vec<String> = tasks.iter().map(|t| t.0.to_string()).collect();
    let slots: Vec<String> = tasks.iter().map(|t| t.1.to_string()).collect();
    let mut cmd = Command::new(&eval.program);
    cmd.arg("eval")
        .arg("--policy")
        .arg(ckpt)
        .args(["--suite", &eval.suite, "--tasks", &ids.join(","), "--slots", &slots.join(",")])
        .args(["--split", split_name, "--episodes", &split.episodes(eval).to_string()])
        .args(["--workers", &eval.workers.to_string()])
        .args(["--seed", &seed.to_string()])
        .arg("--out")
        .arg(&out);
    if let Some(m) = eval.max_steps {
        cmd.args(["--max-steps", &m.to_string()]);
    }
    if let Some(a) = eval.action {
        cmd.args(["--action", a.name()]);
    }
    if let Some(r) = eval.render_meshes {
        cmd.args(["--render-meshes", r.name()]);
    }
    if record {
        cmd.arg("--record-coefficients");
    }
    let t0 = Instant::now();
    let status = cmd.status().with_context(|| format!("cannot run the evaluator {}", eval.program.display()))?;
    if !status.success() {
        bail!("the evaluator {} failed ({status}) on {}", eval.program.display(), ckpt.display());
    }
    let text = std::fs::read_to_string(&out).with_context(|| format!("{}: cannot read", out.display()))?;
    let report = results::parse_eval(&out, &text, &eval_tasks(tasks)?, split)?;
    let raw: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: not JSON", out.display()))?;
    let evaluation = Evaluation { report, raw };
    log(format!(
        "  eval {split_name} on tasks {:?}: {:?} ({:.0}s)",
        ids,
        evaluation.rates(),
        t0.elapsed().as_secs_f64()
    ));
    Ok(evaluation)
}

/// (suite task id, slot) pairs as the evaluator's report records them.
pub fn eval_tasks(tasks: &[(usize, usize)]) -> anyhow::Result<Vec<(u32, usize)>> {
    tasks.iter().map(|&(id, slot)| Ok((u32::try_from(id).context("task id")?, slot))).collect()
}

/// The report evaluation the task folder `dir` holds (`eval-report.json`), checked
/// against the tasks `seen`.
pub fn read_report(dir: &Path, seen: &[(u32, usize)]) -> anyhow::Result<EvalReport> {
    Ok(results::read_eval(&dir.join("eval-report.json"), seen, Split::Report)?)
}
