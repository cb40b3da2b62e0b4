//! The message types of a prepared file: their ros2msg definitions (embedded as MCAP
//! schemas) and their CDR encoders and decoders.
//!
//! Standard messages where they fit (`sensor_msgs/msg/Image`, `sensor_msgs/msg/JointState`),
//! and our package `dmpel_msgs` for typed arrays, half-precision arrays (embedding
//! caches) and episode markers.

use super::cdr::{CdrError, CdrReader, CdrWriter};
use super::dtype::DType;

pub const SCHEMA_ENCODING: &str = "ros2msg";
pub const MESSAGE_ENCODING: &str = "cdr";

const SEP: &str = "================================================================================\n";
const HEADER_DEPS: &str = "================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

const IMAGE_DEF: &str = "std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
";

const COMPRESSED_IMAGE_DEF: &str = "std_msgs/Header header
string format
uint8[] data
";

const JOINT_STATE_DEF: &str = "std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
";

const EPISODE_DEF: &str = "# Marks the first step of an episode (one source demonstration).
std_msgs/Header header
uint32 index
string name
uint32 num_steps
string attributes
";

/// What a channel's messages are, from its schema name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MessageKind {
    /// `sensor_msgs/msg/Image`, rgb8: one (H, W, 3) uint8 frame.
    Image,
    /// `sensor_msgs/msg/CompressedImage`: one encoded frame (`png`, `jpeg`, `webp`) that
    /// decodes to an (H, W, 3) uint8 frame.
    CompressedImage,
    /// `sensor_msgs/msg/JointState`: a float64 vector in `position`.
    JointState,
    /// `dmpel_msgs/msg/<T>Array`: one row of a typed n-d array.
    Array(DType),
    /// `dmpel_msgs/msg/Float16Array`: one row of IEEE-754 binary16 values, carried as
    /// their bit patterns (ros2msg has no float16 primitive).
    Float16Array,
    /// `dmpel_msgs/msg/Episode`.
    Episode,
}

const FLOAT16_ARRAY_DEF: &str = "# One row of IEEE-754 binary16 (half-precision) values: the array is (steps, *shape).
# ros2msg has no float16 primitive, so data holds each value's 16-bit pattern.
std_msgs/Header header
uint32[] shape
uint16[] data
";

impl MessageKind {
    pub fn schema_name(self) -> String {
        match self {
            MessageKind::Image => "sensor_msgs/msg/Image".into(),
            MessageKind::CompressedImage => "sensor_msgs/msg/CompressedImage".into(),
            MessageKind::JointState => "sensor_msgs/msg/JointState".into(),
            MessageKind::Array(d) => format!("dmpel_msgs/msg/{}Array", array_type_stem(d)),
            MessageKind::Float16Array => "dmpel_msgs/msg/Float16Array".into(),
            MessageKind::Episode => "dmpel_msgs/msg/Episode".into(),
        }
    }

    pub fn from_schema_name(name: &str) -> Option<MessageKind> {
        match name {
            "sensor_msgs/msg/Image" => Some(MessageKind::Image),
            "sensor_msgs/msg/CompressedImage" => Some(MessageKind::CompressedImage),
            "sensor_msgs/msg/JointState" => Some(MessageKind::JointState),
            "dmpel_msgs/msg/Episode" => Some(MessageKind::Episode),
            "dmpel_msgs/msg/Float16Array" => Some(MessageKind::Float16Array),
            _ => {
                let stem = name.strip_prefix("dmpel_msgs/msg/")?.strip_suffix("Array")?;
                DType::ALL.into_iter().find(|&d| array_type_stem(d) == stem).map(MessageKind::Array)
            }
        }
    }

    /// Camera frames, raw or encoded.
    pub fn is_camera(self) -> bool {
        matches!(self, MessageKind::Image | MessageKind::CompressedImage)
    }

    /// The full ros2msg definition, dependencies appended as ROS 2 bag writers do.
    pub fn schema_text(self) -> String {
        let main = match self {
            MessageKind::Image => IMAGE_DEF.to_string(),
            MessageKind::CompressedImage => COMPRESSED_IMAGE_DEF.to_string(),
            MessageKind::JointState => JOINT_STATE_DEF.to_string(),
            MessageKind::Episode => EPISODE_DEF.to_string(),
            MessageKind::Float16Array => FLOAT16_ARRAY_DEF.to_string(),
            MessageKind::Array(d) => format!(
                "# One step of a source array: the source shape is (steps, *shape).\n\
                 std_msgs/Header header\nuint32[] shape\n{}[] data\n",
                d.ros_type()
            ),
        };
        debug_assert!(HEADER_DEPS.starts_with(SEP));
        format!("{main}{HEADER_DEPS}")
    }
}

fn array_type_stem(d: DType) -> &'static str {
    match d {
        DType::Uint8 => "UInt8",
        DType::Int8 => "Int8",
        DType::Uint16 => "UInt16",
        DType::Int16 => "Int16",
        DType::Uint32 => "UInt32",
        DType::Int32 => "Int32",
        DType::Uint64 => "UInt64",
        DType::Int64 => "Int64",
        DType::Float32 => "Float32",
        DType::Float64 => "Float64",
    }
}

fn header(w: &mut CdrWriter, stamp_ns: u64, frame_id: &str) {
    w.i32((stamp_ns / 1_000_000_000) as i32);
    w.u32((stamp_ns % 1_000_000_000) as u32);
    w.string(frame_id);
}

fn read_header<'a>(r: &mut CdrReader<'a>) -> Result<(u64, &'a str), CdrError> {
    let sec = r.i32()?;
    let nsec = r.u32()?;
    let frame = r.string()?;
    Ok(((sec as i64 * 1_000_000_000 + nsec as i64) as u64, frame))
}

/// One decoded step: its stamp, row shape and element bytes (borrowed from the message).
#[derive(Debug, PartialEq)]
pub struct Step<'a> {
    pub stamp_ns: u64,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

pub fn encode_image(stamp_ns: u64, frame_id: &str, height: u32, width: u32, rgb: &[u8]) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(rgb.len() + 64 + frame_id.len());
    header(&mut w, stamp_ns, frame_id);
    w.u32(height);
    w.u32(width);
    w.string("rgb8");
    w.u8(0);
    w.u32(width * 3);
    w.primitive_seq(1, rgb);
    w.finish()
}

/// The `format` of encoded image bytes, from their magic number.
pub fn image_format(bytes: &[u8]) -> Option<&'static str> {
    if bytes.starts_with(b"\x89PNG") {
        Some("png")
    } else if bytes.starts_with(&[0xff, 0xd8]) {
        Some("jpeg")
    } else if bytes.starts_with(b"RIFF") && bytes.get(8..12) == Some(b"WEBP") {
        Some("webp")
    } else {
        None
    }
}

pub fn encode_compressed_image(stamp_ns: u64, frame_id: &str, format: &str, bytes: &[u8]) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(bytes.len() + 48 + frame_id.len());
    header(&mut w, stamp_ns, frame_id);
    w.string(format);
    w.primitive_seq(1, bytes);
    w.finish()
}

pub fn encode_joint_state(stamp_ns: u64, names: &[&str], position_le: &[u8]) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(position_le.len() + 64 + names.len() * 24);
    header(&mut w, stamp_ns, "");
    w.string_seq(names);
    w.primitive_seq(8, position_le);
    w.primitive_seq(8, &[]);
    w.primitive_seq(8, &[]);
    w.finish()
}

pub fn encode_array(stamp_ns: u64, dtype: DType, row_shape: &[usize], data_le: &[u8]) -> Vec<u8> {
    encode_array_in_frame(stamp_ns, "", dtype, row_shape, data_le)
}

/// A `dmpel_msgs/msg/<T>Array` message whose header names a frame (the camera, for
/// image embeddings).
pub fn encode_array_in_frame(
    stamp_ns: u64,
    frame_id: &str,
    dtype: DType,
    row_shape: &[usize],
    data_le: &[u8],
) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(data_le.len() + 32 + row_shape.len() * 4 + frame_id.len());
    header(&mut w, stamp_ns, frame_id);
    let shape: Vec<u32> = row_shape.iter().map(|&d| d as u32).collect();
    w.u32_seq(&shape);
    w.primitive_seq(dtype.size(), data_le);
    w.finish()
}

/// A `dmpel_msgs/msg/Float16Array` message; `bits_le` holds the binary16 patterns,
/// little-endian, in C order. `frame_id` names the camera for image embeddings.
pub fn encode_f16_array(stamp_ns: u64, frame_id: &str, row_shape: &[usize], bits_le: &[u8]) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(bits_le.len() + 32 + row_shape.len() * 4 + frame_id.len());
    header(&mut w, stamp_ns, frame_id);
    let shape: Vec<u32> = row_shape.iter().map(|&d| d as u32).collect();
    w.u32_seq(&shape);
    w.primitive_seq(2, bits_le);
    w.finish()
}

/// The content of a `dmpel_msgs/msg/Episode` message.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeMarker {
    pub index: u32,
    pub name: String,
    pub num_steps: u32,
    /// The source group's attributes as typed JSON (see `attrs`).
    pub attributes: String,
}

pub fn encode_episode(stamp_ns: u64, ep: &EpisodeMarker) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(ep.attributes.len() + ep.name.len() + 48);
    header(&mut w, stamp_ns, "");
    w.u32(ep.index);
    w.string(&ep.name);
    w.u32(ep.num_steps);
    w.string(&ep.attributes);
    w.finish()
}

pub fn decode_episode(msg: &[u8]) -> Result<(u64, EpisodeMarker), CdrError> {
    let mut r = CdrReader::new(msg)?;
    let (stamp, _) = read_header(&mut r)?;
    let index = r.u32()?;
    let name = r.string()?.to_string();
    let num_steps = r.u32()?;
    let attributes = r.string()?.to_string();
    r.finish()?;
    Ok((stamp, EpisodeMarker { index, name, num_steps, attributes }))
}

/// Why a message does not conform to its channel's declared type.
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    #[error(transparent)]
    Cdr(#[from] CdrError),
    #[error("{0}")]
    Content(String),
}

/// Decodes a step message of the given kind (not `Episode`), checking its internal
/// consistency. The caller checks shape and stamp against the channel.
pub fn decode_step(kind: MessageKind, msg: &[u8]) -> Result<Step<'_>, StepError> {
    let mut r = CdrReader::new(msg)?;
    let (stamp_ns, _frame) = read_header(&mut r)?;
    let step = match kind {
        MessageKind::Image => {
            let h = r.u32()? as usize;
            let w = r.u32()? as usize;
            let enc = r.string()?;
            let big = r.u8()?;
            let step = r.u32()? as usize;
            let data = r.primitive_seq(1)?;
            if enc != "rgb8" || big != 0 || step != w * 3 || data.len() != h * step {
                return Err(StepError::Content(format!(
                    "image header (encoding {enc}, {h}x{w}, step {step}) disagrees with its {} data bytes",
                    data.len()
                )));
            }
            Step { stamp_ns, shape: vec![h, w, 3], data }
        }
        MessageKind::CompressedImage => {
            let format = r.string()?;
            let data = r.primitive_seq(1)?;
            if format.is_empty() || data.is_empty() {
                return Err(StepError::Content(format!(
                    "compressed image with format `{format}` and {} data bytes",
                    data.len()
                )));
            }
            // shape: the encoded length; the reader decodes it to the channel's frame shape
            Step { stamp_ns, shape: vec![data.len()], data }
        }
        MessageKind::JointState => {
            let names = r.string_seq()?;
            let data = r.primitive_seq(8)?;
            r.primitive_seq(8)?;
            r.primitive_seq(8)?;
            if !names.is_empty() && names.len() * 8 != data.len() {
                return Err(StepError::Content(format!(
                    "joint state has {} names and {} positions",
                    names.len(),
                    data.len() / 8
                )));
            }
            Step { stamp_ns, shape: vec![data.len() / 8], data }
        }
        MessageKind::Array(_) | MessageKind::Float16Array => {
            let size = if let MessageKind::Array(d) = kind { d.size() } else { 2 };
            let shape: Vec<usize> = r.u32_seq()?.into_iter().map(|v| v as usize).collect();
            let data = r.primitive_seq(size)?;
            if shape.iter().product::<usize>() * size != data.len() {
                return Err(StepError::Content(format!(
                    "array shape {shape:?} disagrees with its {} data bytes",
                    data.len()
                )));
            }
            Step { stamp_ns, shape, data }
        }
        MessageKind::Episode => {
            return Err(StepError::Content("an episode marker is not a step".into()));
        }
    };
    r.finish()?;
    Ok(step)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_names_round_trip() {
        let mut kinds = vec![
            MessageKind::Image,
            MessageKind::CompressedImage,
            MessageKind::JointState,
            MessageKind::Episode,
            MessageKind::Float16Array,
        ];
        kinds.extend(DType::ALL.map(MessageKind::Array));
        for k in kinds {
            assert_eq!(MessageKind::from_schema_name(&k.schema_name()), Some(k));
            assert!(k.schema_text().contains("MSG: builtin_interfaces/Time"));
        }
        assert_eq!(MessageKind::from_schema_name("dmpel_msgs/msg/BoolArray"), None);
    }

    #[test]
    fn steps_round_trip() {
        let rgb: Vec<u8> = (0..2 * 3 * 3).map(|v| v as u8).collect();
        let m = encode_image(1_500_000_000, "agentview", 2, 3, &rgb);
        let s = decode_step(MessageKind::Image, &m).expect("image");
        assert_eq!((s.stamp_ns, s.shape.clone(), s.data), (1_500_000_000, vec![2, 3, 3], &rgb[..]));

        let png = b"\x89PNG fake bytes";
        let m = encode_compressed_image(3, "top", "png", png);
        let s = decode_step(MessageKind::CompressedImage, &m).expect("compressed image");
        assert_eq!((s.stamp_ns, s.data), (3, &png[..]));
        assert_eq!(image_format(png), Some("png"));

        let pos: Vec<u8> = [0.25f64, 1.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let m = encode_joint_state(50_000_000, &["a", "b"], &pos);
        let s = decode_step(MessageKind::JointState, &m).expect("joint state");
        assert_eq!((s.shape.clone(), s.data), (vec![2], &pos[..]));

        let data: Vec<u8> = (0..6i32).flat_map(|v| v.to_le_bytes()).collect();
        let m = encode_array(7, DType::Int32, &[2, 3], &data);
        let s = decode_step(MessageKind::Array(DType::Int32), &m).expect("array");
        assert_eq!((s.stamp_ns, s.shape.clone(), s.data), (7, vec![2, 3], &data[..]));
        // the wrong element type does not decode cleanly
        assert!(decode_step(MessageKind::Array(DType::Float64), &m).is_err());

        let bits: Vec<u8> = [0x3c00u16, 0xc000, 0x7bff].iter().flat_map(|v| v.to_le_bytes()).collect();
        let m = encode_f16_array(9, "agentview", &[3], &bits);
        let s = decode_step(MessageKind::Float16Array, &m).expect("f16 array");
        assert_eq!((s.stamp_ns, s.shape.clone(), s.data), (9, vec![3], &bits[..]));

        let ep = EpisodeMarker { index: 3, name: "demo_3".into(), num_steps: 9, attributes: "{}".into() };
        assert_eq!(decode_episode(&encode_episode(11, &ep)).expect("episode"), (11, ep));
    }
}
