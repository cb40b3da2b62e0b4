//! `dmpel-data` through the real binary: round trip, outputs, exit codes, bad input.
#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::*;
use dmpel::format::dtype::DType;
use dmpel::format::reader::{PreparedFile, WindowSpec};
use hdf5::types::{TypeDescriptor, VarLenAscii, VarLenUnicode};

/// Everything in an HDF5 file, flattened: path → (type, shape, value bytes).
fn h5_tree(path: &Path) -> BTreeMap<String, (String, Vec<usize>, Vec<u8>)> {
    fn value(c: &hdf5::Container, desc: &TypeDescriptor) -> Vec<u8> {
        match desc {
            TypeDescriptor::VarLenUnicode => c.read_scalar::<VarLenUnicode>().expect("str").as_bytes().to_vec(),
            TypeDescriptor::VarLenAscii => c.read_scalar::<VarLenAscii>().expect("str").as_bytes().to_vec(),
            d => match dmpel::libero::dtype_of(d).expect("numeric") {
                DType::Uint8 => c.read_raw::<u8>().expect("u8"),
                DType::Int64 => bytemuck::cast_slice(&c.read_raw::<i64>().expect("i64")).to_vec(),
                DType::Float64 => bytemuck::cast_slice(&c.read_raw::<f64>().expect("f64")).to_vec(),
                other => panic!("unexpected {other}"),
            },
        }
    }
    fn attrs(loc: &hdf5::Location, at: &str, out: &mut BTreeMap<String, (String, Vec<usize>, Vec<u8>)>) {
        for n in loc.attr_names().expect("attrs") {
            let a = loc.attr(&n).expect("attr");
            let d = a.dtype().expect("t").to_descriptor().expect("d");
            out.insert(format!("{at}@{n}"), (format!("{d:?}"), a.shape(), value(&a, &d)));
        }
    }
    fn walk(g: &hdf5::Group, at: &str, out: &mut BTreeMap<String, (String, Vec<usize>, Vec<u8>)>) {
        attrs(g, at, out);
        for m in g.member_names().expect("members") {
            let p = format!("{at}/{m}");
            if let Ok(ds) = g.dataset(&m) {
                let d = ds.dtype().expect("t").to_descriptor().expect("d");
                out.insert(p, (format!("{d:?}"), ds.shape(), value(&ds, &d)));
            } else {
                walk(&g.group(&m).expect("group"), &p, out);
            }
        }
    }
    let f = hdf5::File::open(path).expect("open");
    let mut out = BTreeMap::new();
    walk(&f, "", &mut out);
    out
}

fn fixture_file(dir: &Path, fx: &Fixture) -> std::path::PathBuf {
    let p = dir.join(format!("{}_demo.hdf5", task_name()));
    fx.write(&p);
    p
}

#[test]
fn convert_then_export_reproduces_the_source_exactly() {
    let tmp = tempfile::tempdir().expect("tmp");
    let src = fixture_file(tmp.path(), &libero_fixture(3, 12, 16));
    let out = tmp.path().join("prepared");
    let o = run(&["convert", src.to_str().unwrap(), "-o", out.to_str().unwrap(), "--chunk-size", "8K"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mcap = out.join(format!("{}_demo.mcap", task_name()));
    assert_eq!(entries(&out), vec![mcap.file_name().unwrap().to_string_lossy().to_string()]);

    let o = run(&["validate", mcap.to_str().unwrap()]);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));

    let back = tmp.path().join("back");
    let o = run(&["export", mcap.to_str().unwrap(), "-o", back.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let exported = back.join(src.file_name().unwrap());
    let (a, b) = (h5_tree(&src), h5_tree(&exported));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert_eq!(v, &b[k], "{k} differs after the round trip");
    }
    // a second export refuses to overwrite
    let o = run(&["export", mcap.to_str().unwrap(), "-o", back.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("--overwrite"), "{}", stderr(&o));
}

#[test]
fn reader_api_reads_episodes_channels_and_windows() {
    let tmp = tempfile::tempdir().expect("tmp");
    let fx = libero_fixture(3, 12, 16);
    let src = fixture_file(tmp.path(), &fx);
    let out = tmp.path().join("prepared");
    let o = run(&["convert", src.to_str().unwrap(), "-o", out.to_str().unwrap(), "--chunk-size", "4K"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let f = PreparedFile::open(out.join(format!("{}_demo.mcap", task_name()))).expect("open");
    assert_eq!(f.instruction(), "pick up the ketchup and place it in the basket");
    assert_eq!(f.episodes().iter().map(|e| e.num_steps).collect::<Vec<_>>(), vec![12, 13, 14]);
    for (ep, demo) in fx.demos.iter().enumerate() {
        for (key, want) in &demo.arrays {
            assert_eq!(&f.read_channel(ep, key).expect("read"), want, "episode {ep} {key}");
        }
        assert_eq!(f.episode_marker(ep).expect("marker").name, demo.name);
    }
    // low-dimensional channels never share a chunk with camera frames
    let s = f.summary();
    let cam: Vec<u16> = s.channels.values().filter(|c| c.topic.ends_with("_rgb")).map(|c| c.id).collect();
    for c in &s.chunk_indexes {
        let has_cam = c.message_index_offsets.keys().any(|id| cam.contains(id));
        assert!(!has_cam || c.message_index_offsets.len() == 1, "a camera chunk holds other channels");
    }
    // windows: T = 10, stride 1, padded at the end: one window per step
    let keys = ["actions", "obs/joint_states"];
    let wins: Vec<_> = f.windows(&keys, WindowSpec::default()).collect::<Result<_, _>>().expect("windows");
    assert_eq!(wins.len(), 12 + 13 + 14);
    let last = wins.last().expect("a window");
    assert_eq!((last.episode, last.start, last.valid), (2, 13, 1));
    let row = 7 * 8;
    let a = &last.arrays[0].data;
    assert_eq!(last.arrays[0].shape, vec![10, 7]);
    assert_eq!(&a[..row], &a[9 * row..], "padding repeats the last step");
    let full: Vec<_> =
        f.windows(&keys, WindowSpec { len: 10, stride: 5, pad_end: false }).collect::<Result<_, _>>().expect("windows");
    assert_eq!(full.iter().map(|w| (w.episode, w.start)).collect::<Vec<_>>(), vec![(0, 0), (1, 0), (2, 0)]);
    assert!(f.read_channel(0, "no/such/key").unwrap_err().to_string().contains("no key `no/such/key`"));
}

#[test]
fn conversion_is_deterministic_and_reruns_skip_valid_outputs() {
    let tmp = tempfile::tempdir().expect("tmp");
    let src = fixture_file(tmp.path(), &libero_fixture(2, 11, 8));
    let (o1, o2) = (tmp.path().join("a"), tmp.path().join("b"));
    for o in [&o1, &o2] {
        let r = run(&["convert", src.to_str().unwrap(), "-o", o.to_str().unwrap()]);
        assert!(r.status.success(), "{}", stderr(&r));
    }
    let name = format!("{}_demo.mcap", task_name());
    let a = std::fs::read(o1.join(&name)).expect("a");
    assert_eq!(a, std::fs::read(o2.join(&name)).expect("b"), "same input, different bytes");
    let r = run(&["convert", src.to_str().unwrap(), "-o", o1.to_str().unwrap()]);
    assert!(r.status.success() && stdout(&r).starts_with("up to date"), "{}", stdout(&r));
    // a different source with the same name is refused, and the existing file is kept
    let mut fx = libero_fixture(2, 11, 8);
    fx.demo_mut(0).array_mut("actions").data[0] ^= 1;
    fx.write(&src);
    let r = run(&["convert", src.to_str().unwrap(), "-o", o1.to_str().unwrap()]);
    assert_eq!(r.status.code(), Some(1));
    assert!(stderr(&r).contains("--overwrite"), "{}", stderr(&r));
    assert_eq!(std::fs::read(o1.join(&name)).expect("kept"), a);
    let r = run(&["convert", src.to_str().unwrap(), "-o", o1.to_str().unwrap(), "--overwrite"]);
    assert!(r.status.success(), "{}", stderr(&r));
}

#[test]
fn inspect_reports_counts_and_compression() {
    let tmp = tempfile::tempdir().expect("tmp");
    let src = fixture_file(tmp.path(), &libero_fixture(2, 10, 32));
    let out = tmp.path().join("p");
    assert!(run(&["convert", src.to_str().unwrap(), "-o", out.to_str().unwrap()]).status.success());
    let o = run(&["inspect", "--json", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    let r = &v[0];
    assert_eq!(r["episodes"], 2);
    assert_eq!(r["frames"], 21);
    let chans = r["channels"].as_array().expect("channels");
    assert_eq!(chans.len(), 13); // 12 keys + /episode
    let img = chans.iter().find(|c| c["topic"] == "/obs/agentview_rgb").expect("camera");
    assert_eq!((img["schema"].as_str(), img["messages"].as_u64()), (Some("sensor_msgs/msg/Image"), Some(21)));
    assert!(r["compression_ratio"].as_f64().expect("ratio") > 1.0);
    let o = run(&["inspect", out.to_str().unwrap()]);
    assert!(stdout(&o).contains("instruction  pick up the ketchup"), "{}", stdout(&o));
}

/// Each bad input: exit 1, a one-line error naming the file and the key, no output.
#[test]
fn bad_inputs_fail_cleanly_with_no_partial_output() {
    type Mutate = fn(&mut Fixture);
    let cases: Vec<(&str, Mutate, &str)> = vec![
        (
            "missing key",
            |f| f.demo_mut(1).remove("obs/joint_states"),
            "data/demo_1/obs/joint_states: missing required dataset",
        ),
        (
            "length mismatch",
            |f| {
                let a = f.demo_mut(0).array_mut("obs/ee_pos");
                a.shape[0] -= 1;
                a.data.truncate(a.shape[0] * 3 * 8);
            },
            "data/demo_0/obs/ee_pos: has 11 steps but actions has 12",
        ),
        (
            "wrong dtype",
            |f| {
                let a = f.demo_mut(0).array_mut("actions");
                a.dtype = DType::Int64;
            },
            "data/demo_0/actions: expected float array of shape (steps, 7), found int64",
        ),
        (
            "wrong shape",
            |f| {
                let a = f.demo_mut(0).array_mut("actions");
                a.shape = vec![12 * 7];
            },
            "data/demo_0/actions: expected float array of shape (steps, 7), found float64 [84]",
        ),
        (
            "nan",
            |f| {
                let a = f.demo_mut(1).array_mut("obs/gripper_states");
                a.data[8 * 5..8 * 6].copy_from_slice(&f64::NAN.to_le_bytes());
            },
            "data/demo_1/obs/gripper_states: NaN or infinite value at step 2",
        ),
        (
            "empty demo",
            |f| {
                for (_, a) in &mut f.demo_mut(1).arrays {
                    a.data.clear();
                    a.shape[0] = 0;
                }
                f.demo_mut(1).attrs.retain(|(k, _)| k != "num_samples");
            },
            "data/demo_1: is an empty demonstration",
        ),
        (
            "no instruction",
            |f| f.data_attrs.retain(|(k, _)| k != "problem_info"),
            "data@problem_info: missing string attribute",
        ),
    ];
    for (what, mutate, want) in cases {
        let tmp = tempfile::tempdir().expect("tmp");
        let mut fx = libero_fixture(2, 12, 8);
        mutate(&mut fx);
        let src = fixture_file(tmp.path(), &fx);
        let out = tmp.path().join("out");
        let o = run(&["convert", src.to_str().unwrap(), "-o", out.to_str().unwrap()]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{what}: {err}");
        assert!(err.contains(want) && err.contains(src.to_str().unwrap()), "{what}: got {err}");
        assert_eq!(err.lines().filter(|l| l.starts_with("error:")).count(), 2, "{what}: {err}");
        assert!(entries(&out).is_empty(), "{what}: left {:?}", entries(&out));
    }
}

#[test]
fn unreadable_files_are_named_and_a_folder_with_one_bad_file_exits_3() {
    let tmp = tempfile::tempdir().expect("tmp");
    let inputs = tmp.path().join("in");
    std::fs::create_dir_all(&inputs).expect("mkdir");
    libero_fixture(1, 10, 8).write(&inputs.join("good_demo.hdf5"));
    // a truncated copy, a file of garbage and a Git LFS pointer
    libero_fixture(2, 10, 8).write(&inputs.join("full_demo.hdf5"));
    let bytes = std::fs::read(inputs.join("full_demo.hdf5")).expect("read");
    std::fs::write(inputs.join("truncated_demo.hdf5"), &bytes[..bytes.len() / 2]).expect("write");
    std::fs::remove_file(inputs.join("full_demo.hdf5")).expect("rm");
    std::fs::write(inputs.join("garbage_demo.hdf5"), b"not an hdf5 file at all").expect("write");
    std::fs::write(
        inputs.join("lfs_demo.hdf5"),
        "version https://git-lfs.github.com/spec/v1\noid sha256:abc\nsize 123\n",
    )
    .expect("write");
    let out = tmp.path().join("out");
    let o = run(&["convert", inputs.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert_eq!(entries(&out), vec!["good_demo.mcap"]);
    assert!(err.contains("lfs_demo.hdf5: is a Git LFS pointer"), "{err}");
    assert!(err.contains("garbage_demo.hdf5: not a readable HDF5 file"), "{err}");
    assert!(err.contains("truncated_demo.hdf5"), "{err}");
    assert!(err.contains("skipped 3 bad file(s)"), "{err}");
}

#[test]
fn bad_arguments_exit_2() {
    let tmp = tempfile::tempdir().expect("tmp");
    let out = tmp.path().join("o");
    let o = run(&["convert", "/no/such/file.hdf5", "-o", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/no/such/file.hdf5: no such file or folder"));
    let o = run(&["convert", "x.hdf5"]);
    assert_eq!(o.status.code(), Some(2));
    let o = run(&["convert", "x.hdf5", "-o", "y", "--chunk-size", "lots"]);
    assert_eq!(o.status.code(), Some(2));
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).expect("mkdir");
    let o = run(&["convert", empty.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn validate_rejects_a_damaged_file() {
    let tmp = tempfile::tempdir().expect("tmp");
    let src = fixture_file(tmp.path(), &libero_fixture(2, 10, 8));
    let out = tmp.path().join("p");
    assert!(run(&["convert", src.to_str().unwrap(), "-o", out.to_str().unwrap(), "--compression", "none"])
        .status
        .success());
    let mcap = out.join(format!("{}_demo.mcap", task_name()));
    // flip bytes inside the first chunk's data: the chunk CRC no longer matches
    let mut bytes = std::fs::read(&mcap).expect("read");
    let f = PreparedFile::open(&mcap).expect("open");
    let c = &f.summary().chunk_indexes[0];
    let at = (c.chunk_start_offset + c.chunk_length / 2) as usize;
    drop(f);
    bytes[at] ^= 0xff;
    let bad = tmp.path().join("bad.mcap");
    std::fs::write(&bad, &bytes).expect("write");
    let o = run(&["validate", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    assert!(stdout(&o).starts_with("invalid"), "{}", stdout(&o));
    let trunc = tmp.path().join("trunc.mcap");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).expect("write");
    let o = run(&["validate", trunc.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
}
