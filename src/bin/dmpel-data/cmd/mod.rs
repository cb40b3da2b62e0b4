pub mod cache_embeddings;
pub mod convert;
pub mod export;
pub mod inspect;
pub mod validate;

use std::path::{Path, PathBuf};

use crate::UsageError;

/// Files named on the command line, folders searched (recursively, sorted) for files
/// whose extension is one of `exts`. Embedding caches (`*.clip.mcap`) found in folders
/// are not prepared files and are left out.
pub fn collect_inputs(inputs: &[PathBuf], exts: &[&str]) -> Result<Vec<PathBuf>, UsageError> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let before = out.len();
            walk(p, exts, &mut out).map_err(|e| UsageError(format!("{}: cannot list folder: {e}", p.display())))?;
            if out.len() == before {
                return Err(UsageError(format!("{}: folder holds no {} files", p.display(), exts.join("/"))));
            }
        } else if p.is_file() {
            out.push(p.clone());
        } else {
            return Err(UsageError(format!("{}: no such file or folder", p.display())));
        }
    }
    Ok(out)
}

fn walk(dir: &Path, exts: &[&str], out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)?.map(|e| e.map(|e| e.path())).collect::<Result<_, _>>()?;
    entries.sort();
    for p in entries {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.starts_with('.') {
            continue; // our own temporary files, and hidden files
        }
        if name.ends_with(".clip.mcap") {
            continue; // embedding caches sitting next to their prepared files
        }
        if p.is_dir() {
            walk(&p, exts, out)?;
        } else if p.extension().and_then(|e| e.to_str()).is_some_and(|e| exts.contains(&e)) {
            out.push(p);
        }
    }
    Ok(())
}

/// Parses a byte size: `4194304`, `4M`, `4MiB`, `512K`.
pub fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t.find(|c: char| !c.is_ascii_digit()).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let n: u64 = num.parse().map_err(|_| format!("`{s}` is not a size (e.g. 4M, 512K, 1048576)"))?;
    let mult = match unit.to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kb" | "kib" => 1 << 10,
        "m" | "mb" | "mib" => 1 << 20,
        "g" | "gb" | "gib" => 1 << 30,
        _ => return Err(format!("`{s}`: unknown unit `{unit}` (use K, M or G)")),
    };
    n.checked_mul(mult).filter(|&v| v > 0).ok_or_else(|| format!("`{s}` is not a positive size"))
}

pub fn mib(b: u64) -> f64 {
    b as f64 / (1024.0 * 1024.0)
}
