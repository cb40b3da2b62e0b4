//! One LIBERO HDF5 file → one prepared MCAP file.
//!
//! Three stages at once: hashing the source, reading demos (`libero::Source`), and
//! encoding plus compressing them on the caller's thread; at most two demos wait
//! between reading and writing. The output is written under a temporary name and
//! renamed into place; an output converted from this very source is left as is.

use std::collections::BTreeMap;
use std::path::Path;

use super::{output, output_name, ConvertError, ConvertOptions, Outcome, SourceFormat};
use crate::format::attrs::{Attr, AttrMap};
use crate::format::meta;
use crate::format::writer::{PreparedWriter, WriteError};
use crate::hash::sha256_file;
use crate::libero;

fn attrs_record(map: &AttrMap) -> BTreeMap<String, String> {
    map.iter().map(|(k, v)| (k.clone(), serde_json::to_string(v).unwrap_or_default())).collect()
}

/// Converts one LIBERO HDF5 file into `out_dir`. `progress` receives input bytes as they are done.
pub(super) fn convert_libero(
    input: &Path,
    out_dir: &Path,
    opts: &ConvertOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Outcome, ConvertError> {
    let plan = libero::plan(input)?;
    let output = out_dir.join(output_name(input));
    // With --overwrite the output is rewritten whatever it holds: no need to hash first.
    if output.exists() && !opts.overwrite {
        let sha = sha256_file(input).map_err(|e| ConvertError::Read(input.into(), e))?;
        if output::up_to_date(&output, &sha) {
            progress(plan.data_bytes);
            return Ok(Outcome::UpToDate { output });
        }
        return Err(ConvertError::Exists(output));
    }
    let werr = |e: String| ConvertError::Write(output.clone(), e);
    let (w, tmp_path) = output::temp_output(out_dir, &output)?;
    let source = libero::Source::open(&plan)?;
    let mut writer =
        PreparedWriter::new(w, plan.keys.clone(), plan.control_rate_hz, &plan.image_convention, &opts.writer)
            .map_err(|e| werr(e.to_string()))?;
    // Three stages at once: hashing the source, reading demos, and encoding plus
    // compressing them here. At most two demos wait between reading and writing.
    let (steps, sha) = std::thread::scope(|scope| -> Result<(usize, String), ConvertError> {
        let hasher = scope.spawn(|| sha256_file(input));
        let (tx, rx) = std::sync::mpsc::sync_channel(2);
        let plan = &plan;
        let source = &source;
        let reader = scope.spawn(move || {
            for demo in &plan.demos {
                let r = source.read_demo(plan, demo);
                let failed = r.is_err();
                if tx.send((demo, r)).is_err() || failed {
                    break;
                }
            }
        });
        let mut steps = 0;
        for (demo, arrays) in rx {
            let arrays = arrays?;
            let bytes: u64 = arrays.iter().map(|a| a.data.len() as u64).sum();
            writer.write_episode(&demo.name, &demo.attrs, &arrays).map_err(|e| match e {
                WriteError::Data { key, msg } => werr(format!("{key}: {msg}")),
                other => werr(other.to_string()),
            })?;
            steps += demo.num_steps;
            progress(bytes);
        }
        reader.join().map_err(|_| werr("reader thread panicked".into()))?;
        let sha = hasher.join().map_err(|_| werr("hashing thread panicked".into()))?;
        Ok((steps, sha.map_err(|e| ConvertError::Read(input.into(), e))?))
    })?;
    let file_name = input.file_name().and_then(|s| s.to_str()).unwrap_or("").to_string();
    let mut info = BTreeMap::from([
        ("source_format".to_string(), SourceFormat::LiberoHdf5.name().to_string()),
        ("source_file".to_string(), file_name),
        ("source_sha256".to_string(), sha),
        ("source_bytes".to_string(), std::fs::metadata(input).map(|m| m.len()).unwrap_or(0).to_string()),
        ("task".to_string(), plan.task.clone()),
        ("language_instruction".to_string(), plan.language_instruction.clone()),
        ("image_convention".to_string(), plan.image_convention.clone()),
    ]);
    if let Some(env) = plan.data_attrs.get("env_name").and_then(Attr::as_str) {
        info.insert("env_name".into(), env.to_string());
    }
    let mut extra = vec![(meta::HDF5_DATA_ATTRS.to_string(), attrs_record(&plan.data_attrs))];
    if !plan.root_attrs.is_empty() {
        extra.push((meta::HDF5_ROOT_ATTRS.to_string(), attrs_record(&plan.root_attrs)));
    }
    if !plan.extra.is_empty() {
        let record =
            plan.extra.iter().map(|(k, v)| (k.clone(), serde_json::to_string(v).unwrap_or_default())).collect();
        extra.push((meta::HDF5_EXTRA.to_string(), record));
    }
    let w = writer.finish(info, extra).map_err(|e| werr(e.to_string()))?;
    let output_bytes = output::persist(w, tmp_path, &output)?;
    Ok(Outcome::Written {
        output,
        episodes: plan.demos.len(),
        steps,
        input_bytes: plan.data_bytes,
        output_bytes,
        skipped: Vec::new(),
    })
}
