//! Reader benchmark: the learner's input path.
//!
//! Writes a prepared file the size of a LIBERO task (50 episodes x 120 steps, two
//! 128x128 cameras, LIBERO's low-dimensional keys) with the library's writer, then
//! times, in the same run: windows (T = 10) over the low-dimensional channels, reading
//! every camera frame, and — the practical limit for the latter — decompressing the
//! same camera chunks with zstd alone.
//!
//!     cargo bench --bench read

use std::time::Instant;

use dmpel::format::attrs::AttrMap;
use dmpel::format::dtype::{Array, DType};
use dmpel::format::reader::{PreparedFile, WindowSpec};
use dmpel::format::writer::{PreparedWriter, WriterOptions};
use dmpel::format::KeySpec;

#[global_allocator]
static ALLOCATOR: dmpel::Allocator = dmpel::Allocator;

const EPISODES: usize = 50;
const STEPS: usize = 120;
const SIZE: usize = 128;

fn f64_rows(n: usize, d: usize, seed: usize) -> Array {
    let data = (0..n * d).flat_map(|i| (((i * 7919 + seed) % 1000) as f64 / 500.0 - 1.0).to_le_bytes()).collect();
    Array::new(DType::Float64, vec![n, d], data)
}

/// A static textured scene with a moving square: compresses like rendered frames.
fn frames(n: usize, seed: usize) -> Array {
    let mut data = Vec::with_capacity(n * SIZE * SIZE * 3);
    for t in 0..n {
        let (cx, cy) = ((t * 3 + seed) % SIZE, (t * 2 + seed / 2) % SIZE);
        for y in 0..SIZE {
            for x in 0..SIZE {
                let inside = x.abs_diff(cx) < 10 && y.abs_diff(cy) < 10;
                for c in 0..3 {
                    let tex = ((x * 31 + y * 17 + c * 7) % 23) as u8;
                    data.push(if inside { 200 + c as u8 * 20 } else { 90 + tex + (y as u8 / 4) });
                }
            }
        }
    }
    Array::new(DType::Uint8, vec![n, SIZE, SIZE, 3], data)
}

fn main() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("bench.mcap");
    let keys = vec![
        KeySpec::new("actions", DType::Float64, vec![7]),
        KeySpec::new("states", DType::Float64, vec![79]),
        KeySpec::new("robot_states", DType::Float64, vec![9]),
        KeySpec::new("obs/agentview_rgb", DType::Uint8, vec![SIZE, SIZE, 3]),
        KeySpec::new("obs/eye_in_hand_rgb", DType::Uint8, vec![SIZE, SIZE, 3]),
        KeySpec::new("obs/gripper_states", DType::Float64, vec![2]),
        KeySpec::new("obs/joint_states", DType::Float64, vec![7]),
        KeySpec::new("obs/ee_states", DType::Float64, vec![6]),
    ];
    let t = Instant::now();
    let file = std::fs::File::create(&path).expect("create");
    let mut w = PreparedWriter::new(std::io::BufWriter::new(file), keys, 20.0, "opengl", &WriterOptions::default())
        .expect("writer");
    for e in 0..EPISODES {
        let arrays = vec![
            f64_rows(STEPS, 7, e),
            f64_rows(STEPS, 79, e + 1),
            f64_rows(STEPS, 9, e + 2),
            frames(STEPS, e),
            frames(STEPS, e + 64),
            f64_rows(STEPS, 2, e + 3),
            f64_rows(STEPS, 7, e + 4),
            f64_rows(STEPS, 6, e + 5),
        ];
        w.write_episode(&format!("demo_{e}"), &AttrMap::new(), &arrays).expect("episode");
    }
    drop(w.finish(Default::default(), vec![]).expect("finish"));
    println!(
        "wrote a {:.1} MB file in {:.2} s",
        std::fs::metadata(&path).expect("size").len() as f64 / 1e6,
        t.elapsed().as_secs_f64()
    );

    let t = Instant::now();
    let f = PreparedFile::open(&path).expect("open");
    println!("open (summary + metadata): {:.2} ms", t.elapsed().as_secs_f64() * 1e3);

    let low = ["actions", "obs/joint_states", "obs/gripper_states"];
    let t = Instant::now();
    let mut n = 0usize;
    for w in f.windows(&low, WindowSpec::default()) {
        n += w.expect("window").arrays.len();
    }
    let s = t.elapsed().as_secs_f64();
    println!(
        "windows of {} (T=10): {:.0} windows/s ({} windows in {:.3} s)",
        low.join("+"),
        n as f64 / 3.0 / s,
        n / 3,
        s
    );

    let cams = ["obs/agentview_rgb", "obs/eye_in_hand_rgb"];
    let t = Instant::now();
    let mut bytes = 0usize;
    for ep in 0..f.episodes().len() {
        for a in f.read_episode(ep, &cams).expect("read") {
            bytes += a.data.len();
        }
    }
    let ours = t.elapsed().as_secs_f64();

    // The practical limit: zstd alone on the same chunks.
    let cam_ids: Vec<u16> = f.summary().channels.values().filter(|c| c.topic.ends_with("_rgb")).map(|c| c.id).collect();
    let t = Instant::now();
    let mut raw = 0usize;
    for c in &f.summary().chunk_indexes {
        if !c.message_index_offsets.keys().any(|id| cam_ids.contains(id)) {
            continue;
        }
        let start = c.chunk_start_offset as usize + 9;
        // chunk record: start, end, uncompressed size, crc, compression string, records length, records
        let body = &f.bytes()[start..start + c.chunk_length as usize - 9];
        let clen = u32::from_le_bytes(body[28..32].try_into().expect("len")) as usize;
        let records = &body[32 + clen + 8..];
        raw += zstd::bulk::decompress(records, c.uncompressed_size as usize).expect("zstd").len();
    }
    let limit = t.elapsed().as_secs_f64();
    let frames_n = bytes / (SIZE * SIZE * 3);
    println!(
        "camera frames: {:.0} frames/s, {:.0} MB/s ({} frames in {ours:.3} s)",
        frames_n as f64 / ours,
        bytes as f64 / 1e6 / ours,
        frames_n
    );
    println!(
        "zstd alone on the same chunks: {:.0} MB/s ({:.1} MB in {limit:.3} s)",
        raw as f64 / 1e6 / limit,
        raw as f64 / 1e6
    );
    println!("reader / zstd alone: {:.0}%", limit / ours * 100.0);
}
