//! `dmpel-learn`: pretraining, lifelong learning (DMPEL and baselines), run reports, and
//! the ridge probe of frozen embeddings.
//!
//! A thin main over `dmpel::learn`: one module per subcommand (`cmd/`), one dispatch,
//! and this file the only place that turns an outcome into an exit code (0 ok, 1 error,
//! 2 bad arguments). Progress goes to stderr; the last line of stdout is the path of
//! what was written.

mod cmd;

#[global_allocator]
static ALLOCATOR: dmpel::Allocator = dmpel::Allocator;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "dmpel-learn", version, about = "Pretrain and lifelong-train DMPEL policies and baselines")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Multitask behaviour cloning with full fine-tuning, encoders included
    Pretrain(cmd::pretrain::Args),
    /// Learn tasks one at a time from a pretrained policy (DMPEL or a baseline)
    Lifelong(Box<cmd::lifelong::Args>),
    /// Write the report (Markdown + SVG plots) of finished runs
    Report(cmd::report::Args),
    /// Ridge probe: cached image embeddings → low-dim state keys, R² on held-out demos
    Probe(cmd::probe::Args),
}

/// A bad argument found after parsing (a missing evaluator, say): exit code 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

/// Progress and diagnostics, on stderr.
pub fn log(msg: String) {
    eprintln!("{msg}");
}

/// Runs the command; the path of what it wrote.
fn dispatch(cli: Cli) -> anyhow::Result<PathBuf> {
    match cli.command {
        Command::Pretrain(a) => cmd::pretrain::run(a),
        Command::Lifelong(a) => cmd::lifelong::run(*a),
        Command::Report(a) => cmd::report::run(a),
        Command::Probe(a) => cmd::probe::run(a),
    }
}

fn main() -> ExitCode {
    // a one-thread element-wise pool unless CANDLE_NUM_THREADS says otherwise, the matrix
    // products' thread count fixed once (dmpel::threads),
    // freed memory kept rather than purged unless MIMALLOC_PURGE_DELAY says otherwise (dmpel::alloc)
    dmpel::threads::apply_learner_default();
    dmpel::threads::pin_matmul_threads();
    dmpel::alloc::apply_learner_default();
    match dispatch(Cli::parse()) {
        Ok(p) => {
            println!("{}", p.display());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<UsageError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn cli_is_consistent() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
