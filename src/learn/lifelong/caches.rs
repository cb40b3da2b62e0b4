//! Before a run trains: the pretrained policy's encoders, and every task's embedding
//! cache checked against them (a stale cache is an error, not trusted).

use std::path::Path;

use anyhow::{bail, Context};
use candle_core::Device;

use crate::embed::cache::{check_cache, CacheFile};
use crate::embed::preprocess::ImageSize;
use crate::embed::{locate, Encoder, StoreDType};
use crate::learn::checkpoint::read_pretrained_config;
use crate::learn::data::Manifest;

/// What every checkpoint of the run records about its encoders and caches.
pub struct RunEncoders {
    /// SHA-256 of the pretrained encoders' weights.
    pub weights_sha256: String,
    pub image_size: ImageSize,
    /// The caches' storage type (the last task's), which the runtime rounds alike.
    pub cache_dtype: StoreDType,
}

/// The run's encoders and the checked caches of every task.
pub fn check_caches(pretrained: &Path, manifest: &Manifest, tap_block: Option<usize>) -> anyhow::Result<RunEncoders> {
    let files = locate(Some(pretrained))?;
    let enc = Encoder::load(&files, &Device::Cpu)?;
    let pc = read_pretrained_config(pretrained)?;
    let mut store = StoreDType::F16;
    for t in &manifest.tasks {
        let cache = t.cache.as_ref().with_context(|| format!("task {}: no embedding cache", t.name))?;
        let f = CacheFile::open(cache)?;
        let storage = f.storage()?;
        let (dtype, tap) = (storage.dtype, storage.tap_block);
        store = dtype;
        if tap_block.is_some() && tap != tap_block {
            bail!(
                "{}: computed with tap_block {:?}; the run taps block {:?} (cache-embeddings --tap-block)",
                cache.display(),
                tap,
                tap_block
            );
        }
        let id = enc.identity(pc.image_size, tap, dtype);
        check_cache(&t.prepared, cache, &id)
            .with_context(|| format!("the cache of task `{}` was not computed from this pretrained policy", t.name))?;
    }
    Ok(RunEncoders { weights_sha256: enc.weights_sha256, image_size: pc.image_size, cache_dtype: store })
}
