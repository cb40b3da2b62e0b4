//! The MCAP container under dmpel's three file kinds: prepared files ([`super::reader`],
//! [`super::writer`]), embedding caches (`embed::cache`) and coefficient-replay buffers
//! (`learn::replay`). One writer set-up (the ros2 profile, this tool as the library,
//! chunked and compressed) and one way to open a file: the summary, every metadata record
//! by name, and the `format` / `format_version` check of a record. Each file kind keeps
//! its own error type and wraps [`ContainerError`] with its path.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

use memmap2::Mmap;

use super::{PROFILE, TOOL};

/// Why a file is not a readable container (the caller adds the path).
#[derive(Debug, thiserror::Error)]
pub enum ContainerError {
    #[error("cannot open: {0}")]
    Io(std::io::Error),
    #[error("not a readable MCAP file: {0}")]
    Mcap(mcap::McapError),
    #[error("has no summary section (not written by dmpel, or truncated)")]
    NoSummary,
    #[error("missing metadata record `{0}`")]
    MissingRecord(String),
    #[error("metadata `{record}`: {msg}")]
    Record { record: String, msg: String },
}

/// Writer options of every dmpel MCAP file: the ros2 profile, this tool as the library,
/// `compression`, chunks of `chunk_size` bytes, and zstd's worker threads (None: the mcap
/// crate's default, one per physical core).
pub fn write_options(
    compression: Option<mcap::Compression>,
    chunk_size: u64,
    threads: Option<u32>,
) -> mcap::WriteOptions {
    let w =
        mcap::WriteOptions::new().profile(PROFILE).library(TOOL).compression(compression).chunk_size(Some(chunk_size));
    match threads {
        Some(n) => w.compression_threads(n),
        None => w,
    }
}

/// An open container: its bytes, summary and metadata records.
pub struct Container<B: AsRef<[u8]>> {
    pub bytes: B,
    pub summary: mcap::Summary,
    /// Every metadata record, by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

impl Container<Mmap> {
    /// Maps `path` read-only and reads its summary and metadata.
    pub fn map(path: &Path) -> Result<Self, ContainerError> {
        let f = File::open(path).map_err(ContainerError::Io)?;
        // Safety: read-only mapping; dmpel's files are never modified in place (writers
        // create a new file under a temporary name and rename it over the old one).
        #[allow(unsafe_code)]
        let mmap = unsafe { Mmap::map(&f) }.map_err(ContainerError::Io)?;
        Container::from_bytes(mmap)
    }
}

impl<B: AsRef<[u8]>> Container<B> {
    pub fn from_bytes(bytes: B) -> Result<Self, ContainerError> {
        let summary =
            mcap::Summary::read(bytes.as_ref()).map_err(ContainerError::Mcap)?.ok_or(ContainerError::NoSummary)?;
        let mut metadata = BTreeMap::new();
        for idx in &summary.metadata_indexes {
            let m = mcap::read::metadata(bytes.as_ref(), idx).map_err(ContainerError::Mcap)?;
            metadata.insert(m.name, m.metadata);
        }
        Ok(Container { bytes, summary, metadata })
    }

    /// The metadata record `name`.
    pub fn record(&self, name: &str) -> Result<&BTreeMap<String, String>, ContainerError> {
        self.metadata.get(name).ok_or_else(|| ContainerError::MissingRecord(name.to_string()))
    }
}

/// Checks a record's `format` (when `format` is given) and the major version of its
/// `format_version` against what this tool reads.
pub fn check_format(
    name: &str,
    record: &BTreeMap<String, String>,
    format: Option<&str>,
    major: &str,
) -> Result<(), ContainerError> {
    let err = |msg: String| ContainerError::Record { record: name.to_string(), msg };
    if let Some(want) = format {
        let got = record.get("format").map(String::as_str).unwrap_or("");
        if got != want {
            return Err(err(format!("format is `{got}`, not `{want}`")));
        }
    }
    let version = record.get("format_version").map(String::as_str).unwrap_or("");
    if version.split('.').next() != Some(major) {
        return Err(err(format!("format_version `{version}` is not supported (this tool reads {major})")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn written(records: &[(&str, &[(&str, &str)])]) -> Vec<u8> {
        let mut buf = std::io::Cursor::new(Vec::new());
        let mut w = write_options(Some(mcap::Compression::Zstd), 1 << 10, Some(0)).create(&mut buf).expect("writer");
        for (name, pairs) in records {
            let metadata = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
            w.write_metadata(&mcap::records::Metadata { name: name.to_string(), metadata }).expect("metadata");
        }
        w.finish().expect("finish");
        drop(w);
        buf.into_inner()
    }

    /// A container reads its records back by name; the format check names the record and
    /// what it found; a file without a summary is refused.
    #[test]
    fn records_read_back_and_formats_are_checked() {
        let bytes = written(&[("dmpel", &[("format", "dmpel.x"), ("format_version", "2.1")]), ("other", &[])]);
        let c = Container::from_bytes(bytes.as_slice()).expect("container");
        let info = c.record("dmpel").expect("record");
        assert!(check_format("dmpel", info, Some("dmpel.x"), "2").is_ok());
        let e = check_format("dmpel", info, Some("dmpel.y"), "2").expect_err("format").to_string();
        assert!(e.contains("metadata `dmpel`") && e.contains("dmpel.x"), "{e}");
        let e = check_format("dmpel", info, None, "3").expect_err("version").to_string();
        assert!(e.contains("format_version `2.1`"), "{e}");
        assert!(matches!(c.record("missing"), Err(ContainerError::MissingRecord(n)) if n == "missing"));
        assert!(Container::from_bytes(&b"not an mcap file"[..]).is_err());
    }
}
