use std::path::PathBuf;

use dmpel::check::validate;
use dmpel::format::reader::PreparedFile;

use super::collect_inputs;
use crate::Outcome;

#[derive(clap::Args)]
pub struct Args {
    /// Prepared .mcap files, or folders searched for them
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Problems listed per file at most
    #[arg(long, default_value_t = 20)]
    max_problems: usize,
}

pub fn run(a: Args) -> anyhow::Result<Outcome> {
    let inputs = collect_inputs(&a.inputs, &["mcap"])?;
    let mut bad = 0;
    for p in &inputs {
        let problems = match PreparedFile::open(p) {
            Ok(f) => {
                let v = validate(&f, a.max_problems);
                if v.is_empty() {
                    let frames: usize = f.episodes().iter().map(|e| e.num_steps).sum();
                    println!("ok {} ({} episodes, {frames} frames)", p.display(), f.episodes().len());
                }
                v
            }
            Err(e) => vec![e.to_string()],
        };
        if !problems.is_empty() {
            bad += 1;
            println!("invalid {}", p.display());
            for m in problems {
                println!("  {m}");
            }
        }
    }
    if bad > 0 {
        anyhow::bail!("{bad} of {} file(s) invalid", inputs.len());
    }
    Ok(Outcome::Ok)
}
