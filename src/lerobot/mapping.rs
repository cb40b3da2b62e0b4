//! Mapping rules: which output key each LeRobot feature becomes (`--map
//! TARGET=SOURCE[START:END][:f64]`, the named presets), and where each key's rows come
//! from (`ChannelSource`).

use std::path::Path;

use super::info::{image_hw, Feature, Storage};
use super::{ferr, LeRobotError};
use crate::format::dtype::DType;
use crate::format::KeySpec;

/// Columns LeRobot adds to every frame: they place frames, they are not data.
pub const BOOKKEEPING: &[&str] = &["timestamp", "frame_index", "episode_index", "index", "task_index"];

/// One mapping rule (`--map TARGET=SOURCE[START:END][:f64]`).
#[derive(Clone, Debug, PartialEq)]
pub struct MapRule {
    pub target: String,
    /// Candidate source features: the first one present is used (presets list the
    /// names different LeRobot exports use).
    pub sources: Vec<String>,
    pub range: Option<(usize, usize)>,
    pub cast: Option<DType>,
}

impl MapRule {
    pub fn parse(s: &str) -> Result<MapRule, String> {
        let (target, rest) = s.split_once('=').ok_or_else(|| {
            format!(
                "`{s}`: expected TARGET=SOURCE[START:END][:f64], e.g. obs/gripper_states=observation.state[6:8]:f64"
            )
        })?;
        let (rest, cast) = match rest.rsplit_once(':') {
            Some((r, c)) if !c.contains(']') => {
                let d = match c {
                    "f64" | "float64" => DType::Float64,
                    "f32" | "float32" => DType::Float32,
                    _ => return Err(format!("`{s}`: unknown cast `{c}` (use f32 or f64)")),
                };
                (r, Some(d))
            }
            _ => (rest, None),
        };
        let (source, range) = match rest.split_once('[') {
            Some((src, r)) => {
                let r = r.strip_suffix(']').ok_or_else(|| format!("`{s}`: unclosed `[`"))?;
                let (a, b) = r.split_once(':').ok_or_else(|| format!("`{s}`: a range is [START:END]"))?;
                let a: usize = a.trim().parse().map_err(|_| format!("`{s}`: bad range start `{a}`"))?;
                let b: usize = b.trim().parse().map_err(|_| format!("`{s}`: bad range end `{b}`"))?;
                if b <= a {
                    return Err(format!("`{s}`: empty range {a}:{b}"));
                }
                (src, Some((a, b)))
            }
            None => (rest, None),
        };
        if target.is_empty() || source.is_empty() {
            return Err(format!("`{s}`: empty target or source"));
        }
        let sources = source.split('|').map(str::to_string).collect();
        Ok(MapRule { target: target.to_string(), sources, range, cast })
    }
}

/// Named mapping presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// LIBERO exported to LeRobot (physical-intelligence/libero v2.0, HuggingFaceVLA/libero
    /// v3.0): 8-d state = end-effector position (3) + axis-angle (3) + gripper fingers (2),
    /// into the keys and dtypes of LIBERO's own HDF5.
    Libero,
}

impl Preset {
    pub fn rules(self) -> Vec<MapRule> {
        let r = |s: &str| MapRule::parse(s).expect("preset rules parse");
        match self {
            Preset::Libero => vec![
                r("obs/agentview_rgb=observation.images.image|image"),
                r("obs/eye_in_hand_rgb=observation.images.wrist_image|observation.images.image2|wrist_image"),
                r("obs/ee_states=observation.state|state[0:6]:f64"),
                r("obs/gripper_states=observation.state|state[6:8]:f64"),
                r("actions=action|actions:f64"),
            ],
        }
    }
}

/// Where an output key's rows come from.
#[derive(Clone, Debug, PartialEq)]
pub enum ChannelSource {
    /// Elements `start..end` of each row of a numeric column, cast to `KeySpec::dtype`.
    Column {
        feature: String,
        dtype: DType,
        width: usize,
        start: usize,
        end: usize,
    },
    Video {
        feature: String,
    },
    /// An `image` feature decoded to rgb8.
    Image {
        feature: String,
    },
    /// An `image` feature kept as the encoded bytes stored (`--keep-compressed`).
    EncodedImage {
        feature: String,
    },
}

pub(super) type Mapped = (Vec<KeySpec>, Vec<ChannelSource>, Vec<String>);

/// Output keys: first the mapped ones (in rule order), then every unmapped feature
/// under its own LeRobot name (sorted by name). A feature used by a rule is not
/// also written under its own name.
pub(super) fn map_features(
    features: &[Feature],
    rules: &[MapRule],
    keep_compressed: bool,
    info_path: &Path,
) -> Result<Mapped, LeRobotError> {
    let image_key = |target: &str, f: &Feature| -> (KeySpec, ChannelSource) {
        let (h, w) = image_hw(f);
        let mut spec = KeySpec::new(target, DType::Uint8, vec![h, w, 3]);
        let feature = f.name.clone();
        let src = match f.storage {
            Storage::Video => ChannelSource::Video { feature },
            _ if keep_compressed => {
                spec.compressed = true;
                ChannelSource::EncodedImage { feature }
            }
            _ => ChannelSource::Image { feature },
        };
        (spec, src)
    };
    let mut keys = Vec::new();
    let mut sources = Vec::new();
    let mut used: Vec<&str> = Vec::new();
    for r in rules {
        let Some(f) = r.sources.iter().find_map(|s| features.iter().find(|f| &f.name == s)) else {
            return Err(LeRobotError::Usage(format!(
                "{}: mapping `{}`: the dataset has no feature {} (it has: {})",
                info_path.display(),
                r.target,
                r.sources.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(" or "),
                features.iter().map(|f| f.name.as_str()).collect::<Vec<_>>().join(", ")
            )));
        };
        if keys.iter().any(|k: &KeySpec| k.key == r.target) {
            return Err(LeRobotError::Usage(format!("mapping: `{}` is the target of two rules", r.target)));
        }
        used.push(&f.name);
        let (spec, src) = match f.storage {
            Storage::Video | Storage::Image => {
                if r.range.is_some() || r.cast.is_some() {
                    return Err(LeRobotError::Usage(format!(
                        "mapping `{}`: `{}` is an image feature; ranges and casts apply to vectors",
                        r.target, f.name
                    )));
                }
                image_key(&r.target, f)
            }
            Storage::Numeric(dt) => {
                let width = f.width();
                let (start, end) = r.range.unwrap_or((0, width));
                if end > width {
                    return Err(LeRobotError::Usage(format!(
                        "mapping `{}`: range {start}:{end} is outside `{}` ({width} values)",
                        r.target, f.name
                    )));
                }
                let out_dt = r.cast.unwrap_or(dt);
                if r.cast.is_some() && !(dt.is_float() || dt.size() <= 4) {
                    return Err(LeRobotError::Usage(format!(
                        "mapping `{}`: cannot cast {} exactly to {}",
                        r.target, f.name, out_dt
                    )));
                }
                (
                    KeySpec::new(&r.target, out_dt, vec![end - start]),
                    ChannelSource::Column { feature: f.name.clone(), dtype: dt, width, start, end },
                )
            }
            Storage::Skipped => {
                return Err(LeRobotError::Usage(format!(
                    "mapping `{}`: `{}` has dtype {}, which the format does not carry",
                    r.target, f.name, f.dtype
                )))
            }
        };
        keys.push(spec);
        sources.push(src);
    }
    let mut skipped = Vec::new();
    for f in features {
        if BOOKKEEPING.contains(&f.name.as_str()) || used.contains(&f.name.as_str()) {
            continue;
        }
        let (spec, src) = match f.storage {
            Storage::Video | Storage::Image => image_key(&f.name, f),
            Storage::Numeric(dt) => {
                let width = f.width();
                let shape = if f.shape.is_empty() { vec![1] } else { f.shape.clone() };
                (
                    KeySpec::new(&f.name, dt, shape),
                    ChannelSource::Column { feature: f.name.clone(), dtype: dt, width, start: 0, end: width },
                )
            }
            Storage::Skipped => {
                skipped.push(format!("{} ({})", f.name, f.dtype));
                continue;
            }
        };
        if keys.iter().any(|k: &KeySpec| k.topic == spec.topic) {
            return Err(LeRobotError::Usage(format!(
                "feature `{}` lands on topic {} that another key already uses; hint: map it with --map",
                f.name, spec.topic
            )));
        }
        keys.push(spec);
        sources.push(src);
    }
    if keys.is_empty() {
        return Err(ferr(info_path, "has no feature the format carries"));
    }
    Ok((keys, sources, skipped))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_rules_parse() {
        let r = MapRule::parse("obs/gripper_states=observation.state|state[6:8]:f64").unwrap();
        assert_eq!(r.target, "obs/gripper_states");
        assert_eq!(r.sources, vec!["observation.state", "state"]);
        assert_eq!((r.range, r.cast), (Some((6, 8)), Some(DType::Float64)));
        assert!(MapRule::parse("a=b[3:1]").is_err());
        assert!(MapRule::parse("nope").is_err());
        assert!(MapRule::parse("a=b:f16").is_err());
        assert_eq!(Preset::Libero.rules().len(), 5);
    }
}
