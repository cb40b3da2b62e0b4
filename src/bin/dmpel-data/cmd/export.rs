use std::path::PathBuf;

use anyhow::Context;
use dmpel::convert::export::export;
use dmpel::format::reader::PreparedFile;

use super::collect_inputs;
use crate::{Outcome, UsageError};

#[derive(clap::Args)]
pub struct Args {
    /// Prepared .mcap files, or folders searched for them
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output folder (created if missing); each file gets its source's name
    #[arg(short, long)]
    output: PathBuf,
    /// Replace existing files in the output folder
    #[arg(long)]
    overwrite: bool,
}

pub fn run(a: Args) -> anyhow::Result<Outcome> {
    let inputs = collect_inputs(&a.inputs, &["mcap"])?;
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("cannot create output folder {}", a.output.display()))?;
    let mut failed = 0;
    for p in &inputs {
        let r = PreparedFile::open(p).map_err(anyhow::Error::from).and_then(|f| {
            let name = f.info().get("source_file").filter(|s| !s.is_empty() && !s.contains('/')).cloned();
            let name =
                name.unwrap_or_else(|| format!("{}.hdf5", p.file_stem().and_then(|s| s.to_str()).unwrap_or("task")));
            let out = a.output.join(name);
            if out.exists() && !a.overwrite {
                return Err(UsageError(format!(
                    "{}: already exists; hint: pass --overwrite to replace it",
                    out.display()
                ))
                .into());
            }
            export(&f, &out)?;
            Ok(out)
        });
        match r {
            Ok(out) => println!("wrote {}", out.display()),
            Err(e) => {
                eprintln!("error: {e:#}");
                failed += 1;
            }
        }
    }
    match failed {
        0 => Ok(Outcome::Ok),
        n if n < inputs.len() => Ok(Outcome::Skipped),
        _ => anyhow::bail!("no file exported"),
    }
}
