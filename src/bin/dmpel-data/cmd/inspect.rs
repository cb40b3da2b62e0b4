use std::path::PathBuf;

use dmpel::check::{inspect, Inspection};
use dmpel::format::reader::PreparedFile;

use super::{collect_inputs, mib};
use crate::Outcome;

#[derive(clap::Args)]
pub struct Args {
    /// Prepared .mcap files, or folders searched for them
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Print a JSON array (one object per file) instead of the summary
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> anyhow::Result<Outcome> {
    let inputs = collect_inputs(&a.inputs, &["mcap"])?;
    let mut all = Vec::with_capacity(inputs.len());
    for p in &inputs {
        let f = PreparedFile::open(p)?;
        all.push(inspect(&f));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&all)?);
    } else {
        for (i, r) in all.iter().enumerate() {
            if i > 0 {
                println!();
            }
            print_summary(r);
        }
    }
    Ok(Outcome::Ok)
}

fn print_summary(r: &Inspection) {
    let secs = r.frames as f64 / r.control_rate_hz;
    println!("file         {}", r.file);
    println!("task         {}", r.task);
    println!("instruction  {}", r.language_instruction);
    println!("source       {}", r.source_file);
    println!("episodes     {} ({} frames at {} Hz, {secs:.1} s)", r.episodes, r.frames, r.control_rate_hz);
    println!(
        "size         {:.2} MiB on disk, {:.2} MiB of chunks uncompressed ({}, ratio {:.2})",
        mib(r.file_bytes),
        mib(r.uncompressed_bytes),
        r.compression,
        r.compression_ratio
    );
    println!("channels");
    println!("  {:<28} {:<30} {:<8} {:<14} {:>8}", "topic", "schema", "dtype", "shape", "messages");
    for c in &r.channels {
        let shape = format!("{:?}", c.shape);
        println!("  {:<28} {:<30} {:<8} {:<14} {:>8}", c.topic, c.schema, c.dtype, shape, c.messages);
    }
    if !r.kept_beyond_libero.is_empty() {
        println!("kept beyond LIBERO (keys LIBERO does not write)");
        for k in &r.kept_beyond_libero {
            let attrs = if k.attributes.is_empty() {
                String::new()
            } else {
                format!(", attributes {}", k.attributes.join(", "))
            };
            println!("  {:<40} {}{attrs}", k.path, k.kept_as);
        }
    }
    println!("chunks");
    for g in &r.chunk_groups {
        let what =
            if g.topics.len() == 1 { g.topics[0].clone() } else { format!("low-dim ({} topics)", g.topics.len()) };
        println!(
            "  {:<28} {:>5} chunks {:>9.2} MiB -> {:>8.2} MiB",
            what,
            g.chunks,
            mib(g.uncompressed_bytes),
            mib(g.compressed_bytes)
        );
    }
}
