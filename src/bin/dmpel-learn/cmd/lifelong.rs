//! `dmpel-learn lifelong`: tasks one at a time from a pretrained policy. The method's
//! settings are `LifelongConfig`'s own flags and defaults; this module adds the shared
//! optimiser flags, the evaluator and the run directory.

use std::path::PathBuf;

use anyhow::Context;
use dmpel::learn::data::Manifest;
use dmpel::learn::gmm::ActionChoice;
use dmpel::learn::lifelong::{self, EvalConfig, LifelongConfig, RunOptions, Selection};
use dmpel::learn::render::RenderMeshes;

use super::{check_min_std, DataArgs, OptimArgs};
use crate::{log, UsageError};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    data: DataArgs,
    /// The pretrained checkpoint (`dmpel-learn pretrain -o`)
    #[arg(long)]
    pretrained: PathBuf,
    #[command(flatten)]
    config: LifelongConfig,
    #[command(flatten)]
    optim: OptimArgs,
    #[command(flatten)]
    sim: SimArgs,
    /// Run directory
    #[arg(short, long)]
    out: PathBuf,
    /// Continue a run that stopped (same settings)
    #[arg(long)]
    resume: bool,
    #[arg(long, conflicts_with = "resume")]
    overwrite: bool,
    /// Stop after this many tasks (the run can be resumed)
    #[arg(long)]
    stop_after: Option<usize>,
}

/// The closed-loop evaluator (`EvalConfig`).
#[derive(clap::Args)]
struct SimArgs {
    /// The closed-loop evaluator (`tools/dmpel-sim`); with it, every task is evaluated after training
    #[arg(long)]
    sim: Option<PathBuf>,
    #[arg(long, default_value_t = EvalConfig::DEFAULT_WORKERS)]
    sim_workers: usize,
    #[arg(long, default_value_t = EvalConfig::DEFAULT_SELECTION_EPISODES)]
    selection_episodes: usize,
    #[arg(long, default_value_t = EvalConfig::DEFAULT_REPORT_EPISODES)]
    report_episodes: usize,
    #[arg(long)]
    max_steps: Option<usize>,
    /// How the evaluator's policy reads actions (passed as `eval --action`); default: the
    /// evaluator's own (the likeliest mode's mean)
    #[arg(long, value_enum)]
    eval_action: Option<ActionChoice>,
    /// Visual meshes the evaluator's cameras draw (passed as `eval --render-meshes`);
    /// default: what the training demos record. The other kind is allowed, with a warning
    #[arg(long, value_enum)]
    render_meshes: Option<RenderMeshes>,
}

impl SimArgs {
    /// The evaluator of a run on `manifest`'s suite, if one was given; warns when its
    /// render differs from the demos'.
    fn config(self, manifest: &Manifest) -> anyhow::Result<Option<EvalConfig>> {
        let trained_on = training_render(manifest)?;
        let render_meshes = self.render_meshes.or(trained_on);
        if let (Some(t), Some(e)) = (trained_on, render_meshes) {
            if t != e && self.sim.is_some() {
                eprintln!(
                    "warning: the demos were rendered with {} meshes and the evaluation draws {} meshes: the \
                     policy will see images unlike its training data\nhint: pass --render-meshes {} (or \
                     regenerate the demos with tools/dmpel-sim generate --render-meshes {})",
                    t.name(),
                    e.name(),
                    t.name(),
                    e.name()
                );
            }
        }
        let Some(p) = self.sim else { return Ok(None) };
        Ok(Some(EvalConfig {
            program: std::fs::canonicalize(&p).with_context(|| format!("--sim {}: not found", p.display()))?,
            suite: manifest.suite.clone(),
            workers: self.sim_workers,
            selection_episodes: self.selection_episodes,
            report_episodes: self.report_episodes,
            max_steps: self.max_steps,
            action: self.eval_action,
            render_meshes,
        }))
    }
}

/// The parsed method settings with the optimiser flags they share with `pretrain`.
fn with_optim(mut c: LifelongConfig, optim: &OptimArgs) -> LifelongConfig {
    c.batch = optim.batch;
    c.optim = optim.config();
    c.seed = optim.seed;
    c
}

pub fn run(a: Args) -> anyhow::Result<PathBuf> {
    let mut c = with_optim(a.config, &a.optim);
    if !(0.0..=1.0).contains(&c.packnet_keep) {
        return Err(UsageError(format!("--packnet-keep {}: must be a share in [0, 1]", c.packnet_keep)).into());
    }
    c.min_std = c.min_std.map(check_min_std).transpose()?;
    let manifest = a.data.manifest(true)?;
    if c.selection == Selection::ClosedLoop && a.sim.sim.is_none() {
        return Err(UsageError("--selection closed-loop needs --sim (the evaluator, tools/dmpel-sim)".into()).into());
    }
    c.eval = a.sim.config(&manifest)?;
    let opts = RunOptions {
        manifest,
        pretrained: a.pretrained,
        out: a.out,
        config: c,
        resume: a.resume,
        overwrite: a.overwrite,
        stop_after: a.stop_after,
    };
    lifelong::run(&opts, &log)
}

/// The render every task's demos record; an error when they disagree (one run trains on
/// one kind of images).
fn training_render(manifest: &Manifest) -> anyhow::Result<Option<RenderMeshes>> {
    let mut kind: Option<(RenderMeshes, PathBuf)> = None;
    for t in &manifest.tasks {
        let Some(k) = dmpel::learn::render::recorded(&t.prepared)? else { continue };
        match &kind {
            Some((first, p)) if *first != k => anyhow::bail!(
                "{} records render_meshes {} but {} records {}: one run trains on one kind of render",
                t.prepared.display(),
                k.name(),
                p.display(),
                first.name()
            ),
            Some(_) => {}
            None => kind = Some((k, t.prepared.clone())),
        }
    }
    Ok(kind.map(|k| k.0))
}

#[cfg(test)]
mod tests {
    use clap::Parser;
    use dmpel::learn::lifelong::{LifelongConfig, Method};

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: super::Args,
    }

    /// The command line's defaults are `LifelongConfig::new`'s, field for field (as `run.json` writes them).
    #[test]
    fn defaults_are_the_config_defaults() {
        let cli = Cli::try_parse_from(["lifelong", "--pretrained", "p", "-o", "out"]).unwrap();
        let parsed = super::with_optim(cli.args.config, &cli.args.optim);
        let want = serde_json::to_value(LifelongConfig::new(Method::Dmpel)).unwrap();
        assert_eq!(serde_json::to_value(&parsed).unwrap(), want);
        assert_eq!(cli.args.sim.sim_workers, dmpel::learn::lifelong::EvalConfig::DEFAULT_WORKERS);
    }

    #[test]
    fn flags_set_their_fields() {
        use dmpel::learn::policy::RouterWindow;
        use dmpel::learn::schedule::Schedule;
        let args = [
            "lifelong",
            "--pretrained",
            "p",
            "-o",
            "out",
            "--method",
            "tail-paper",
            "--top-k",
            "5",
            "--prune-threshold",
            "0.01",
            "--router-window",
            "first",
            "--batch",
            "8",
            "--schedule",
            "one-cycle",
        ];
        let cli = Cli::try_parse_from(args).unwrap();
        let c = super::with_optim(cli.args.config, &cli.args.optim);
        assert_eq!((c.method, c.top_k, c.prune_threshold, c.batch), (Method::TailPaper, 5, Some(0.01), 8));
        assert_eq!((c.router_window, c.optim.schedule), (Some(RouterWindow::First), Schedule::one_cycle()));
        assert!(Cli::try_parse_from(["lifelong", "--pretrained", "p", "-o", "out", "--er-batch", "4"]).is_err());
    }
}
