//! A prepared file's way out, the same for every conversion: the up-to-date rule, a
//! locked temporary in the output folder (`crate::atomic`), and the rename into place
//! once the file is complete and synced.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use tempfile::TempPath;

use super::ConvertError;
use crate::format::reader::PreparedFile;

/// Whether `output` is a prepared file converted from the source whose digest is `sha`.
pub(super) fn up_to_date(output: &Path, sha: &str) -> bool {
    PreparedFile::open(output).ok().is_some_and(|f| f.info().get("source_sha256").map(String::as_str) == Some(sha))
}

/// A locked temporary for `output` in `out_dir`, buffered, and the path to persist.
pub(super) fn temp_output(out_dir: &Path, output: &Path) -> Result<(BufWriter<File>, TempPath), ConvertError> {
    let tmp = crate::atomic::temp_file(out_dir, ".dmpel-convert-", ".mcap.tmp")
        .map_err(|e| ConvertError::Write(output.into(), e.to_string()))?;
    let (file, path) = tmp.into_parts();
    Ok((BufWriter::with_capacity(1 << 20, file), path))
}

/// Flushes and syncs the finished file, renames it to `output`; its size in bytes.
pub(super) fn persist(w: BufWriter<File>, tmp: TempPath, output: &Path) -> Result<u64, ConvertError> {
    let werr = |e: String| ConvertError::Write(output.into(), e);
    let mut w = w;
    w.flush().map_err(|e| werr(e.to_string()))?;
    let f = w.into_inner().map_err(|e| werr(e.to_string()))?;
    f.sync_all().map_err(|e| werr(e.to_string()))?;
    let output_bytes = f.metadata().map(|m| m.len()).unwrap_or(0);
    // The file (and its lock) stays open until the rename is done.
    tmp.persist(output).map_err(|e| werr(e.error.to_string()))?;
    drop(f);
    Ok(output_bytes)
}
