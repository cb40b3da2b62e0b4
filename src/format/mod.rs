//! The prepared-dataset format: one MCAP file per source task file (see
//! `datasets/FORMAT.md`, which this module implements).

pub mod attrs;
pub mod cdr;
pub mod container;
pub mod dtype;
pub mod image;
pub mod msgs;
pub mod reader;
pub mod writer;

use serde::{Deserialize, Serialize};

use dtype::DType;
use msgs::MessageKind;

/// Version of the layout written here; readers refuse other major versions.
pub const FORMAT_VERSION: &str = "1";
/// Written into every file's header as `library` and into the `dmpel` metadata.
pub const TOOL: &str = concat!("dmpel-data ", env!("CARGO_PKG_VERSION"));
/// MCAP header profile: ROS 2, so rosbags and Foxglove's ROS 2 support open the file.
pub const PROFILE: &str = "ros2";

/// Topic of the episode markers.
pub const EPISODE_TOPIC: &str = "/episode";

/// Metadata record names.
pub mod meta {
    /// Identity and provenance of the file (string map, see FORMAT.md).
    pub const INFO: &str = "dmpel";
    /// `json`: the list of source keys, in source order (`[KeySpec]`).
    pub const KEYS: &str = "dmpel.keys";
    /// `json`: the episode index (`[EpisodeInfo]`).
    pub const EPISODES: &str = "dmpel.episodes";
    /// Attributes of the source's `data` group, one typed-JSON value per attribute.
    pub const HDF5_DATA_ATTRS: &str = "hdf5.data_attrs";
    /// Attributes of the source's root group, when it has any.
    pub const HDF5_ROOT_ATTRS: &str = "hdf5.root_attrs";
    /// Content beyond LIBERO's layout, one typed-JSON entry per HDF5 path
    /// (`dmpel::libero::Extra`), when the source has any.
    pub const HDF5_EXTRA: &str = "hdf5.extra";
    /// `json`: a LeRobot source's `meta/info.json`, verbatim.
    pub const LEROBOT_INFO: &str = "lerobot.info";
    /// `json`: a LeRobot source's statistics (`meta/stats.json`, or for v2.1 the
    /// `episodes_stats.jsonl` entries of the file's episodes as a list).
    pub const LEROBOT_STATS: &str = "lerobot.stats";
    /// `json`: the source files a LeRobot output was converted from, `[{path, bytes, sha256}]`.
    pub const LEROBOT_FILES: &str = "lerobot.files";
}

/// Gap between the end of one episode and the start of the next on the timeline.
pub const EPISODE_GAP_NS: u64 = 1_000_000_000;

/// log_time of step `i` of an episode starting at `start_ns`, at `rate_hz`.
pub fn step_time_ns(start_ns: u64, i: usize, rate_hz: f64) -> u64 {
    start_ns + (i as f64 * 1e9 / rate_hz).round() as u64
}

/// Start of the episode after one of `num_steps` steps starting at `start_ns`.
pub fn next_episode_start_ns(start_ns: u64, num_steps: usize, rate_hz: f64) -> u64 {
    step_time_ns(start_ns, num_steps, rate_hz) + EPISODE_GAP_NS
}

/// One per-step source array (an HDF5 dataset under `data/demo_i`), and its channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeySpec {
    /// Path in the source, relative to the demo group (`obs/agentview_rgb`).
    pub key: String,
    pub topic: String,
    pub dtype: DType,
    /// Shape of one step (the source shape without its leading step axis).
    pub shape: Vec<usize>,
    /// Camera frames carried as the source's encoded images (`sensor_msgs/msg/CompressedImage`,
    /// PNG or JPEG bytes as stored) instead of rgb8; readers decode them to `shape`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub compressed: bool,
}

impl KeySpec {
    pub fn new(key: &str, dtype: DType, shape: Vec<usize>) -> KeySpec {
        KeySpec { key: key.to_string(), topic: topic_for_key(key), dtype, shape, compressed: false }
    }

    /// How this key is carried: camera frames as images, the robot's joint and gripper
    /// vectors as joint states, everything else as typed arrays.
    pub fn message_kind(&self) -> MessageKind {
        if self.dtype == DType::Uint8 && self.shape.len() == 3 && self.shape[2] == 3 {
            if self.compressed {
                MessageKind::CompressedImage
            } else {
                MessageKind::Image
            }
        } else if self.dtype == DType::Float64
            && self.shape.len() == 1
            && joint_names(&self.key, self.shape[0]).is_some()
        {
            MessageKind::JointState
        } else {
            MessageKind::Array(self.dtype)
        }
    }

    /// Bytes of one step.
    pub fn row_bytes(&self) -> usize {
        self.shape.iter().product::<usize>() * self.dtype.size()
    }

    /// Camera name used as the image frame id (`agentview` for `obs/agentview_rgb`).
    pub fn frame_id(&self) -> &str {
        let last = self.key.rsplit('/').next().unwrap_or(&self.key);
        last.strip_suffix("_rgb").unwrap_or(last)
    }

    /// Whether the channel shares its chunks with the other low-dimensional channels.
    pub fn is_low_dim(&self) -> bool {
        !self.message_kind().is_camera()
    }
}

/// Joint names for the keys published as `sensor_msgs/msg/JointState` (robosuite's Panda names).
pub fn joint_names(key: &str, len: usize) -> Option<Vec<String>> {
    match (key, len) {
        ("obs/joint_states", 7) => Some((1..=7).map(|i| format!("robot0_joint{i}")).collect()),
        ("obs/gripper_states", 2) => Some((1..=2).map(|i| format!("gripper0_finger_joint{i}")).collect()),
        _ => None,
    }
}

/// `/` + the key, with characters outside `[A-Za-z0-9_/]` replaced by `_`.
pub fn topic_for_key(key: &str) -> String {
    let clean: String =
        key.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '/' { c } else { '_' }).collect();
    format!("/{}", clean.trim_start_matches('/'))
}

/// One entry of the episode index.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    pub index: usize,
    /// Source group name (`demo_0`).
    pub name: String,
    pub start_ns: u64,
    pub num_steps: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_map_to_kinds_and_topics() {
        let img = KeySpec::new("obs/agentview_rgb", DType::Uint8, vec![128, 128, 3]);
        assert_eq!(
            (img.message_kind(), img.topic.as_str(), img.frame_id()),
            (MessageKind::Image, "/obs/agentview_rgb", "agentview")
        );
        let js = KeySpec::new("obs/joint_states", DType::Float64, vec![7]);
        assert_eq!(js.message_kind(), MessageKind::JointState);
        let js32 = KeySpec::new("obs/joint_states", DType::Float32, vec![7]);
        assert_eq!(js32.message_kind(), MessageKind::Array(DType::Float32));
        assert_eq!(topic_for_key("obs/odd key-1"), "/obs/odd_key_1");
    }

    #[test]
    fn timeline_is_20hz_with_gaps() {
        assert_eq!(step_time_ns(0, 3, 20.0), 150_000_000);
        assert_eq!(next_episode_start_ns(0, 100, 20.0), 6_000_000_000);
    }
}
