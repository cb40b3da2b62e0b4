//! `dmpel-learn report`: the Markdown + SVG report of finished runs.

use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Run directories (each with results.json)
    #[arg(long, num_args = 1.., required = true)]
    runs: Vec<PathBuf>,
    /// Wall time per pipeline stage (JSON object: stage → seconds)
    #[arg(long)]
    stages: Option<PathBuf>,
    #[arg(short, long)]
    out: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<PathBuf> {
    Ok(dmpel::report::write_report(&a.runs, a.stages.as_deref(), &a.out)?)
}
