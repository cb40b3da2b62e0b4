//! Which visual meshes the simulator's cameras draw (`tools/dmpel-sim --render-meshes`),
//! as the demo files record it and as an evaluation is asked to use. A policy trained
//! on one kind of render and evaluated on the other sees images it never saw.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::format::meta;
use crate::format::reader::PreparedFile;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum RenderMeshes {
    /// Decimated copies of the visual meshes (the embedded default's demos and evaluation).
    Simplified,
    /// LIBERO's own meshes (LIBERO's released datasets).
    Original,
}

impl RenderMeshes {
    pub fn name(self) -> &'static str {
        match self {
            RenderMeshes::Simplified => "simplified",
            RenderMeshes::Original => "original",
        }
    }
}

/// The render a prepared file's source recorded (`data@env_args`'s `render_meshes`).
/// A LIBERO file without the key was rendered with LIBERO's own meshes; a file from
/// elsewhere (LeRobot) has no LIBERO render at all: None.
pub fn recorded(path: &Path) -> anyhow::Result<Option<RenderMeshes>> {
    let file = PreparedFile::open(path)?;
    if file.metadata(meta::HDF5_DATA_ATTRS).is_none() {
        return Ok(None);
    }
    let env_args = super::scene::env_args(&file).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    match env_args.as_ref().and_then(|a| a.get("render_meshes")).and_then(|v| v.as_str()) {
        None => Ok(Some(RenderMeshes::Original)),
        Some("simplified") => Ok(Some(RenderMeshes::Simplified)),
        Some("original") => Ok(Some(RenderMeshes::Original)),
        Some(other) => anyhow::bail!(
            "{}: data@env_args render_meshes `{other}` is neither simplified nor original",
            path.display()
        ),
    }
}
