//! `dmpel-data convert` on LeRobot datasets (v2.1 and v3.0), through the real binary.
//! Fixtures: `tools/py/lerobot_fixture.py` writes them with pyarrow and the ffmpeg CLI
//! (real AV1 and h264 video) in LeRobot's layout, and the ground truth beside them.
#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;
use dmpel::format::dtype::DType;
use dmpel::format::reader::PreparedFile;
use serde_json::Value;

const CAMERAS: [&str; 2] = ["observation.images.image", "observation.images.wrist_image"];

fn python() -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/.venv-test/bin/python");
    assert!(p.exists(), "{} is missing; hint: run tools/setup-deps", p.display());
    p
}

/// Writes a fixture dataset at `dir/name` and returns (dataset, truth).
fn fixture(dir: &Path, name: &str, version: &str, codec: &str, episodes: usize) -> (PathBuf, Value) {
    fixture_with(dir, name, version, codec, episodes, &[])
}

fn fixture_with(
    dir: &Path,
    name: &str,
    version: &str,
    codec: &str,
    episodes: usize,
    extra: &[&str],
) -> (PathBuf, Value) {
    let out = dir.join(name);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/py/lerobot_fixture.py");
    let o = Command::new(python())
        .arg(&script)
        .arg(&out)
        .args(["--version", version, "--codec", codec, "--episodes", &episodes.to_string(), "--steps", "10"])
        .args(["--size", "64", "--per-file", "2"])
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "fixture writer failed: {}", String::from_utf8_lossy(&o.stderr));
    let truth_dir = PathBuf::from(format!("{}.truth", out.display()));
    let truth: Value = serde_json::from_str(&std::fs::read_to_string(truth_dir.join("truth.json")).unwrap()).unwrap();
    (out, truth)
}

fn truth_frames(dataset: &Path, cam: &str, episode: i64) -> Vec<u8> {
    std::fs::read(format!("{}.truth/{cam}/episode_{episode:06}.rgb", dataset.display())).unwrap()
}

/// A whole video decoded by the ffmpeg CLI (the reference decoder) to rgb24.
fn cli_frames(path: &Path) -> Vec<u8> {
    let o = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-i"])
        .arg(path)
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .output()
        .unwrap();
    assert!(o.status.success(), "ffmpeg: {}", String::from_utf8_lossy(&o.stderr));
    o.stdout
}

/// The video file of an episode and the frame number of its first frame in it (the
/// fixture packs 2 episodes per v3.0 file).
fn video_of(dataset: &Path, truth: &Value, cam: &str, idx: i64) -> (PathBuf, usize) {
    if truth["version"].as_str().unwrap().starts_with("v2") {
        return (dataset.join(format!("videos/chunk-000/{cam}/episode_{idx:06}.mp4")), 0);
    }
    let file = idx / 2;
    let eps = truth["episodes"].as_array().unwrap();
    let offset = (file * 2..idx).map(|e| eps[e as usize]["length"].as_u64().unwrap() as usize).sum();
    (dataset.join(format!("videos/{cam}/chunk-000/file-{file:03}.mp4")), offset)
}

fn stem(task: &str) -> String {
    dmpel::convert::lerobot::task_file_stem(task)
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).abs()).sum::<f64>() / a.len() as f64
}

/// Every episode of every task output equals the source: vectors exactly; frames equal
/// to what the ffmpeg CLI decodes from the same video, within codec tolerance of the
/// frames before encoding, and each closer to its own source frame than to its
/// neighbours (so frames are located by timestamp, none shifted).
fn check_against_truth(out: &Path, dataset: &Path, truth: &Value, mapped: bool) {
    let eps = truth["episodes"].as_array().unwrap();
    let tasks = truth["tasks"].as_array().unwrap();
    let size = truth["size"].as_u64().unwrap() as usize;
    let frame = size * size * 3;
    let mut seen = 0;
    let mut decoded: std::collections::BTreeMap<PathBuf, Vec<u8>> = Default::default();
    for task in tasks {
        let task = task.as_str().unwrap();
        let f = PreparedFile::open(out.join(format!("{}.mcap", stem(task)))).unwrap();
        assert_eq!(f.instruction(), task);
        assert_eq!(f.rate_hz(), truth["fps"].as_f64().unwrap());
        assert_eq!(f.info()["image_convention"], "opencv");
        let mine: Vec<&Value> = eps.iter().filter(|e| e["task"] == task).collect();
        assert_eq!(f.episodes().len(), mine.len());
        for (k, e) in mine.iter().enumerate() {
            let idx = e["episode_index"].as_i64().unwrap();
            let n = e["length"].as_u64().unwrap() as usize;
            assert_eq!(f.episodes()[k].name, format!("episode_{idx:06}"));
            assert_eq!(f.episodes()[k].num_steps, n);
            let state: Vec<f64> = e["observation.state"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
                .collect();
            let action: Vec<f64> = e["action"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
                .collect();
            let cols = |v: &[f64], w: usize, a: usize, b: usize| -> Vec<f64> {
                v.chunks(w).flat_map(|r| r[a..b].to_vec()).collect()
            };
            if mapped {
                let ee = f.read_channel(k, "obs/ee_states").unwrap();
                assert_eq!((ee.dtype, ee.shape.clone()), (DType::Float64, vec![n, 6]));
                assert_eq!(ee.to_f64(), cols(&state, 8, 0, 6));
                let g = f.read_channel(k, "obs/gripper_states").unwrap();
                assert_eq!(g.to_f64(), cols(&state, 8, 6, 8));
                let a = f.read_channel(k, "actions").unwrap();
                assert_eq!((a.dtype, a.to_f64()), (DType::Float64, action.clone()));
            } else {
                let s = f.read_channel(k, "observation.state").unwrap();
                assert_eq!((s.dtype, s.shape.clone()), (DType::Float32, vec![n, 8]));
                assert_eq!(s.to_f64(), state);
                let a = f.read_channel(k, "action").unwrap();
                assert_eq!(a.to_f64(), action);
            }
            for (cam, key) in CAMERAS.iter().zip(["obs/agentview_rgb", "obs/eye_in_hand_rgb"]) {
                let key = if mapped { key } else { cam };
                let got = f.read_channel(k, key).unwrap();
                assert_eq!((got.dtype, got.shape.clone()), (DType::Uint8, vec![n, size, size, 3]));
                let want = truth_frames(dataset, cam, idx);
                assert_eq!(want.len(), n * frame);
                let (video, first) = video_of(dataset, truth, cam, idx);
                let reference = decoded.entry(video.clone()).or_insert_with(|| cli_frames(&video));
                assert!(
                    got.data[..] == reference[first * frame..(first + n) * frame],
                    "{key} episode {idx}: frames differ from the ffmpeg CLI's decoding of {}",
                    video.display()
                );
                for i in 0..n {
                    let g = &got.data[i * frame..(i + 1) * frame];
                    let own = mean_abs_diff(g, &want[i * frame..(i + 1) * frame]);
                    assert!(own < 10.0, "{key} episode {idx} frame {i}: mean abs error {own:.2}");
                    for j in [i.wrapping_sub(1), i + 1] {
                        if j < n {
                            let other = mean_abs_diff(g, &want[j * frame..(j + 1) * frame]);
                            assert!(own < other, "{key} episode {idx} frame {i} is closer to source frame {j}");
                        }
                    }
                }
            }
            seen += 1;
        }
        // The source's metadata travels with the output.
        let info: Value = serde_json::from_str(&f.metadata("lerobot.info").unwrap()["json"]).unwrap();
        let src: Value =
            serde_json::from_str(&std::fs::read_to_string(dataset.join("meta/info.json")).unwrap()).unwrap();
        assert_eq!(info, src);
        assert!(f.metadata("lerobot.stats").is_some());
        assert!(f.metadata("lerobot.files").unwrap()["json"].contains("meta/info.json"));
    }
    assert_eq!(seen, eps.len());
}

#[test]
fn v3_av1_with_the_libero_mapping_matches_the_source() {
    let dir = tempfile::tempdir().unwrap();
    let (ds, truth) = fixture(dir.path(), "libero_v3", "v3.0", "av1", 5);
    let out = dir.path().join("prepared");
    let o = run(&["convert", ds.to_str().unwrap(), "-o", out.to_str().unwrap(), "--preset", "libero"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stdout(&o).matches("wrote ").count(), 2, "{}", stdout(&o));
    check_against_truth(&out, &ds, &truth, true);
    let f = PreparedFile::open(out.join(format!("{}.mcap", stem(truth["tasks"][0].as_str().unwrap())))).unwrap();
    let kinds: Vec<String> = f.keys().iter().map(|k| format!("{} {}", k.key, k.message_kind().schema_name())).collect();
    assert!(kinds.contains(&"obs/gripper_states sensor_msgs/msg/JointState".to_string()), "{kinds:?}");
    assert!(kinds.contains(&"obs/agentview_rgb sensor_msgs/msg/Image".to_string()), "{kinds:?}");
    assert_eq!(f.info()["source_format"], "lerobot_v3.0");
    // validate and inspect work on it unchanged
    let v = run(&["validate", out.to_str().unwrap()]);
    assert!(v.status.success(), "{}{}", stdout(&v), stderr(&v));
    let i = run(&["inspect", out.to_str().unwrap()]);
    assert!(i.status.success() && stdout(&i).contains(truth["tasks"][0].as_str().unwrap()), "{}", stdout(&i));
    // a second run finds the outputs up to date
    let again = run(&["convert", ds.to_str().unwrap(), "-o", out.to_str().unwrap(), "--preset", "libero"]);
    assert!(again.status.success());
    assert_eq!(stdout(&again).matches("up to date").count(), 2, "{}", stdout(&again));
    // another mapping is another conversion: refused without --overwrite
    let other = run(&["convert", ds.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert!(!other.status.success() && stderr(&other).contains("--overwrite"), "{}", stderr(&other));
}

#[test]
fn v21_h264_unmapped_keeps_lerobot_names_and_parquet_images() {
    let dir = tempfile::tempdir().unwrap();
    let (ds, truth) = fixture_with(dir.path(), "v21", "v2.1", "h264", 3, &["--image-feature"]);
    let out = dir.path().join("prepared");
    let o = run(&["convert", ds.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    check_against_truth(&out, &ds, &truth, false);
    let f = PreparedFile::open(out.join(format!("{}.mcap", stem(truth["tasks"][0].as_str().unwrap())))).unwrap();
    let topics: Vec<&str> = f.keys().iter().map(|k| k.topic.as_str()).collect();
    let want = ["/action", "/observation_images_image", "/observation_images_top", "/observation_images_wrist_image"];
    assert_eq!(topics[..4], want);
    assert_eq!(topics[4..], ["/observation_state"]);
    // `image` features (PNG in the parquet) are lossless: exactly the source frames
    let mut checked = 0;
    for t in truth["tasks"].as_array().unwrap() {
        let f = PreparedFile::open(out.join(format!("{}.mcap", stem(t.as_str().unwrap())))).unwrap();
        for (k, e) in f.episodes().iter().enumerate() {
            let idx: i64 = e.name.trim_start_matches("episode_").parse().unwrap();
            let got = f.read_channel(k, "observation.images.top").unwrap();
            assert!(got.data == truth_frames(&ds, "observation.images.top", idx), "episode {idx}");
            checked += 1;
        }
    }
    assert_eq!(checked, 3);
    // --keep-compressed: the same frames, carried as the PNG bytes stored
    let kept = dir.path().join("kept");
    let o = run(&["convert", ds.to_str().unwrap(), "-o", kept.to_str().unwrap(), "--keep-compressed"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let t0 = format!("{}.mcap", stem(truth["tasks"][0].as_str().unwrap()));
    let (a, b) = (PreparedFile::open(out.join(&t0)).unwrap(), PreparedFile::open(kept.join(&t0)).unwrap());
    let k = b.key("observation.images.top").unwrap();
    assert_eq!(k.message_kind().schema_name(), "sensor_msgs/msg/CompressedImage");
    assert!(b.key("observation.images.image").unwrap().message_kind().schema_name().ends_with("/Image"));
    for ep in 0..a.episodes().len() {
        assert!(
            a.read_channel(ep, "observation.images.top").unwrap()
                == b.read_channel(ep, "observation.images.top").unwrap()
        );
    }
    let v = run(&["validate", kept.to_str().unwrap()]);
    assert!(v.status.success(), "{}{}", stdout(&v), stderr(&v));
    assert_eq!(f.info()["source_format"], "lerobot_v2.1");
    // v2.1 keeps the per-episode stats of its episodes
    let stats: Value = serde_json::from_str(&f.metadata("lerobot.stats").unwrap()["json"]).unwrap();
    assert_eq!(stats.as_array().unwrap().len(), f.episodes().len());
    let v = run(&["validate", out.to_str().unwrap()]);
    assert!(v.status.success(), "{}{}", stdout(&v), stderr(&v));
}

#[test]
fn v20_hevc_converts_and_keeps_its_stats() {
    let dir = tempfile::tempdir().unwrap();
    let (ds, truth) = fixture(dir.path(), "v20", "v2.0", "hevc", 2);
    let out = dir.path().join("prepared");
    let o = run(&["convert", ds.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    check_against_truth(&out, &ds, &truth, false);
    let f = PreparedFile::open(out.join(format!("{}.mcap", stem(truth["tasks"][0].as_str().unwrap())))).unwrap();
    assert_eq!(f.info()["source_format"], "lerobot_v2.0");
    assert_eq!(
        f.info()["lerobot_video_codecs"],
        r#"{"observation.images.image":"hevc","observation.images.wrist_image":"hevc"}"#
    );
    let stats = &f.metadata("lerobot.stats").unwrap()["json"];
    assert_eq!(stats, &std::fs::read_to_string(ds.join("meta/stats.json")).unwrap());
}

fn write(p: &Path, s: &str) {
    std::fs::write(p, s).unwrap();
}

#[test]
fn bad_episodes_are_skipped_with_exit_code_3() {
    let dir = tempfile::tempdir().unwrap();
    let (ds, truth) = fixture(dir.path(), "bad", "v2.1", "h264", 6);
    let vid = |e: usize, cam: &str| ds.join(format!("videos/chunk-000/{cam}/episode_{e:06}.mp4"));
    // episode 0: its video is gone; 1: a video shorter than its episode; 2: an
    // undecodable video; 3: a parquet whose rows disagree with episodes.jsonl.
    std::fs::remove_file(vid(0, CAMERAS[0])).unwrap();
    let short = dir.path().join("short.mp4");
    let ff = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-y", "-i"])
        .arg(vid(1, CAMERAS[1]))
        .args(["-frames:v", "4", "-c", "copy"])
        .arg(&short)
        .status()
        .unwrap();
    assert!(ff.success());
    std::fs::rename(&short, vid(1, CAMERAS[1])).unwrap();
    write(&vid(2, CAMERAS[0]), "this is not a video");
    let ep_meta = ds.join("meta/episodes.jsonl");
    let text = std::fs::read_to_string(&ep_meta).unwrap();
    let lines: Vec<String> = text
        .lines()
        .map(|l| {
            let mut v: Value = serde_json::from_str(l).unwrap();
            if v["episode_index"] == 3 {
                v["length"] = Value::from(v["length"].as_i64().unwrap() + 1);
            }
            v.to_string()
        })
        .collect();
    write(&ep_meta, &(lines.join("\n") + "\n"));

    let out = dir.path().join("prepared");
    let o = run(&["convert", ds.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(err.contains(&format!("{}: episode 0: video file is missing", vid(0, CAMERAS[0]).display())), "{err}");
    assert!(err.contains(&format!("{}: episode 1: video ends at", vid(1, CAMERAS[1]).display())), "{err}");
    assert!(err.contains("shorter than the episode"), "{err}");
    assert!(err.contains(&format!("{}: episode 2: cannot open as video", vid(2, CAMERAS[0]).display())), "{err}");
    assert!(
        err.contains("episode_000003.parquet: episode 3: has 10 rows, the episodes metadata says length 11"),
        "{err}"
    );
    // the other episodes (4 and 5) are converted, and each output validates
    let mut written = 0;
    for t in truth["tasks"].as_array().unwrap() {
        let p = out.join(format!("{}.mcap", stem(t.as_str().unwrap())));
        let f = PreparedFile::open(&p).unwrap();
        written += f.episodes().len();
        assert_eq!(f.info()["lerobot_skipped_episodes"], "2");
    }
    assert_eq!(written, 2);
    assert!(run(&["validate", out.to_str().unwrap()]).status.success());
    assert!(!entries(&out).iter().any(|e| e.starts_with('.')), "{:?}", entries(&out));
}

#[test]
fn bad_meta_files_and_versions_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (ds, _) = fixture(dir.path(), "meta", "v3.0", "h264", 2);
    let out = dir.path().join("prepared");
    let info_path = ds.join("meta/info.json");
    let info = std::fs::read_to_string(&info_path).unwrap();

    write(&info_path, &info.replace("\"v3.0\"", "\"v1.6\""));
    let o = run(&["convert", ds.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains(&format!("{}: codebase_version `v1.6` is not supported", info_path.display())),
        "{}",
        stderr(&o)
    );

    write(&info_path, &info);
    std::fs::rename(ds.join("meta/tasks.parquet"), dir.path().join("tasks.parquet")).unwrap();
    let o = run(&["convert", ds.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("meta/tasks.parquet: cannot open"), "{}", stderr(&o));
    std::fs::rename(dir.path().join("tasks.parquet"), ds.join("meta/tasks.parquet")).unwrap();

    // a mapping naming a feature the dataset lacks is a usage error
    let o = run(&["convert", ds.to_str().unwrap(), "-o", out.to_str().unwrap(), "--map", "actions=nope"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("the dataset has no feature `nope`"), "{}", stderr(&o));
    assert!(entries(&out).is_empty(), "{:?}", entries(&out));

    // a hub cache folder resolves to its snapshot
    let hub = dir.path().join("datasets--org--name");
    std::fs::create_dir_all(hub.join("snapshots")).unwrap();
    std::fs::create_dir_all(hub.join("refs")).unwrap();
    std::fs::rename(&ds, hub.join("snapshots/abc123")).unwrap();
    write(&hub.join("refs/main"), "abc123");
    let o = run(&["convert", hub.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let f = PreparedFile::open(out.join("put_the_black_bowl_on_the_plate.mcap")).unwrap();
    assert_eq!(f.info()["source_file"], "datasets--org--name@abc123");
}

/// What a sharded run (pipelines/ray_job.py) relies on: `--list` names every output of a
/// mixed input set (a LeRobot dataset task by task, LIBERO files) without writing
/// anything, and `--only INPUT [--task-index N]` writes exactly that one output, the same
/// bytes as the whole run writes.
#[test]
fn list_and_only_shard_a_run_into_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let (ds, truth) = fixture(dir.path(), "shards", "v3.0", "av1", 3);
    let demos = dir.path().join("demos");
    std::fs::create_dir_all(&demos).unwrap();
    libero_fixture(2, 6, 16).write(&demos.join("a_demo.hdf5"));
    libero_fixture(1, 5, 16).write(&demos.join("b_demo.hdf5"));
    let (whole, shards) = (dir.path().join("whole"), dir.path().join("shards_out"));
    let args = |out: &Path| vec!["convert".to_string(), s(&ds).into(), s(&demos).into(), "-o".into(), s(out).into()];
    let run_with = |out: &Path, extra: &[&str]| {
        let mut a = args(out);
        a.extend(extra.iter().map(|x| x.to_string()));
        run(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let l = run_with(&shards, &["--list"]);
    assert!(l.status.success(), "{}", stderr(&l));
    assert!(!shards.exists(), "--list wrote nothing");
    let listed: Vec<Value> = stdout(&l).lines().map(|x| serde_json::from_str(x).unwrap()).collect();
    let tasks = truth["tasks"].as_array().unwrap();
    let mut want: Vec<(String, Option<i64>, String)> = (0..tasks.len())
        .map(|i| (s(&ds).to_string(), Some(i as i64), format!("{}.mcap", stem(tasks[i].as_str().unwrap()))))
        .collect();
    for f in ["a_demo", "b_demo"] {
        want.push((s(&demos.join(format!("{f}.hdf5"))).to_string(), None, format!("{f}.mcap")));
    }
    let got: Vec<(String, Option<i64>, String)> = listed
        .iter()
        .map(|v| {
            let out = PathBuf::from(v["output"].as_str().unwrap());
            assert_eq!(out.parent(), Some(shards.as_path()));
            let name = out.file_name().unwrap().to_string_lossy().into_owned();
            (v["input"].as_str().unwrap().to_string(), v["task_index"].as_i64(), name)
        })
        .collect();
    assert_eq!(got, want);
    // one output per run, each equal to the whole run's
    let o = run_with(&whole, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    for (input, task, name) in &want {
        let mut extra = vec!["--only", input.as_str()];
        let t = task.map(|t| t.to_string());
        if let Some(t) = &t {
            extra.extend(["--task-index", t.as_str()]);
        }
        let before = entries(&shards).len();
        let o = run_with(&shards, &extra);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(stdout(&o).lines().count(), 1, "one file, no total: {}", stdout(&o));
        assert_eq!(entries(&shards).len(), before + 1, "{:?}", entries(&shards));
        assert!(std::fs::read(shards.join(name)).unwrap() == std::fs::read(whole.join(name)).unwrap(), "{name}");
    }
    // what is not among the inputs is a usage error
    let o = run_with(&shards, &["--only", s(&dir.path().join("nothing.hdf5"))]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("nothing.hdf5: not among the inputs"), "{}", stderr(&o));
    let o = run_with(&shards, &["--only", s(&ds), "--task-index", "7"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--task-index 7"), "{}", stderr(&o));
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}
