//! `dmpel-learn probe`: ridge regression from cached image embeddings to low-dim state
//! keys, R² on held-out demos.

use std::path::PathBuf;

use anyhow::Context;
use dmpel::learn::data::Manifest;
use dmpel::learn::probe::{self, Heldout, ObjectTarget, ProbeFeatures, ProbeFile, ProbeOptions, DEFAULT_TARGETS};

use super::DataArgs;
use crate::UsageError;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    data: DataArgs,
    /// Held-out demos: `alternate` (odd-numbered demos of every file) or a folder of
    /// prepared files whose caches are in --heldout-caches
    #[arg(long, default_value = "alternate")]
    heldout: String,
    /// Folder of the held-out files' caches (default: the --heldout folder)
    #[arg(long)]
    heldout_caches: Option<PathBuf>,
    /// A low-dim key to probe besides obs/ee_pos and obs/gripper_states (repeatable), e.g. obs/object_poses
    #[arg(long = "target")]
    targets: Vec<String>,
    /// An object whose position (xyz of its pose in obs/object_poses) is probed
    /// (repeatable): a name from the demo file's env_args.object_poses.objects, e.g.
    /// basket_1, or `goal`, each file's target object (the BDDL goal's first object)
    #[arg(long = "object")]
    objects: Vec<String>,
    /// Camera embeddings used as features (default: obs/agentview_rgb and obs/eye_in_hand_rgb)
    #[arg(long = "camera")]
    cameras: Vec<String>,
    /// What is read of each camera's cache: `embedding` (the cached image embedding, what
    /// the policy reads), `tap-mean` (the tapped block's input tokens, a cache made with
    /// --tap-block: the class token and the patch tokens' mean) or `tap-grid:G` (the class
    /// token and the patch tokens average-pooled to a G×G grid)
    #[arg(long, default_value = "embedding", value_parser = ProbeFeatures::parse)]
    features: ProbeFeatures,
    /// Ridge penalty per training sample on standardised features (λ = ridge·n)
    #[arg(long, default_value_t = 1e-3)]
    ridge: f64,
    /// Output JSON
    #[arg(short, long)]
    out: PathBuf,
}

fn probe_files(m: &Manifest) -> anyhow::Result<Vec<ProbeFile>> {
    m.tasks
        .iter()
        .map(|t| {
            let cache = t.cache.clone().with_context(|| format!("task {}: no embedding cache", t.name))?;
            Ok(ProbeFile { prepared: t.prepared.clone(), cache })
        })
        .collect()
}

/// `--heldout`: `alternate`, or the prepared files of a folder with their caches.
fn heldout(a: &Args) -> anyhow::Result<Heldout> {
    if a.heldout == "alternate" {
        if a.heldout_caches.is_some() {
            return Err(UsageError("--heldout-caches goes with --heldout DIR".into()).into());
        }
        return Ok(Heldout::Alternate);
    }
    let dir = PathBuf::from(&a.heldout);
    let caches = a.heldout_caches.clone().unwrap_or_else(|| dir.clone());
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("--heldout {}: neither `alternate` nor a readable folder", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            n.ends_with(".mcap") && !n.ends_with(".clip.mcap")
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(UsageError(format!("--heldout {}: no prepared .mcap files there", dir.display())).into());
    }
    let files = files
        .into_iter()
        .map(|p| ProbeFile { cache: caches.join(dmpel::embed::cache::cache_name(&p)), prepared: p })
        .collect();
    Ok(Heldout::Files(files))
}

pub fn run(a: Args) -> anyhow::Result<PathBuf> {
    let train = probe_files(&a.data.manifest(true)?)?;
    let heldout = heldout(&a)?;
    let mut targets: Vec<String> = DEFAULT_TARGETS.iter().map(|s| s.to_string()).collect();
    for t in a.targets {
        if !targets.contains(&t) {
            targets.push(t);
        }
    }
    let cameras = if a.cameras.is_empty() {
        dmpel::learn::pretrain::CAMERAS.iter().map(|s| s.to_string()).collect()
    } else {
        a.cameras
    };
    let mut objects: Vec<ObjectTarget> = Vec::new();
    for o in a.objects.iter().map(|o| ObjectTarget::parse(o)) {
        if !objects.contains(&o) {
            objects.push(o);
        }
    }
    let opts =
        ProbeOptions { train, heldout, cameras, features: a.features, targets, objects, ridge: a.ridge, out: a.out };
    let report = probe::probe(&opts)?;
    print!("{}", report.table());
    Ok(opts.out)
}
