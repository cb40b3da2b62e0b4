//! Fixtures for the integration tests: tiny LIBERO-layout HDF5 files written here, with
//! every key and attribute LIBERO's `create_dataset.py` writes.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::str::FromStr;

use dmpel::format::dtype::{Array, DType};
use hdf5::types::VarLenUnicode;

pub enum A {
    Str(String),
    I64(i64),
    F64s(Vec<f64>),
}

pub struct Demo {
    pub name: String,
    pub arrays: Vec<(String, Array)>,
    pub attrs: Vec<(String, A)>,
}

pub struct Fixture {
    pub data_attrs: Vec<(String, A)>,
    pub demos: Vec<Demo>,
}

/// Deterministic pseudo-random numbers (splitmix64).
pub struct Rng(u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    pub fn f64(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

pub fn f64_array(shape: Vec<usize>, rng: &mut Rng) -> Array {
    let n: usize = shape.iter().product();
    let data = (0..n).flat_map(|_| rng.f64().to_le_bytes()).collect();
    Array::new(DType::Float64, shape, data)
}

pub fn image(steps: usize, h: usize, w: usize, seed: u64) -> Array {
    let mut data = Vec::with_capacity(steps * h * w * 3);
    for t in 0..steps {
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    data.push(((x * 3 + y * 5 + t * 7 + c * 11) as u64 ^ seed) as u8);
                }
            }
        }
    }
    Array::new(DType::Uint8, vec![steps, h, w, 3], data)
}

pub fn task_name() -> &'static str {
    "pick_up_the_ketchup_and_place_it_in_the_basket"
}

pub fn libero_fixture(demos: usize, steps: usize, img: usize) -> Fixture {
    let mut rng = Rng(7);
    let instruction = "pick up the ketchup and place it in the basket";
    let data_attrs = vec![
        ("env_name".into(), A::Str("libero_tabletop_manipulation".into())),
        (
            "problem_info".into(),
            A::Str(format!(r#"{{"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite", "language_instruction": "{instruction}"}}"#)),
        ),
        ("macros_image_convention".into(), A::Str("opengl".into())),
        ("bddl_file_name".into(), A::Str(format!("libero/bddl_files/libero_object/{}.bddl", task_name()))),
        ("bddl_file_content".into(), A::Str("(define (problem LIBERO_Tabletop_Manipulation)\n  (:goal (And (In ketchup_1 basket_1_contain_region)))\n)\n".into())),
        ("env_args".into(), A::Str(r#"{"type": 1, "env_name": "Libero_Tabletop_Manipulation", "env_kwargs": {"control_freq": 20, "camera_heights": 128}}"#.into())),
        ("num_demos".into(), A::I64(demos as i64)),
        ("total".into(), A::I64((demos * steps) as i64)),
    ];
    let demos = (0..demos)
        .map(|d| {
            let n = steps + d; // episodes of different lengths
            let mut rewards = vec![0u8; n];
            rewards[n - 1] = 1;
            let arrays = vec![
                ("actions".to_string(), f64_array(vec![n, 7], &mut rng)),
                ("states".to_string(), f64_array(vec![n, 47], &mut rng)),
                ("robot_states".to_string(), f64_array(vec![n, 9], &mut rng)),
                ("rewards".to_string(), Array::new(DType::Uint8, vec![n], rewards.clone())),
                ("dones".to_string(), Array::new(DType::Uint8, vec![n], rewards)),
                ("obs/agentview_rgb".to_string(), image(n, img, img, d as u64)),
                ("obs/eye_in_hand_rgb".to_string(), image(n, img, img, 100 + d as u64)),
                ("obs/gripper_states".to_string(), f64_array(vec![n, 2], &mut rng)),
                ("obs/joint_states".to_string(), f64_array(vec![n, 7], &mut rng)),
                ("obs/ee_states".to_string(), f64_array(vec![n, 6], &mut rng)),
                ("obs/ee_pos".to_string(), f64_array(vec![n, 3], &mut rng)),
                ("obs/ee_ori".to_string(), f64_array(vec![n, 3], &mut rng)),
            ];
            let init: Vec<f64> = (0..47).map(|_| rng.f64()).collect();
            Demo {
                name: format!("demo_{d}"),
                arrays,
                attrs: vec![
                    ("num_samples".into(), A::I64(n as i64)),
                    ("model_file".into(), A::Str(format!("<mujoco model=\"demo_{d}\"><worldbody/></mujoco>"))),
                    ("init_state".into(), A::F64s(init)),
                ],
            }
        })
        .collect();
    Fixture { data_attrs, demos }
}

fn write_attr(loc: &hdf5::Location, name: &str, a: &A) {
    match a {
        A::Str(s) => {
            let v = VarLenUnicode::from_str(s).expect("no NUL");
            loc.new_attr::<VarLenUnicode>().shape(()).create(name).expect("attr").write_scalar(&v).expect("write");
        }
        A::I64(v) => loc.new_attr::<i64>().shape(()).create(name).expect("attr").write_scalar(v).expect("write"),
        A::F64s(v) => {
            loc.new_attr::<f64>().shape(v.len()).create(name).expect("attr").write_raw(v.as_slice()).expect("write")
        }
    }
}

pub fn write_array(g: &hdf5::Group, name: &str, a: &Array) {
    match a.dtype {
        DType::Uint8 => {
            let ds = g.new_dataset::<u8>().shape(a.shape.clone()).create(name).expect("dataset");
            ds.write_raw(a.data.as_slice()).expect("write");
        }
        DType::Float64 => {
            let v: Vec<f64> = bytemuck::pod_collect_to_vec(&a.data);
            let ds = g.new_dataset::<f64>().shape(a.shape.clone()).create(name).expect("dataset");
            ds.write_raw(v.as_slice()).expect("write");
        }
        DType::Int64 => {
            let v: Vec<i64> = bytemuck::pod_collect_to_vec(&a.data);
            let ds = g.new_dataset::<i64>().shape(a.shape.clone()).create(name).expect("dataset");
            ds.write_raw(v.as_slice()).expect("write");
        }
        other => panic!("fixture dtype {other} not needed"),
    }
}

impl Fixture {
    pub fn write(&self, path: &Path) {
        no_file_locking();
        let f = hdf5::File::create(path).expect("create fixture");
        let data = f.create_group("data").expect("data");
        for (k, v) in &self.data_attrs {
            write_attr(&data, k, v);
        }
        for d in &self.demos {
            let g = data.create_group(&d.name).expect("demo");
            for (k, a) in &d.arrays {
                let (parent, leaf) = match k.rsplit_once('/') {
                    Some((p, l)) => (Some(p), l),
                    None => (None, k.as_str()),
                };
                let at = match parent {
                    Some(p) if g.link_exists(p) => g.group(p).expect("group"),
                    Some(p) => g.create_group(p).expect("group"),
                    None => g.clone(),
                };
                write_array(&at, leaf, a);
            }
            for (k, v) in &d.attrs {
                write_attr(&g, k, v);
            }
        }
    }

    pub fn demo_mut(&mut self, i: usize) -> &mut Demo {
        &mut self.demos[i]
    }
}

impl Demo {
    pub fn array_mut(&mut self, key: &str) -> &mut Array {
        &mut self.arrays.iter_mut().find(|(k, _)| k == key).expect("key").1
    }
    pub fn remove(&mut self, key: &str) {
        self.arrays.retain(|(k, _)| k != key);
    }
}

pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_dmpel-data"))
}

/// Tests run in parallel threads that spawn processes: a child inherits whatever HDF5
/// file another thread has open at that moment, and HDF5's flock on it. File locking
/// guards nothing here (every file is private to one test), so it is off.
pub fn no_file_locking() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| std::env::set_var("HDF5_USE_FILE_LOCKING", "FALSE"));
}

pub fn run(args: &[&str]) -> Output {
    no_file_locking();
    Command::new(bin()).args(args).env("HDF5_USE_FILE_LOCKING", "FALSE").output().expect("run dmpel-data")
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Every entry of a folder, hidden ones included.
pub fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = match std::fs::read_dir(dir) {
        Ok(rd) => rd.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).collect(),
        Err(_) => Vec::new(),
    };
    v.sort();
    v
}
