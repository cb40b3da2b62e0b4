//! `dmpel-data`: prepare datasets as MCAP (convert, export, inspect, validate) and
//! cache frozen embeddings of them (cache-embeddings).
//!
//! A thin main: one module per subcommand, one dispatch, and this file the only place
//! that turns an outcome into an exit code (0 ok, 1 error, 2 bad arguments, 3 finished
//! but skipped data). Results go to stdout, diagnostics to stderr.

mod cmd;

#[global_allocator]
static ALLOCATOR: dmpel::Allocator = dmpel::Allocator;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "dmpel-data", version, about = "Prepare robot-learning datasets as MCAP files")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Convert LIBERO HDF5 files and LeRobot datasets into prepared MCAP files
    Convert(cmd::convert::Args),
    /// Export prepared MCAP files back to LIBERO HDF5
    Export(cmd::export::Args),
    /// Compute frozen CLIP embeddings of prepared files into sidecar MCAP caches
    CacheEmbeddings(cmd::cache_embeddings::Args),
    /// Summarise prepared MCAP files
    Inspect(cmd::inspect::Args),
    /// Check prepared MCAP files completely (structure, lengths, values, schemas)
    Validate(cmd::validate::Args),
}

/// How a command that did not fail ended.
pub enum Outcome {
    Ok,
    /// It finished, but some inputs were skipped (listed on stderr).
    Skipped,
}

/// A bad argument found after parsing (a path that does not exist, say): exit code 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

fn dispatch(cli: Cli) -> anyhow::Result<Outcome> {
    match cli.command {
        Command::Convert(a) => cmd::convert::run(a),
        Command::Export(a) => cmd::export::run(a),
        Command::CacheEmbeddings(a) => cmd::cache_embeddings::run(a),
        Command::Inspect(a) => cmd::inspect::run(a),
        Command::Validate(a) => cmd::validate::run(a),
    }
}

fn main() -> ExitCode {
    // the matrix products' thread count fixed once (dmpel::threads)
    dmpel::threads::pin_matmul_threads();
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(Outcome::Ok) => ExitCode::SUCCESS,
        Ok(Outcome::Skipped) => ExitCode::from(3),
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
