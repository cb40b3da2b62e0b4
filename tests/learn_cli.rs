//! `dmpel-learn` end to end on generated LIBERO-layout data: convert → pretrain (cpu
//! preset, encoders from scratch) → cache-embeddings → lifelong with every method.
//! Checks what METHOD.md promises: frozen weights and older experts bit-identical after a
//! task, new A's orthogonal to older ones, the replay loss pulling the router back,
//! `--resume` ending where an uninterrupted run ends, baselines training only what they
//! should.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use candle_core::{Device, Tensor};
use common::{libero_fixture, A};
use dmpel::format::dtype::{Array, DType};
use dmpel::learn::checkpoint::load_lifelong;
use dmpel::learn::policy::{PolicyConfig, RouterWindow};
use dmpel::learn::replay::ReplayBuffer;

const TASKS: [&str; 3] = [
    "pick up the ketchup and place it in the basket",
    "pick up the milk and place it in the basket",
    "put the bowl on the plate",
];

fn learn_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_dmpel-learn"))
}

fn learn(args: &[&str]) -> std::process::Output {
    Command::new(learn_bin()).args(args).env("HDF5_USE_FILE_LOCKING", "FALSE").output().expect("run dmpel-learn")
}

fn ok(o: &std::process::Output, what: &str) {
    assert!(o.status.success(), "{what} failed: {}\n{}", common::stderr(o), common::stdout(o));
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// Three tasks (distinct instructions, actions and images), converted, a pretrained
/// policy, and caches: built once for every test of this file.
struct Setup {
    root: PathBuf,
    manifest: PathBuf,
    pretrained: PathBuf,
    /// The same pretraining with `--readout grid:2`, the agentview camera read by its
    /// class token alone (`--class-token-camera`) and a gripper logit (`--gripper-head
    /// logit`), and a manifest of its caches.
    grid_pretrained: PathBuf,
    grid_manifest: PathBuf,
}

fn setup() -> &'static Setup {
    static SETUP: OnceLock<Setup> = OnceLock::new();
    SETUP.get_or_init(|| {
        let root = tempfile::tempdir().expect("tempdir").keep();
        let demos = root.join("demos");
        let prepared = root.join("prepared");
        std::fs::create_dir_all(&demos).expect("mkdir");
        let mut tasks = Vec::new();
        for (k, instruction) in TASKS.iter().enumerate() {
            let mut f = libero_fixture(3, 16, 32);
            for (name, a) in &mut f.data_attrs {
                if name == "problem_info" {
                    *a = A::Str(format!(
                        r#"{{"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite", "language_instruction": "{instruction}"}}"#
                    ));
                }
            }
            for d in &mut f.demos {
                for (name, arr) in &mut d.arrays {
                    if name == "actions" {
                        // task-specific actions in (-1, 1): a constant per task plus small noise
                        let v: Vec<f64> = bytemuck::pod_collect_to_vec(&arr.data);
                        let v: Vec<f64> = v.iter().map(|x| (0.6 * (k as f64 - 1.0) + 0.1 * x).tanh()).collect();
                        *arr = Array::new(DType::Float64, arr.shape.clone(), bytemuck::cast_slice(&v).to_vec());
                    }
                    if name.ends_with("_rgb") {
                        arr.data.iter_mut().for_each(|b| *b = b.wrapping_add(60 * k as u8));
                    }
                }
            }
            let stem = format!("task_{k}_demo");
            f.write(&demos.join(format!("{stem}.hdf5")));
            tasks.push(serde_json::json!({"task_id": k, "name": format!("task_{k}"),
                "prepared": format!("prepared/{stem}.mcap"), "cache": format!("caches/{stem}.clip.mcap")}));
        }
        let o = common::run(&["convert", s(&demos), "-o", s(&prepared)]);
        ok(&o, "convert");
        let manifest = root.join("suite.json");
        let m = serde_json::json!({"format": "dmpel.suite", "suite": "libero_object", "tasks": tasks});
        std::fs::write(&manifest, serde_json::to_string_pretty(&m).expect("json")).expect("write manifest");
        let pretrained = root.join("pretrained");
        let o = learn(&["pretrain", "--manifest", s(&manifest), "--epochs", "1", "--lr", "1e-3", "-o", s(&pretrained)]);
        ok(&o, "pretrain");
        let caches = root.join("caches");
        let o = common::run(&["cache-embeddings", "--weights", s(&pretrained), "--cache-dir", s(&caches), s(&prepared)]);
        ok(&o, "cache-embeddings");
        let grid_pretrained = root.join("pretrained-grid");
        let o = learn(&[
            "pretrain",
            "--manifest",
            s(&manifest),
            "--epochs",
            "1",
            "--lr",
            "1e-3",
            "--readout",
            "grid:2",
            "--class-token-camera",
            "obs/agentview_rgb",
            "--gripper-head",
            "logit",
            "-o",
            s(&grid_pretrained),
        ]);
        ok(&o, "pretrain --readout grid:2 --class-token-camera --gripper-head logit");
        let grid_caches = root.join("grid-caches");
        let o = common::run(&[
            "cache-embeddings",
            "--weights",
            s(&grid_pretrained),
            "--cache-dir",
            s(&grid_caches),
            s(&prepared),
        ]);
        ok(&o, "cache-embeddings (grid readout)");
        let grid_manifest = root.join("grid-suite.json");
        let text = serde_json::to_string_pretty(&m).expect("json").replace("caches/", "grid-caches/");
        std::fs::write(&grid_manifest, text).expect("write manifest");
        Setup { root, manifest, pretrained, grid_pretrained, grid_manifest }
    })
}

fn lifelong(method: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    lifelong_on(&setup().manifest, method, out, extra)
}

/// `lifelong` on the tasks of `manifest`.
fn lifelong_on(manifest: &Path, method: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    lifelong_from(&setup().pretrained, manifest, method, out, extra)
}

/// `lifelong` from the pretrained policy `pretrained` on the tasks of `manifest`.
fn lifelong_from(pretrained: &Path, manifest: &Path, method: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "lifelong",
        "--method",
        method,
        "--manifest",
        s(manifest),
        "--pretrained",
        s(pretrained),
        "--epochs",
        "2",
        "--lr",
        "3e-3",
        "--batch",
        "16",
        "-o",
        s(out),
    ];
    args.extend_from_slice(extra);
    learn(&args)
}

/// Episode 0 of a prepared file as the policy runtime takes it: both cameras' frames and
/// the joint and gripper states, stepped one control step at a time.
struct Frames {
    arrays: Vec<Array>,
    joint: Vec<f32>,
    gripper: Vec<f32>,
    h: usize,
    w: usize,
}

impl Frames {
    fn episode0(prepared: &Path) -> Frames {
        let file = dmpel::format::reader::PreparedFile::open(prepared).expect("prepared");
        let keys = ["obs/agentview_rgb", "obs/eye_in_hand_rgb", "obs/joint_states", "obs/gripper_states"];
        let arrays = file.read_episode(0, &keys).expect("episode 0");
        let (h, w) = (arrays[0].shape[1], arrays[0].shape[2]);
        let (joint, gripper) = (arrays[2].to_f32(), arrays[3].to_f32());
        Frames { arrays, joint, gripper, h, w }
    }

    /// Step `s` of the episode through `rt`.
    fn act(&self, rt: &mut dmpel::learn::runtime::PolicyRuntime, s: usize) -> [f32; 7] {
        let px = self.h * self.w * 3;
        let img = |c: usize| &self.arrays[c].data[s * px..(s + 1) * px];
        let (joint, gripper) = (&self.joint[s * 7..(s + 1) * 7], &self.gripper[s * 2..(s + 1) * 2]);
        rt.act(img(0), img(1), self.h, self.w, joint, gripper).expect("act")
    }
}

/// `--resume` ends where the uninterrupted run `full` ended: a run of `method` stopped
/// after its first task and resumed holds the same `task-02` weights, and the same bytes
/// in each per-task file `files(k)` (k = 0..3) of the run folder.
fn assert_resume_matches(
    root: &Path,
    method: &str,
    extra: &[&str],
    full: &Path,
    full_last: &HashMap<String, Tensor>,
    files: &dyn Fn(usize) -> String,
) {
    let part = root.join(format!("run-{method}-part"));
    let first: Vec<&str> = extra.iter().copied().chain(["--stop-after", "1"]).collect();
    let resume: Vec<&str> = extra.iter().copied().chain(["--resume"]).collect();
    ok(&lifelong(method, &part, &first), &format!("{method} first task"));
    ok(&lifelong(method, &part, &resume), &format!("{method} resume"));
    let b = tensors(&part.join("task-02"), "policy.safetensors");
    assert_eq!(full_last.len(), b.len());
    for (name, t) in full_last {
        assert!(same(t, &b[name]), "{method}: {name} differs after resume");
    }
    for k in 0..3 {
        let f = files(k);
        assert_eq!(std::fs::read(full.join(&f)).expect("file"), std::fs::read(part.join(&f)).expect("file"), "{f}");
    }
}

fn tensors(dir: &Path, file: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir.join(file), &Device::Cpu).expect("read safetensors")
}

fn same(a: &Tensor, b: &Tensor) -> bool {
    let a: Vec<f32> = a.flatten_all().and_then(|t| t.to_vec1()).expect("values");
    let b: Vec<f32> = b.flatten_all().and_then(|t| t.to_vec1()).expect("values");
    a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits())
}

fn flat(t: &Tensor) -> Vec<f64> {
    t.flatten_all().and_then(|t| t.to_dtype(candle_core::DType::F64)).and_then(|t| t.to_vec1()).expect("values")
}

#[test]
fn dmpel_freezes_base_and_old_experts_and_adds_orthogonal_ones() {
    let st = setup();
    let run = st.root.join("run-dmpel");
    let o = lifelong("dmpel", &run, &["--replay-ratio", "0.5"]);
    ok(&o, "lifelong dmpel");
    assert_eq!(common::stdout(&o).trim().lines().last(), Some(s(&run.join("results.json"))));
    let pre = tensors(&st.pretrained, "model.safetensors");
    let t0 = tensors(&run.join("task-00"), "policy.safetensors");
    let t2 = tensors(&run.join("task-02"), "policy.safetensors");
    // every base weight of the policy is the pretrained one, bit for bit
    let mut base = 0;
    for (name, t) in &t2 {
        if name.contains(".experts.") || name.starts_with("router.") {
            continue;
        }
        assert!(same(t, &pre[name]), "{name} changed");
        base += 1;
    }
    assert!(base > 20, "only {base} base tensors");
    // expert 0 after task 2 is expert 0 after task 0, bit for bit
    let mut layers = 0;
    for name in t0.keys().filter(|n| n.contains(".experts.0.")) {
        assert!(same(&t0[name], &t2[name]), "{name} changed after its task");
        layers += usize::from(name.ends_with(".a"));
    }
    // a new expert's A (at creation) is orthogonal to every existing one, unit norm
    let (_, mut loaded) = load_lifelong(&run.join("task-02"), &Device::Cpu).expect("load");
    loaded.policy.add_experts(99).expect("add experts");
    let dot = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(a, b)| a * b).sum::<f64>();
    for (_, l) in loaded.policy.lora_layers_mut() {
        let new = flat(l.library.newest().expect("newest").a.as_tensor());
        assert!((dot(&new, &new) - 1.0).abs() < 1e-4, "A_3 not unit norm");
        for old in l.library.frozen() {
            assert!(dot(&flat(&old.a), &new).abs() < 1e-5, "A_3 not orthogonal to an older A");
        }
        assert_eq!(l.library.frozen().len(), 3);
    }
    assert!(layers >= 10, "{layers} adapted layers");
    // the replay buffers and results
    let b0 = ReplayBuffer::read(run.join("task-00").join("replay.mcap")).expect("replay");
    assert!(!b0.is_empty());
    let res: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("results.json")).expect("results")).expect("json");
    assert_eq!(res["method"], "dmpel");
    assert_eq!(res["experts"][2][0], 3);
    assert_eq!(res["selection"]["source"], "heldout-nll");
    assert_eq!(std::fs::read_to_string(run.join("last")).expect("last").trim(), "task-02");
    // an existing run is never overwritten unless asked
    let again = lifelong("dmpel", &run, &[]);
    assert!(!again.status.success());
    assert!(common::stderr(&again).contains("already exists"), "{}", common::stderr(&again));
}

/// ½‖R(r) − c‖² of the final router on task 0's stored samples.
fn drift(run: &Path) -> f64 {
    let (meta, loaded) = load_lifelong(&run.join("task-02"), &Device::Cpu).expect("load");
    let b0 = ReplayBuffer::read(run.join("task-00").join("replay.mcap")).expect("replay");
    let (r, c) = b0.tensors(meta.experts, &Device::Cpu).expect("tensors");
    let router = loaded.router.expect("router");
    let pred = router.forward(&r, None).expect("router");
    let d = (pred - c).and_then(|d| d.sqr()).and_then(|d| d.sum(1)).and_then(|d| d.mean_all()).expect("drift");
    0.5 * d.to_scalar::<f32>().expect("scalar") as f64
}

#[test]
fn coefficient_replay_keeps_the_router_on_old_tasks() {
    let st = setup();
    let with = st.root.join("run-replay");
    let without = st.root.join("run-noreplay");
    ok(&lifelong("dmpel", &with, &["--replay-ratio", "1", "--replay-epochs", "10"]), "with replay");
    ok(&lifelong("dmpel", &without, &["--replay-ratio", "1", "--replay-epochs", "0"]), "without replay");
    let (dw, dn) = (drift(&with), drift(&without));
    assert!(dw < 0.5 * dn, "replay should pull the router back: drift {dw} with replay, {dn} without");
}

/// `--router-centre first-task`: the router subtracts the mean of task 0's router inputs
/// (every window is in task 0's replay buffer at ratio 1, f16-rounded there), keeps that
/// centre when it grows, and the saved router reproduces the coefficients stored for replay.
#[test]
fn a_centred_router_keeps_the_first_tasks_mean_input() {
    let run = setup().root.join("run-centre");
    ok(&lifelong("dmpel", &run, &["--replay-ratio", "1", "--router-centre", "first-task"]), "centred");
    let (m0, l0) = load_lifelong(&run.join("task-00"), &Device::Cpu).expect("load task 0");
    let centre = m0.router.as_ref().expect("router").centre.clone();
    assert_eq!(centre.len(), m0.policy.router_input());
    let b0 = ReplayBuffer::read(run.join("task-00").join("replay.mcap")).expect("replay");
    let (r, c) = b0.tensors(m0.experts, &Device::Cpu).expect("tensors");
    let mean: Vec<f32> = r.mean(0).and_then(|m| m.to_vec1()).expect("mean");
    let off = centre.iter().map(|v| v.abs()).sum::<f32>() / centre.len() as f32;
    assert!(off > 0.1, "task 0's inputs sit off the pretraining centre here (mean |centre| {off})");
    assert!(max_diff(&centre, &mean) < 2e-2, "centre vs the mean stored input: {}", max_diff(&centre, &mean));
    let mut router = l0.router.expect("router");
    let gap = |router: &dmpel::learn::router::Router| -> f32 {
        let pred = router.forward(&r, None).expect("router");
        let d = (pred - &c).and_then(|d| d.abs()).and_then(|d| d.mean_all()).and_then(|d| d.to_scalar());
        d.expect("gap")
    };
    // within f16 storage and what replay at this test's rate moves (the drift guard's 0.05)
    let centred = gap(&router);
    assert!(centred < 0.05, "the saved router reproduces its stored coefficients: mean gap {centred}");
    router.set_centre(Vec::new()).expect("no centre");
    let uncentred = gap(&router);
    assert!(uncentred > 4.0 * centred.max(0.01), "without its centre it would not: {uncentred} against {centred}");
    let (m2, _) = load_lifelong(&run.join("task-02"), &Device::Cpu).expect("load task 2");
    assert_eq!(m2.router.expect("router").centre, centre, "the grown router keeps the first task's centre");
}

#[test]
fn resume_ends_where_an_uninterrupted_run_ends() {
    let st = setup();
    let full = st.root.join("run-full");
    let part = st.root.join("run-part");
    ok(&lifelong("dmpel", &full, &[]), "full");
    ok(&lifelong("dmpel", &part, &["--stop-after", "1"]), "first task");
    assert!(!part.join("task-01").exists());
    ok(&lifelong("dmpel", &part, &["--resume"]), "resume");
    let a = tensors(&full.join("task-02"), "policy.safetensors");
    let b = tensors(&part.join("task-02"), "policy.safetensors");
    assert_eq!(a.len(), b.len());
    for (name, t) in &a {
        assert!(same(t, &b[name]), "{name} differs after resume");
    }
    // a resume with other settings is refused
    let o = lifelong("dmpel", &part, &["--resume", "--top-k", "2"]);
    assert!(!o.status.success());
    assert!(common::stderr(&o).contains("other settings"), "{}", common::stderr(&o));
}

#[test]
fn baselines_train_only_what_they_should() {
    let st = setup();
    let pre = tensors(&st.pretrained, "model.safetensors");
    for method in ["seqft-full", "seqft-frozen", "seqft-lora", "er", "ewc", "tail", "multitask"] {
        let run = st.root.join(format!("run-{method}"));
        let o = lifelong(method, &run, &[]);
        ok(&o, method);
        // multitask writes one checkpoint, under the last task's folder
        let t = tensors(&run.join("task-02"), "policy.safetensors");
        let changed = |prefix: &str| {
            t.iter().filter(|(n, _)| n.starts_with(prefix) && !n.contains(".experts.")).any(|(n, v)| !same(v, &pre[n]))
        };
        let experts = t.keys().filter(|n| n.contains(".experts.") && n.ends_with(".a")).count();
        match method {
            "seqft-full" | "er" | "ewc" | "multitask" => {
                assert!(changed("vision.") && changed("head.") && changed("temporal."), "{method}: base not trained");
                assert_eq!(experts, 0, "{method} has experts");
            }
            "seqft-frozen" => {
                assert!(!changed("vision.") && !changed("text."), "{method}: frozen features changed");
                assert!(changed("head.") && changed("state."), "{method}: head/state not trained");
            }
            "seqft-lora" | "tail" => {
                assert!(!changed("vision.") && !changed("head.") && !changed("temporal."), "{method}: base changed");
                let per_layer = t.keys().filter(|n| n.starts_with("head.l1.experts.") && n.ends_with(".a")).count();
                assert_eq!(per_layer, if method == "tail" { 3 } else { 1 }, "{method}: experts per layer");
            }
            _ => unreachable!(),
        }
        if method == "ewc" {
            assert!(run.join("task-02").join("ewc.safetensors").is_file());
        }
    }
}

/// Determinism: two processes of multitask (every base weight of the policy trains, from
/// the var map) with a clip that fires on every step end bit-identical. The gradient
/// norm sums over the vars in name order; in the var map's hash order the sum's last bits
/// (and so the clipped steps' weights) changed from one process to the next.
#[test]
fn multitask_is_bit_identical_across_processes_when_clipping_fires() {
    let st = setup();
    let runs: Vec<PathBuf> = (0..2).map(|i| st.root.join(format!("run-multitask-clip-{i}"))).collect();
    for run in &runs {
        ok(&lifelong("multitask", run, &["--grad-clip", "1e-3"]), "multitask --grad-clip 1e-3");
    }
    let state = |run: &Path| read_json(&run.join("task-02").join("state.json"));
    let clipped =
        state(&runs[0])["grad_norms"].as_array().map(|e| e.iter().map(|g| g["clipped"].as_u64()).collect::<Vec<_>>());
    assert!(
        clipped.as_ref().is_some_and(|c| !c.is_empty() && c.iter().all(|n| n.is_some_and(|n| n > 0))),
        "the clip must fire: {clipped:?}"
    );
    let bytes = |run: &Path| std::fs::read(run.join("task-02").join("policy.safetensors")).expect("checkpoint");
    assert!(bytes(&runs[0]) == bytes(&runs[1]), "multitask weights differ between two processes with the same seed");
    assert_eq!(state(&runs[0])["grad_norms"], state(&runs[1])["grad_norms"]);
}

/// PackNet: every task trains only still-free weights and owns a quarter of them after
/// pruning; biases and norms train with the first task and are fixed after it; task i sees, in any later checkpoint, the
/// weights it had after its own task, bit for bit (also through the runtime, by slot);
/// the masks are counted in storage; `--resume` ends where an uninterrupted run ends.
#[test]
fn packnet_packs_tasks_into_disjoint_weights() {
    use dmpel::learn::packnet::{masked_vars, PackNet, SlotWeights};
    use dmpel::learn::runtime::{PolicyRuntime, RuntimeOptions};
    let st = setup();
    let pre = tensors(&st.pretrained, "model.safetensors");
    let run = st.root.join("run-packnet");
    let args = ["--packnet-retrain-epochs", "1"];
    ok(&lifelong("packnet", &run, &args), "packnet");
    let ck: Vec<HashMap<String, Tensor>> =
        (0..3).map(|k| tensors(&run.join(format!("task-{k:02}")), "policy.safetensors")).collect();
    assert!(!ck[2].keys().any(|n| n.contains(".experts.") || n.starts_with("router.")));
    // the shared parameters (rank 1): trained by task 0 only
    let shared: Vec<&String> = ck[0].iter().filter(|(_, t)| t.rank() < 2).map(|(n, _)| n).collect();
    assert!(shared.iter().any(|n| !same(&ck[0][*n], &pre[*n])), "task 0 trained no bias or norm");
    for n in &shared {
        assert!(same(&ck[1][*n], &ck[0][*n]) && same(&ck[2][*n], &ck[0][*n]), "{n} (rank 1) changed after task 0");
    }
    let shared_elems: usize = shared.iter().map(|n| ck[0][*n].elem_count()).sum();
    let (meta, loaded) = load_lifelong(&run.join("task-02"), &Device::Cpu).expect("load");
    let masks: Vec<PathBuf> = (0..3).map(|k| run.join("packnet").join(format!("mask-{k:02}.bin"))).collect();
    let canon: Vec<PathBuf> = masks.iter().map(|m| std::fs::canonicalize(m).expect("mask file")).collect();
    assert_eq!(meta.packnet_masks, canon);
    let named = masked_vars(&loaded.varmap).expect("masked");
    assert!(named.len() > 10 && named.iter().all(|(n, _)| ck[2][n].rank() >= 2), "{} masked tensors", named.len());
    let pack = PackNet::read(&meta.packnet_masks, &named).expect("masks");
    let n = pack.elements();
    let owned: Vec<usize> = (0..3).map(|k| pack.owned(k)).collect();
    // a quarter of what was free, per tensor (rounded per tensor)
    let mut free = n;
    for &o in &owned {
        assert!((o as f64 - 0.25 * free as f64).abs() <= named.len() as f64, "owned {o} of {free} free");
        free -= o;
    }
    assert_eq!(pack.free(), free);
    // trainable: the free elements at each task's start
    let res = read_json(&run.join("results.json"));
    let trainable: Vec<usize> = res["params"]["trainable"]
        .as_array()
        .expect("trainable")
        .iter()
        .map(|v| v.as_u64().expect("n") as usize)
        .collect();
    assert_eq!(trainable, [n + shared_elems, n - owned[0], n - owned[0] - owned[1]]);
    // storage: one bit-packed file per task
    let bytes = std::fs::metadata(&masks[0]).expect("mask").len() as usize;
    assert!(bytes < n / 8 + 4096, "{bytes} bytes for {n} elements");
    let storage: Vec<usize> =
        res["storage_bytes"].as_array().expect("storage").iter().map(|v| v.as_u64().expect("n") as usize).collect();
    assert_eq!(storage, [bytes, 2 * bytes, 3 * bytes]);
    // the base was trained: task 0's checkpoint differs from the pretrained weights
    assert!(named.iter().any(|(name, _)| !same(&ck[0][name], &pre[name])), "nothing trained");
    // slot k of the last checkpoint is checkpoint k, bit for bit
    let w = SlotWeights::new(pack, &named, 2).expect("slots");
    for (k, c) in ck.iter().enumerate() {
        w.select(k).expect("select");
        for (name, v) in &named {
            assert!(same(v.as_tensor(), &c[name]), "slot {k}: {name} differs from task {k}'s checkpoint");
        }
    }
    // the runtime selects by the slot at reset: task-02 at slot 0 acts as task-00 does
    let manifest = dmpel::learn::data::Manifest::load(&st.manifest).expect("manifest");
    let frames = Frames::episode0(&manifest.tasks[0].prepared);
    let actions = |ckpt: &str, slot: usize| -> Vec<[f32; 7]> {
        let mut rt = PolicyRuntime::load(&run.join(ckpt), RuntimeOptions::default()).expect("runtime");
        rt.reset(TASKS[0], slot).expect("reset");
        (0..4).map(|s| frames.act(&mut rt, s)).collect()
    };
    let bits = |a: &[[f32; 7]]| a.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&actions("task-02", 0)), bits(&actions("task-00", 0)), "slot 0 of task-02 is not task-00");
    assert_ne!(bits(&actions("task-02", 2)), bits(&actions("task-02", 0)), "the slot changes nothing");
    let mut rt = PolicyRuntime::load(&run.join("task-01"), RuntimeOptions::default()).expect("runtime");
    assert!(rt.reset(TASKS[0], 2).is_err(), "task-01 has no slot 2");
    // --resume ends where the uninterrupted run ended, masks included
    let retrain = ["--packnet-retrain-epochs", "1"];
    assert_resume_matches(&st.root, "packnet", &retrain, &run, &ck[2], &|k| format!("packnet/mask-{k:02}.bin"));
}

#[test]
fn tap_path_reproduces_cached_embeddings_and_trains_experts_in_clip_blocks() {
    let st = setup();
    let caches = st.root.join("caches-tap");
    let o = common::run(&[
        "cache-embeddings",
        "--weights",
        s(&st.pretrained),
        "--tap-block",
        "1",
        "--dtype",
        "f32",
        "--cache-dir",
        s(&caches),
        s(&st.root.join("prepared")),
    ]);
    ok(&o, "cache-embeddings --tap-block 1");
    // with no experts, blocks 1.. on the tapped tokens give the cached pooled embedding
    let (_, loaded) = dmpel::learn::checkpoint::load_pretrained(&st.pretrained, &Device::Cpu, Some(1)).expect("load");
    let tap = loaded.policy.tap.as_ref().expect("tap blocks");
    let cache = dmpel::embed::cache::CacheFile::open(caches.join("task_0_demo.clip.mcap")).expect("cache");
    let (ts, tv) = cache.read(0, "/tap/obs/agentview_rgb").expect("tap channel");
    let (es, ev) = cache.read(0, "/embed/obs/agentview_rgb").expect("embed channel");
    let tokens = Tensor::from_vec(tv, (ts[0], ts[1], ts[2]), &Device::Cpu).expect("tensor");
    let none = Tensor::zeros((ts[0], 1), candle_core::DType::F32, &Device::Cpu).expect("zeros");
    let pooled: Vec<f32> = tap.forward(&tokens, &none).and_then(|p| Ok(p.flatten_all()?.to_vec1()?)).expect("forward");
    assert_eq!(pooled.len(), es[0] * es[1]);
    let worst = pooled.iter().zip(&ev).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(worst < 1e-4, "tap blocks differ from the cache by {worst}");
    // lifelong on the tap path: experts in the CLIP blocks' q and v, base frozen
    let manifest = st.root.join("suite-tap.json");
    let text = std::fs::read_to_string(&st.manifest).expect("manifest").replace("caches/", "caches-tap/");
    std::fs::write(&manifest, text).expect("write manifest");
    // one epoch on the tap path, lr 3e-3, batch 16; `extra` names the method and the like
    let tap_run = |run: &Path, extra: &[&str]| {
        let mut args = vec!["lifelong", "--manifest", s(&manifest), "--pretrained", s(&st.pretrained)];
        args.extend(["--tap-block", "1", "--epochs", "1", "--lr", "3e-3", "--batch", "16"]);
        args.extend_from_slice(extra);
        args.extend(["-o", s(run)]);
        learn(&args)
    };
    let run = st.root.join("run-tap");
    ok(&tap_run(&run, &[]), "lifelong --tap-block 1");
    let t = tensors(&run.join("task-02"), "policy.safetensors");
    let q = "encoders.clip.vision_model.encoder.layers.1.self_attn.q_proj";
    assert!(t.contains_key(&format!("{q}.experts.2.a")), "no experts on the CLIP block's q");
    let b = t.get(&format!("{q}.experts.0.b")).expect("B of expert 0");
    assert!(flat(b).iter().any(|x| *x != 0.0), "the CLIP block's expert did not train");
    let pre = tensors(&st.pretrained, "model.safetensors");
    assert!(same(&t[&format!("{q}.weight")], &pre[&format!("{q}.weight")]), "the frozen CLIP weight changed");
    // L2M on the tap path: its pool of rank-8 modulators in the CLIP blocks' q and v too
    let run = st.root.join("run-tap-l2m");
    ok(&tap_run(&run, &["--method", "l2m", "--stop-after", "1"]), "lifelong --method l2m --tap-block 1");
    let t = tensors(&run.join("task-00"), "policy.safetensors");
    assert_eq!(t[&format!("{q}.experts.29.a")].dims(), [64, 8], "L2M's pool in the CLIP block's q");
    assert!(
        (0..30).any(|j| flat(&t[&format!("{q}.experts.{j}.b")]).iter().any(|x| *x != 0.0)),
        "no modulator of the CLIP block trained"
    );
    assert!(same(&t[&format!("{q}.weight")], &pre[&format!("{q}.weight")]), "L2M: the frozen CLIP weight changed");
    // the tap run needs tapped caches: the plain ones are refused
    let o = learn(&[
        "lifelong",
        "--manifest",
        s(&st.manifest),
        "--pretrained",
        s(&st.pretrained),
        "--tap-block",
        "1",
        "-o",
        s(&st.root.join("run-tap-bad")),
    ]);
    assert!(!o.status.success());
    assert!(common::stderr(&o).contains("tap_block"), "{}", common::stderr(&o));
}

#[test]
fn pruning_removes_exactly_the_under_activated_experts() {
    let st = setup();
    let read = |p: PathBuf| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
    };
    // the same run without pruning gives the activations pruning will see (pruning
    // happens after the last task's replay, so everything before it is identical)
    let plain = st.root.join("run-prune-ref");
    ok(&lifelong("dmpel", &plain, &["--top-k", "1"]), "reference run");
    // pruning after task 1 (every 2nd task), then task 2 learns on the pruned library
    let mut acc = vec![vec![0f64; 2]; 6]; // sum over tasks 0, 1 of the mean coefficient
    for k in 0..2 {
        let state = read(plain.join(format!("task-{k:02}")).join("state.json"));
        for (g, row) in state["activation"].as_array().expect("activation").iter().enumerate() {
            for (j, v) in row.as_array().expect("row").iter().enumerate() {
                acc[g][j] += v.as_f64().expect("number");
            }
        }
    }
    let mut all: Vec<f64> = acc.iter().flatten().copied().collect();
    all.sort_by(f64::total_cmp);
    let xi = all[all.len() / 2]; // about half the experts go
    let run = st.root.join("run-prune");
    ok(
        &lifelong("dmpel", &run, &["--top-k", "1", "--prune-threshold", &xi.to_string(), "--prune-every", "2"]),
        "prune",
    );
    let events = read(run.join("task-01").join("pruning.json"));
    let mut removed_total = 0;
    let (meta, loaded) = load_lifelong(&run.join("task-02"), &Device::Cpu).expect("load pruned checkpoint");
    let sizes = loaded.policy.experts_per_group();
    for g in 0..6 {
        let mut want: Vec<usize> = (0..2).filter(|&j| acc[g][j] <= xi).collect();
        if want.len() == 2 {
            let best = (0..2).max_by(|&a, &b| acc[g][a].total_cmp(&acc[g][b])).expect("best");
            want.retain(|&j| j != best);
        }
        let got: Vec<usize> = events
            .as_array()
            .expect("events")
            .iter()
            .filter(|e| e["group"] == g)
            .flat_map(|e| e["removed"].as_array().expect("removed").iter().map(|v| v.as_u64().expect("index") as usize))
            .collect();
        assert_eq!(got, want, "group {g}: accumulated {:?}, ξ = {xi}", acc[g]);
        assert_eq!(sizes[g], 3 - want.len(), "group {g} library size");
        removed_total += want.len();
    }
    assert!(removed_total > 0, "nothing pruned at ξ = {xi}");
    let router = loaded.router.expect("router");
    assert_eq!(router.config().group_sizes(), sizes, "router outputs follow the libraries");
    let recorded = if meta.experts_per_group.is_empty() { vec![meta.experts; 6] } else { meta.experts_per_group };
    assert_eq!(recorded, sizes);
    assert!(!run.join("task-02").join("pruning.json").exists(), "task 2 is not a pruning task");
    // task 2's samples were stored with the pruned (then grown) library
    let b2 = ReplayBuffer::read(run.join("task-02").join("replay.mcap")).expect("replay");
    let want: Vec<u16> = sizes.iter().map(|&n| n as u16).collect();
    assert!(b2.samples().iter().all(|s| s.experts == want));
    let res = read(run.join("results.json"));
    assert_eq!(res["experts"][2].as_array().expect("experts").len(), 6);
    assert_eq!(res["experts"][2][0].as_u64().expect("n") as usize, sizes[0]);
    // task 1's routing table is the pruned router's, in the pruned numbering
    let s1 = read(run.join("task-01").join("state.json"));
    let pruned: Vec<usize> = (0..6).map(|g| sizes[g] - 1).collect();
    for (l, per_module) in s1["routing"].as_array().expect("routing").iter().enumerate() {
        let lens: Vec<usize> =
            per_module.as_array().expect("row").iter().map(|r| r.as_array().expect("r").len()).collect();
        assert_eq!(lens, pruned, "task 1's routing of task {l}");
    }
    // and the report reads the run
    let out = st.root.join("report-prune");
    ok(&learn(&["report", "--runs", s(&run), "--out", s(&out)]), "report");
}

#[test]
fn every_output_gets_the_ordinary_mode() {
    use std::os::unix::fs::PermissionsExt;
    let status = std::fs::read_to_string("/proc/self/status").expect("status");
    let umask = status.lines().find_map(|l| l.strip_prefix("Umask:")).expect("umask").trim();
    let umask = u32::from_str_radix(umask, 8).expect("octal");
    let st = setup();
    let run = st.root.join("run-modes");
    ok(&lifelong("dmpel", &run, &[]), "dmpel");
    // Checkpoint folders, weights, replay buffers, results; the pretrained checkpoint,
    // prepared files and caches of the setup.
    fn walk(p: &Path, umask: u32, seen: &mut usize) {
        let mode = std::fs::metadata(p).expect("metadata").permissions().mode() & 0o7777;
        let want = if p.is_dir() { 0o777 & !umask } else { 0o666 & !umask };
        assert_eq!(mode, want, "{}: mode {mode:o}", p.display());
        *seen += 1;
        if p.is_dir() {
            for e in std::fs::read_dir(p).expect("read_dir") {
                walk(&e.expect("entry").path(), umask, seen);
            }
        }
    }
    let mut seen = 0;
    for p in [run.clone(), st.pretrained.clone(), st.root.join("prepared"), st.root.join("caches")] {
        walk(&p, umask, &mut seen);
    }
    assert!(run.join("task-00").join("replay.mcap").is_file() && run.join("task-02").is_dir());
    assert!(seen > 10, "only {seen} entries");
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max)
}

/// Issue 13: the pretrained checkpoint records the inputs' statistics; lifelong
/// checkpoints carry them; the runtime on raw frames (what the simulator feeds) and the
/// training path on cached windows see the same standardised inputs and act alike.
#[test]
fn runtime_on_raw_frames_matches_the_training_path_on_caches() {
    let st = setup();
    let pc = dmpel::learn::checkpoint::read_pretrained_config(&st.pretrained).expect("config");
    let stats = pc.policy.input_stats.clone().expect("the pretrained checkpoint has input_stats");
    let keys: Vec<&str> = stats.keys().map(String::as_str).collect();
    assert_eq!(
        keys,
        [
            "/embed/instruction",
            "/embed/obs/agentview_rgb",
            "/embed/obs/eye_in_hand_rgb",
            "obs/gripper_states",
            "obs/joint_states"
        ]
    );
    assert_eq!(stats["/embed/instruction"].count, 3);
    assert_eq!(stats["obs/joint_states"].count, 3 * (16 + 17 + 18));
    assert_eq!(pc.policy.min_std, dmpel::learn::gmm::DEFAULT_MIN_STD);
    for window in [RouterWindow::Mean, RouterWindow::First] {
        runtime_matches_training_path(st, &st.pretrained, &st.manifest, &stats, window);
    }
    // the grid readout: (4 + 1)·64 values per frame, a scale floor on the grid's statistics;
    // the agentview token reads the class token alone (its statistics unfloored), the
    // gripper is a logit
    let pc = dmpel::learn::checkpoint::read_pretrained_config(&st.grid_pretrained).expect("config");
    let grid_stats = pc.policy.input_stats.clone().expect("input_stats");
    assert_eq!(grid_stats["/embed/obs/agentview_rgb"].dim(), 5 * 64);
    assert!(grid_stats["/embed/obs/eye_in_hand_rgb"].scale_floor.is_some_and(|f| f > 0.0));
    assert_eq!(grid_stats["/embed/obs/agentview_rgb"].scale_floor, None);
    assert_eq!(grid_stats["obs/joint_states"].scale_floor, None);
    assert_eq!(pc.policy.class_token_cameras, ["obs/agentview_rgb"]);
    assert_eq!(pc.policy.gripper_head, dmpel::learn::gmm::GripperHead::Logit);
    assert_eq!(pc.policy.router_input(), 64 + 5 * 64 + 64 + 7 + 2);
    runtime_matches_training_path(st, &st.grid_pretrained, &st.grid_manifest, &grid_stats, RouterWindow::Mean);
}

/// One run of [`runtime_on_raw_frames_matches_the_training_path_on_caches`] with the
/// router averaging `window`'s steps.
fn runtime_matches_training_path(
    st: &Setup,
    pretrained: &Path,
    manifest_path: &Path,
    stats: &dmpel::learn::normalize::InputStats,
    window: RouterWindow,
) {
    use dmpel::learn::coefficients::inference_coefficients;
    use dmpel::learn::data::{cache_batch, Manifest, Sample, Source, TaskData};
    use dmpel::learn::gmm::ActionChoice;
    use dmpel::learn::runtime::{PolicyRuntime, RuntimeOptions};
    let tag = pretrained.file_name().and_then(|n| n.to_str()).unwrap_or("pretrained");
    let run = st.root.join(format!("run-runtime-{tag}-{}", window.name()));
    let extra = ["--stop-after", "1", "--router-window", window.name()];
    ok(&lifelong_from(pretrained, manifest_path, "dmpel", &run, &extra), "lifelong");
    let ckpt = run.join("task-00");
    let (meta, loaded) = load_lifelong(&ckpt, &Device::Cpu).expect("load");
    assert_eq!(meta.policy.router_window, window, "the checkpoint records the router window");
    assert_eq!(meta.policy.input_stats.as_ref(), Some(stats), "the lifelong checkpoint carries the statistics");
    let manifest = Manifest::load(manifest_path).expect("manifest");
    let task = TaskData::load(&manifest.tasks[0], &meta.policy, Source::Cache).expect("task from its cache");
    let frames = Frames::episode0(&manifest.tasks[0].prepared);
    let runtime = |action, seed| {
        let opts = RuntimeOptions { action, seed, ..RuntimeOptions::default() };
        let mut rt = PolicyRuntime::load(&ckpt, opts).expect("runtime");
        rt.reset(&task.instruction, 0).expect("reset");
        rt
    };
    let act = |rt: &mut PolicyRuntime, s: usize| -> Vec<f32> { frames.act(rt, s).to_vec() };
    let (t, len) = (meta.policy.context, task.episodes[0].len);
    let mut rt = runtime(ActionChoice::Mode, 0);
    let (mut worst_action, mut worst_input, mut worst_coef, mut checked) = (0f32, 0f32, 0f32, 0);
    for s in 0..len {
        let got = act(&mut rt, s);
        if s + 1 < t {
            continue;
        }
        // the training window ending at step s: the same T steps, the router on `window`'s
        let b = cache_batch(
            &[&task],
            &[Sample { task: 0, episode: 0, start: s + 1 - t }],
            &[0],
            &meta.policy,
            &Device::Cpu,
        )
        .expect("batch");
        let c = inference_coefficients(&meta, loaded.router.as_ref(), None, None, &b.router_input, 0, None)
            .expect("coefficients");
        let out = loaded.policy.forward(&b.inputs, c.as_ref(), None).expect("forward");
        let want: Vec<f32> =
            out.action(t - 1, ActionChoice::Mode, None).and_then(|a| Ok(a.flatten_all()?.to_vec1()?)).expect("action");
        worst_action = worst_action.max(max_diff(&got, &want));
        let r: Vec<f32> = b.router_input.flatten_all().and_then(|r| r.to_vec1()).expect("router input");
        worst_input = worst_input.max(max_diff(&rt.last_router_input().expect("router input"), &r));
        // standardised: the image embeddings' offset (≈ their magnitude) is gone
        assert!(r.iter().all(|x| x.abs() < 50.0), "router input not standardised: {r:?}");
        if window == RouterWindow::First {
            // the window's oldest step alone: the one-step window starting there
            let one = cache_batch(
                &[&task],
                &[Sample { task: 0, episode: 0, start: s + 1 - t }],
                &[0],
                &PolicyConfig { context: 1, ..meta.policy.clone() },
                &Device::Cpu,
            )
            .expect("batch");
            let r1: Vec<f32> = one.router_input.flatten_all().and_then(|r| r.to_vec1()).expect("router input");
            assert!(max_diff(&r, &r1) < 1e-5, "first: the router input is not the window's first step");
        }
        let cv: Vec<f32> = c.expect("dmpel has coefficients").flatten_all().and_then(|c| c.to_vec1()).expect("c");
        worst_coef = worst_coef.max(max_diff(&rt.last_coefficients().expect("coefficients"), &cv));
        checked += 1;
    }
    assert!(checked >= 5, "{checked} windows compared");
    assert!(worst_action < 1e-4, "runtime and training path act differently by {worst_action}");
    // standardised by stds of ≈ 5e-4, the embeddings' float rounding (≈ 1e-7: one frame
    // against a batch of them, whose accumulation order the AVX2 and AVX-512 matrix
    // kernels choose differently) is amplified about 2,000×; actions and
    // coefficients are held to 1e-4
    assert!(worst_input < 1e-3, "standardised router inputs differ by {worst_input}");
    assert!(worst_coef < 1e-4, "coefficients differ by {worst_coef}");
    // the other action choices: gripper-sign gives exactly ±1; sampling is seeded
    let mut gs = runtime(ActionChoice::GripperSign, 0);
    let (mut a1, mut a2) = (runtime(ActionChoice::Sample, 7), runtime(ActionChoice::Sample, 7));
    for s in 0..len {
        let g = act(&mut gs, s);
        assert!(g[6] == 1.0 || g[6] == -1.0, "gripper {}", g[6]);
        assert_eq!(act(&mut a1, s), act(&mut a2, s), "same seed, same draws");
    }
}

/// The replay buffer and the activation figures hold the KEPT checkpoint's router
/// coefficients, also when selection keeps an earlier epoch than the last.
#[test]
fn replay_holds_the_kept_checkpoints_coefficients() {
    let st = setup();
    // Which epoch held-out NLL keeps depends on float rounding (AVX2 and AVX-512 matrix
    // kernels differ), so the run is repeated at higher rates until a task keeps an
    // earlier epoch than the last, the case this test is about.
    let kept_earlier = |run: &Path| {
        (0..3)
            .filter(|k| {
                let state = read_json(&run.join(format!("task-{k:02}")).join("state.json"));
                state["chosen_epoch"].as_u64().expect("chosen") < 4
            })
            .count()
    };
    let mut found = None;
    for lr in ["1e-2", "3e-2", "1e-1", "3e-3"] {
        let run = st.root.join(format!("run-kept-{lr}"));
        let o = learn(&[
            "lifelong",
            "--manifest",
            s(&st.manifest),
            "--pretrained",
            s(&st.pretrained),
            "--epochs",
            "4",
            "--eval-every",
            "1",
            "--lr",
            lr,
            "--batch",
            "8",
            "--replay-ratio",
            "1",
            "--replay-epochs",
            "0",
            "--min-std",
            "0.02",
            "-o",
            s(&run),
        ]);
        ok(&o, "lifelong");
        if kept_earlier(&run) > 0 {
            found = Some(run);
            break;
        }
    }
    let run = found.expect("no task kept an earlier epoch at any rate: the test does not test the selection case");
    for k in 0..3 {
        let dir = run.join(format!("task-{k:02}"));
        let state = read_json(&dir.join("state.json"));
        assert_eq!(state["grad_norms"].as_array().expect("grad norms").len(), 4);
        // without coefficient replay the saved router is the kept one
        let (meta, loaded) = load_lifelong(&dir, &Device::Cpu).expect("load");
        assert_eq!(meta.policy.min_std, 0.02, "--min-std is stored in the checkpoint");
        let b = ReplayBuffer::read(dir.join("replay.mcap")).expect("replay");
        let (r, c) = b.tensors(meta.experts, &Device::Cpu).expect("tensors");
        let pred = loaded.router.expect("router").forward(&r, None).expect("router");
        let (pred, c): (Vec<Vec<f32>>, Vec<Vec<f32>>) = (pred.to_vec2().expect("p"), c.to_vec2().expect("c"));
        let worst = pred.iter().zip(&c).map(|(p, q)| max_diff(p, q)).fold(0f32, f32::max);
        assert!(worst < 2e-2, "task {k}: stored coefficients differ from the kept router's by {worst}");
        // the activation figure is the mean of those coefficients per sub-module and expert
        let act = state["activation"].as_array().expect("activation");
        let d = meta.experts;
        for (g, row) in act.iter().enumerate() {
            for (j, v) in row.as_array().expect("row").iter().enumerate() {
                let mean = c.iter().map(|ci| ci[g * d + j] as f64).sum::<f64>() / c.len() as f64;
                assert!((v.as_f64().expect("number") - mean).abs() < 1e-2, "task {k} activation[{g}][{j}]");
            }
        }
    }
    let res = read_json(&run.join("results.json"));
    // the routing table: the last task's router on every task's replay samples, as the
    // test computes it from the saved files; its own task's row is that task's activation
    let last = run.join("task-02");
    let (meta, loaded) = load_lifelong(&last, &Device::Cpu).expect("load");
    let router = loaded.router.expect("router");
    let routing = res["routing"].as_array().expect("routing in results.json");
    assert_eq!(routing.len(), 3);
    assert_eq!(res["routing"], read_json(&last.join("state.json"))["routing"]);
    for (l, per_module) in routing.iter().enumerate() {
        let b = ReplayBuffer::read(run.join(format!("task-{l:02}")).join("replay.mcap")).expect("replay");
        let (r, _) = b.tensors(meta.experts, &Device::Cpu).expect("tensors");
        let pred: Vec<Vec<f32>> = router.forward(&r, None).expect("router").to_vec2().expect("p");
        let d = meta.experts;
        for (g, row) in per_module.as_array().expect("sub-modules").iter().enumerate() {
            let row = row.as_array().expect("row");
            assert_eq!(row.len(), d, "routing[{l}][{g}]");
            for (j, v) in row.iter().enumerate() {
                let mean = pred.iter().map(|p| p[g * d + j] as f64).sum::<f64>() / pred.len() as f64;
                assert!((v.as_f64().expect("number") - mean).abs() < 1e-4, "routing[{l}][{g}][{j}]");
            }
        }
    }
    for (g, row) in res["activation"][2].as_array().expect("activation").iter().enumerate() {
        for (j, v) in row.as_array().expect("row").iter().enumerate() {
            let r = res["routing"][2][g][j].as_f64().expect("routing");
            assert!((v.as_f64().expect("number") - r).abs() < 1e-2, "task 2: routing and activation [{g}][{j}]");
        }
    }
    let gn = res["grad_norm"].as_array().expect("grad_norm in results.json");
    assert_eq!(gn.len(), 3);
    assert!(gn[0][0]["steps"].as_u64().expect("steps") > 0 && gn[0][0]["max"].as_f64().expect("max") > 0.0);
}

#[test]
fn probe_scores_held_out_demos_and_names_missing_targets() {
    let st = setup();
    let out = st.root.join("probe").join("alternate.json");
    let o = learn(&["probe", "--manifest", s(&st.manifest), "--target", "obs/ee_ori", "-o", s(&out)]);
    ok(&o, "probe");
    let stdout = common::stdout(&o);
    assert!(stdout.contains("obs/ee_pos[2]") && stdout.contains("obs/ee_ori[0]"), "{stdout}");
    assert_eq!(stdout.trim().lines().last(), Some(s(&out)));
    let v = read_json(&out);
    assert_eq!(v["format"], "dmpel.probe");
    assert_eq!(v["feature_dim"], 128);
    let keys: Vec<&str> =
        v["targets"].as_array().expect("targets").iter().map(|t| t["key"].as_str().expect("k")).collect();
    assert_eq!(keys, ["obs/ee_pos", "obs/gripper_states", "obs/ee_ori"]);
    assert_eq!(v["targets"][1]["r2"].as_array().expect("r2").len(), 2);
    // demos 0 and 2 of each file train, demo 1 is held out
    assert_eq!((v["train"]["episodes"].as_u64(), v["test"]["episodes"].as_u64()), (Some(6), Some(3)));
    assert_eq!(v["test"]["steps"], 3 * 17);
    // a second folder as the held-out set
    let out2 = st.root.join("probe").join("folder.json");
    let heldout = st.root.join("prepared");
    let caches = st.root.join("caches");
    let o = learn(&[
        "probe",
        "--manifest",
        s(&st.manifest),
        "--heldout",
        s(&heldout),
        "--heldout-caches",
        s(&caches),
        "-o",
        s(&out2),
    ]);
    ok(&o, "probe --heldout DIR");
    let v = read_json(&out2);
    assert_eq!((v["train"]["episodes"].as_u64(), v["test"]["episodes"].as_u64()), (Some(9), Some(9)));
    assert_eq!(v["heldout"], "files");
    // a key the files lack is named
    let o = learn(&["probe", "--manifest", s(&st.manifest), "--target", "obs/object_poses", "-o", s(&out)]);
    assert!(!o.status.success());
    assert!(common::stderr(&o).contains("obs/object_poses"), "{}", common::stderr(&o));
}

/// IsCiL: a LoRA set per task trained as TAIL's (base bit-identical, one new expert per
/// layer), K-means prototypes per skill in the run folder (counted in storage), and the
/// runtime retrieving each task's own skill from the context alone (the slot it is given
/// is ignored); `--resume` ends where an uninterrupted run ends.
#[test]
fn iscil_retrieves_each_tasks_skill_without_the_task_id() {
    use dmpel::learn::data::{cache_batch, samples, Manifest, Source, TaskData};
    use dmpel::learn::iscil::{context, context_width, Skills, BASES};
    use dmpel::learn::runtime::{PolicyRuntime, RuntimeOptions};
    let st = setup();
    let pre = tensors(&st.pretrained, "model.safetensors");
    let run = st.root.join("run-iscil");
    ok(&lifelong("iscil", &run, &[]), "iscil");
    let t = tensors(&run.join("task-02"), "policy.safetensors");
    let t0 = tensors(&run.join("task-00"), "policy.safetensors");
    for (name, v) in &t {
        if !name.contains(".experts.") {
            assert!(same(v, &pre[name]), "{name} changed");
        } else if name.contains(".experts.0.") {
            assert!(same(v, &t0[name]), "{name} changed after its task");
        }
    }
    assert_eq!(t.keys().filter(|n| n.starts_with("head.l1.experts.") && n.ends_with(".a")).count(), 3);
    let set: usize = t.iter().filter(|(n, _)| n.contains(".experts.0.")).map(|(_, v)| v.elem_count()).sum();
    let res = read_json(&run.join("results.json"));
    let trainable: Vec<u64> =
        res["params"]["trainable"].as_array().expect("t").iter().map(|v| v.as_u64().expect("n")).collect();
    assert_eq!(trainable, [set as u64; 3], "one LoRA set trains per task");
    // prototypes: one file per task, counted in storage
    let (meta, _) = load_lifelong(&run.join("task-02"), &Device::Cpu).expect("load");
    assert!(!meta.oracle);
    assert_eq!(meta.iscil_prototypes.len(), 3);
    let width = context_width(&meta.policy);
    let sizes: Vec<u64> = meta.iscil_prototypes.iter().map(|p| std::fs::metadata(p).expect("file").len()).collect();
    let storage: Vec<u64> =
        res["storage_bytes"].as_array().expect("s").iter().map(|v| v.as_u64().expect("n")).collect();
    assert_eq!(storage, [sizes[0], sizes[0] + sizes[1], sizes.iter().sum()]);
    let skills = Skills::read(&meta.iscil_prototypes, width).expect("skills");
    assert_eq!(skills.len(), 3);
    // every task's training windows retrieve its own skill
    let manifest = Manifest::load(&st.manifest).expect("manifest");
    for k in 0..3 {
        let task = TaskData::load(&manifest.tasks[k], &meta.policy, Source::Cache).expect("task");
        let s = samples(0, &task, None);
        let b = cache_batch(&[&task], &s, &[k], &meta.policy, &Device::Cpu).expect("batch");
        let got = skills.retrieve(&context(&b.router_input, &meta.policy).expect("context")).expect("retrieve");
        let right = got.iter().filter(|&&g| g == k).count();
        assert!(right * 10 >= got.len() * 9, "task {k}: {right} of {} windows retrieve its skill", got.len());
        let p = candle_core::safetensors::load(&meta.iscil_prototypes[k], &Device::Cpu).expect("protos");
        assert_eq!(p["prototypes"].dims(), [BASES, width], "task {k}: more than {BASES} training windows");
    }
    // the runtime retrieves from frames alone: task 1's episode, slot 0 given
    let frames = Frames::episode0(&manifest.tasks[1].prepared);
    let mut rt = PolicyRuntime::load(&run.join("task-02"), RuntimeOptions::default()).expect("runtime");
    rt.reset(TASKS[1], 0).expect("reset");
    for s in 0..4 {
        frames.act(&mut rt, s);
        let c = rt.last_coefficients().expect("coefficients");
        let want: Vec<f32> = (0..6 * 3).map(|i| if i % 3 == 1 { 1.0 } else { 0.0 }).collect();
        assert_eq!(c, want, "step {s}: not one-hot at skill 1");
    }
    // --resume ends where the uninterrupted run ended, prototypes included
    assert_resume_matches(&st.root, "iscil", &[], &run, &t, &|k| format!("iscil/prototypes-{k:02}.safetensors"));
}

/// TAIL as the paper defines it: per task a LoRA set in vision, text and temporal only,
/// and a full copy of state, fusion and head fine-tuned from the pretrained weights, one
/// file per task (counted in storage); task i runs with copy i and expert i, also in a
/// later checkpoint through the runtime; `--resume` ends where an uninterrupted run ends.
#[test]
fn tail_paper_keeps_a_full_copy_of_state_fusion_and_head_per_task() {
    use dmpel::learn::runtime::{PolicyRuntime, RuntimeOptions};
    let st = setup();
    let pre = tensors(&st.pretrained, "model.safetensors");
    let run = st.root.join("run-tail-paper");
    ok(&lifelong("tail-paper", &run, &[]), "tail-paper");
    let ck: Vec<HashMap<String, Tensor>> =
        (0..3).map(|k| tensors(&run.join(format!("task-{k:02}")), "policy.safetensors")).collect();
    let copied = |n: &str| ["state.", "fusion.", "head."].iter().any(|p| n.starts_with(p));
    let experts = |prefix: &str| ck[2].keys().filter(|n| n.starts_with(prefix) && n.ends_with(".a")).count();
    assert_eq!(experts("head."), 0, "head has LoRA experts");
    assert_eq!(experts("state."), 0, "state has LoRA experts");
    assert_eq!(experts("fusion."), 0, "fusion has LoRA experts");
    assert_eq!(experts("temporal.layers.0.attn.q."), 3);
    assert_eq!(experts("text.proj."), 3);
    for (name, t) in &ck[2] {
        if !name.contains(".experts.") && !copied(name) {
            assert!(same(t, &pre[name]), "{name} changed");
        }
    }
    for (k, c) in ck.iter().enumerate() {
        assert!(c.iter().any(|(n, t)| copied(n) && !same(t, &pre[n])), "task {k}: state, fusion, head not trained");
    }
    // one file per task with that task's copy, bit for bit
    let files: Vec<PathBuf> = (0..3).map(|k| run.join("tail").join(format!("copy-{k:02}.safetensors"))).collect();
    for (k, f) in files.iter().enumerate() {
        let copy = candle_core::safetensors::load(f, &Device::Cpu).expect("copy");
        assert_eq!(copy.len(), ck[k].keys().filter(|n| copied(n) && !n.contains(".experts.")).count());
        for (name, t) in &copy {
            assert!(same(t, &ck[k][name]), "copy {k}: {name} is not task {k}'s");
        }
    }
    let res = read_json(&run.join("results.json"));
    let sizes: Vec<u64> = files.iter().map(|f| std::fs::metadata(f).expect("file").len()).collect();
    let storage: Vec<u64> =
        res["storage_bytes"].as_array().expect("s").iter().map(|v| v.as_u64().expect("n")).collect();
    assert_eq!(storage, [sizes[0], sizes[0] + sizes[1], sizes.iter().sum()]);
    // trainable: the copied sub-modules plus one LoRA set
    let copy_n: usize =
        ck[2].iter().filter(|(n, _)| copied(n) && !n.contains(".experts.")).map(|(_, t)| t.elem_count()).sum();
    let set: usize = ck[2].iter().filter(|(n, _)| n.contains(".experts.0.")).map(|(_, t)| t.elem_count()).sum();
    let trainable: Vec<u64> =
        res["params"]["trainable"].as_array().expect("t").iter().map(|v| v.as_u64().expect("n")).collect();
    assert_eq!(trainable, [(copy_n + set) as u64; 3]);
    // the runtime: task-02 at slot 0 acts as task-00 does
    let manifest = dmpel::learn::data::Manifest::load(&st.manifest).expect("manifest");
    let frames = Frames::episode0(&manifest.tasks[0].prepared);
    let actions = |ckpt: &str, slot: usize| -> Vec<f32> {
        let mut rt = PolicyRuntime::load(&run.join(ckpt), RuntimeOptions::default()).expect("runtime");
        rt.reset(TASKS[0], slot).expect("reset");
        (0..4).flat_map(|s| frames.act(&mut rt, s)).collect()
    };
    let (a0, a2) = (actions("task-02", 0), actions("task-00", 0));
    assert!(max_diff(&a0, &a2) < 1e-5, "slot 0 of task-02 acts unlike task-00 by {}", max_diff(&a0, &a2));
    assert!(max_diff(&actions("task-02", 2), &a0) > 1e-6, "the slot changes nothing");
    // --resume ends where the uninterrupted run ended, copies included
    assert_resume_matches(&st.root, "tail-paper", &[], &run, &ck[2], &|k| format!("tail/copy-{k:02}.safetensors"));
}

/// L2M: a pool of 30 rank-8 modulators in vision and temporal only, and their keys, all
/// trained on every task (the parameter count is the pool and the keys, also their
/// storage); every base weight bit-identical to the pretrained one. No task id at
/// evaluation: the runtime on raw frames retrieves the modulator the training path
/// retrieves for the same window (whatever slot it is given), and the pull loss moved
/// the keys towards the queries of the task they trained on. `--resume` ends where an
/// uninterrupted run ends.
#[test]
fn l2m_trains_its_pool_and_keys_and_retrieves_without_the_task_id() {
    use dmpel::learn::data::{cache_batch, samples, Manifest, Sample, Source, TaskData};
    use dmpel::learn::gmm::ActionChoice;
    use dmpel::learn::l2m::{query, Keys, L2mConfig, POOL};
    use dmpel::learn::runtime::{PolicyRuntime, RuntimeOptions};
    let st = setup();
    let pre = tensors(&st.pretrained, "model.safetensors");
    let run = st.root.join("run-l2m");
    ok(&lifelong("l2m", &run, &[]), "l2m");
    let ck: Vec<HashMap<String, Tensor>> =
        (0..3).map(|k| tensors(&run.join(format!("task-{k:02}")), "policy.safetensors")).collect();
    let pooled = |n: &str| n.contains(".experts.");
    for (name, t) in &ck[2] {
        if !pooled(name) && name != "l2m.keys" {
            assert!(same(t, &pre[name]), "{name} changed");
        }
    }
    // the pool: 30 experts in every vision and temporal layer, none elsewhere, rank 8
    let experts = |prefix: &str| ck[2].keys().filter(|n| n.starts_with(prefix) && n.ends_with(".a")).count();
    for layer in
        ["vision.agentview_rgb.", "vision.eye_in_hand_rgb.", "temporal.layers.0.attn.q.", "temporal.layers.1.attn.v."]
    {
        assert_eq!(experts(layer), POOL, "{layer}");
    }
    for prefix in ["text.", "state.", "fusion.", "head."] {
        assert_eq!(experts(prefix), 0, "{prefix} has modulators");
    }
    assert_eq!(ck[2]["temporal.layers.0.attn.q.experts.29.a"].dims()[1], 8, "rank");
    // all of the pool and the keys train on every task (not only the newest expert)
    let moved = |a: &HashMap<String, Tensor>, b: &HashMap<String, Tensor>, name: &str| !same(&a[name], &b[name]);
    for k in 1..3 {
        assert!(moved(&ck[k - 1], &ck[k], "l2m.keys"), "task {k}: the keys did not move");
        let changed = ck[k].keys().filter(|n| pooled(n) && moved(&ck[k - 1], &ck[k], n)).count();
        assert!(changed > 0, "task {k}: no modulator trained");
    }
    assert!(
        ck[0].iter().any(|(n, t)| pooled(n) && n.ends_with(".b") && flat(t).iter().any(|x| *x != 0.0)),
        "no modulator's B trained on task 0"
    );
    let (meta, loaded) = load_lifelong(&run.join("task-02"), &Device::Cpu).expect("load");
    assert!(!meta.oracle && !meta.fixed_coefficients);
    assert_eq!(meta.policy.rank, 8);
    let cfg = L2mConfig { pool: POOL, width: 2 * meta.policy.embed };
    assert_eq!(meta.l2m.as_ref(), Some(&cfg));
    assert_eq!(ck[2]["l2m.keys"].dims(), [POOL, cfg.width]);
    let pool: usize = ck[2].iter().filter(|(n, _)| pooled(n)).map(|(_, t)| t.elem_count()).sum();
    let n = (pool + POOL * cfg.width) as u64;
    let res = read_json(&run.join("results.json"));
    let list = |key: &str| -> Vec<u64> {
        let v = if key == "trainable" { &res["params"]["trainable"] } else { &res[key] };
        v.as_array().expect(key).iter().map(|v| v.as_u64().expect("n")).collect()
    };
    assert_eq!(list("trainable"), [n; 3], "the pool and the keys train");
    assert_eq!(list("storage_bytes"), [4 * n; 3], "the pool and the keys, f32");
    assert_eq!(res["experts"][2], serde_json::json!([30, 0, 0, 0, 30, 0]));
    let act = &res["activation"][1];
    assert_eq!(act[0].as_array().expect("vision").len(), POOL);
    let share: f64 = act[4].as_array().expect("temporal").iter().map(|v| v.as_f64().expect("x")).sum();
    assert!((share - 1.0).abs() < 1e-9, "every window retrieves one modulator: {share}");
    let used = act[4].as_array().expect("temporal").iter().filter(|v| v.as_f64().expect("x") > 0.0).count();
    assert!(used >= 2, "every window of task 1 retrieves the same modulator: the queries do not select");
    // the runtime on task 1's frames, slot 0 or 2 given, retrieves what the training path
    // does for the same window, and acts as it does
    let keys = loaded.keys.as_ref().expect("keys");
    let manifest = Manifest::load(&st.manifest).expect("manifest");
    let task = TaskData::load(&manifest.tasks[1], &meta.policy, Source::Cache).expect("task");
    let frames = Frames::episode0(&manifest.tasks[1].prepared);
    let (t, len, d) = (meta.policy.context, task.episodes[0].len, POOL);
    let mut rts: Vec<PolicyRuntime> = [0, 2]
        .iter()
        .map(|&slot| {
            let mut rt = PolicyRuntime::load(&run.join("task-02"), RuntimeOptions::default()).expect("runtime");
            rt.reset(TASKS[1], slot).expect("reset");
            rt
        })
        .collect();
    let (mut checked, mut worst) = (0, 0f32);
    for s in 0..len {
        let got: Vec<[f32; 7]> = rts.iter_mut().map(|rt| frames.act(rt, s)).collect();
        let c: Vec<Vec<f32>> = rts.iter().map(|rt| rt.last_coefficients().expect("coefficients")).collect();
        assert_eq!(c[0], c[1], "step {s}: the slot changed the retrieval");
        if s + 1 < t {
            continue;
        }
        let b = cache_batch(
            &[&task],
            &[Sample { task: 0, episode: 0, start: s + 1 - t }],
            &[1],
            &meta.policy,
            &Device::Cpu,
        )
        .expect("batch");
        let q = query(&loaded.policy, &b.inputs, &meta.policy.router_window.mask(&b.mask).expect("mask")).expect("q");
        let j = keys.select(&q).expect("select")[0];
        let want: Vec<f32> = (0..6 * d).map(|i| if i == j || i == 4 * d + j { 1.0 } else { 0.0 }).collect();
        assert_eq!(c[0], want, "step {s}: the runtime retrieves another modulator than {j}");
        let cw = Tensor::from_vec(want, (1, 6 * d), &Device::Cpu).expect("c");
        let out = loaded.policy.forward(&b.inputs, Some(&cw), None).expect("forward");
        let a: Vec<f32> =
            out.action(t - 1, ActionChoice::Mode, None).and_then(|a| Ok(a.flatten_all()?.to_vec1()?)).expect("a");
        worst = worst.max(max_diff(&got[0], &a));
        checked += 1;
    }
    assert!(checked >= 5, "{checked} windows compared");
    assert!(worst < 1e-4, "runtime and training path act differently by {worst}");
    // the pull: task 1's training windows are nearer their retrieved keys after task 1
    // than before it
    let (_, before) = load_lifelong(&run.join("task-00"), &Device::Cpu).expect("load task-00");
    let (_, after) = load_lifelong(&run.join("task-01"), &Device::Cpu).expect("load task-01");
    let b = cache_batch(&[&task], &samples(0, &task, None), &[1], &meta.policy, &Device::Cpu).expect("batch");
    let q = query(&loaded.policy, &b.inputs, &meta.policy.router_window.mask(&b.mask).expect("mask")).expect("q");
    let nearest = |k: &Keys| -> f64 {
        let s: Vec<Vec<f32>> = k.similarity(&q).and_then(|s| Ok(s.to_vec2()?)).expect("similarity");
        s.iter().map(|r| r.iter().fold(f32::MIN, |a, &b| a.max(b)) as f64).sum::<f64>() / s.len() as f64
    };
    let (c0, c1) = (nearest(before.keys.as_ref().expect("keys")), nearest(after.keys.as_ref().expect("keys")));
    assert!(c1 > c0, "the pull did not move the keys towards task 1's queries: cos {c0} -> {c1}");
    // --resume ends where the uninterrupted run ended, the keys included
    assert_resume_matches(&st.root, "l2m", &[], &run, &ck[2], &|k| format!("task-{k:02}/policy.json"));
}

/// A manifest of the setup's tasks with suite ids `ids`, in that order (the learning order).
fn manifest_of(ids: &[usize]) -> PathBuf {
    let st = setup();
    let mut m = read_json(&st.manifest);
    let tasks = m["tasks"].as_array().expect("tasks").clone();
    m["tasks"] = ids.iter().map(|&id| tasks[id].clone()).collect();
    let name: Vec<String> = ids.iter().map(usize::to_string).collect();
    let path = st.root.join(format!("suite-{}.json", name.join("-")));
    std::fs::write(&path, serde_json::to_string_pretty(&m).expect("json")).expect("write manifest");
    path
}

/// results.json → report: the run loads (every check of the reader passes) and its
/// report is written; returns the loaded run and the report's Markdown.
fn report_of(run: &Path) -> (dmpel::report::Run, String) {
    let loaded = dmpel::report::load_run(run).unwrap_or_else(|e| panic!("{e}"));
    let out = run.with_extension("report");
    let o = learn(&["report", "--runs", s(run), "-o", s(&out)]);
    ok(&o, "report");
    (loaded, std::fs::read_to_string(out.join("report.md")).expect("report.md"))
}

/// The per-task table of a run section: (K, suite task id, task name) per row.
fn task_rows(md: &str) -> Vec<(String, String, String)> {
    md.lines()
        .skip_while(|l| !l.starts_with("| K | task id |"))
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            let c: Vec<&str> = l.trim_matches('|').split('|').map(str::trim).collect();
            (c[0].to_string(), c[1].to_string(), c[2].to_string())
        })
        .collect()
}

/// Each task's `state.json` of a run.
fn states(run: &Path, n: usize) -> Vec<serde_json::Value> {
    (0..n).map(|k| read_json(&run.join(format!("task-{k:02}")).join("state.json"))).collect()
}

/// Selection by held-out NLL, tasks in the order 2, 0: `results.json` records the suite
/// ids and positions apart, the NLL curves of `state.json`, and the report reads it.
#[test]
fn heldout_nll_run_in_another_order_reaches_the_report() {
    let st = setup();
    let run = st.root.join("run-order-2-0");
    let o = lifelong_on(&manifest_of(&[2, 0]), "dmpel", &run, &["--eval-every", "1", "--selection", "heldout-nll"]);
    ok(&o, "lifelong dmpel on tasks 2, 0");
    let (loaded, md) = report_of(&run);
    let r = &loaded.results;
    assert_eq!(r.task_ids, [2, 0]);
    assert_eq!(r.tasks, ["task_2", "task_0"]);
    assert_eq!((loaded.finished, loaded.is_partial()), (2, false));
    let sel = &r.selection;
    assert_eq!(sel.source, dmpel::report::SelectionSource::HeldoutNll);
    assert_eq!(sel.epochs, [1, 2]);
    assert!(sel.success.is_none() && sel.episodes.is_none());
    let nll = sel.nll.as_ref().expect("selection.nll");
    for (k, state) in states(&run, 2).iter().enumerate() {
        let scores: Vec<f64> = serde_json::from_value(state["scores"].clone()).expect("scores");
        assert_eq!(nll[k], scores, "task {k}: the NLL curve is the task's held-out scores");
        let chosen = state["chosen_epoch"].as_u64().expect("chosen") as u32;
        assert_eq!(sel.epochs[sel.chosen[k]], chosen, "task {k}");
    }
    // no evaluator: no success numbers anywhere
    assert!(r.matrix.is_empty() && r.report_episodes.is_none() && loaded.metrics.is_none());
    assert_eq!(r.experts.as_ref().expect("experts").len(), 2);
    let wall: Vec<&str> = r.wall_s.0.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(wall, ["task-00", "task-01"]);
    // K is the position, the task id the suite's
    assert_eq!(task_rows(&md), [("0".into(), "2".into(), "task_2".into()), ("1".into(), "0".into(), "task_0".into())]);
    assert!(md.contains("(`heldout-nll`), no simulator episodes, epochs 1, 2"), "{md}");
}

/// Selection by the last epoch, a subset of the suite starting at task 1: `selection`
/// holds the last epoch only and no curves; a partial run lists every task.
#[test]
fn last_epoch_run_on_tasks_from_one_reaches_the_report() {
    let st = setup();
    let run = st.root.join("run-last-1-2");
    let manifest = manifest_of(&[1, 2]);
    ok(&lifelong_on(&manifest, "seqft-lora", &run, &["--selection", "last", "--stop-after", "1"]), "first task");
    let (partial, _) = report_of(&run);
    assert_eq!((partial.finished, partial.is_partial()), (1, true));
    assert_eq!(partial.results.task_ids, [1, 2]);
    ok(&lifelong_on(&manifest, "seqft-lora", &run, &["--selection", "last", "--resume"]), "resume");
    let (loaded, md) = report_of(&run);
    let r = &loaded.results;
    assert_eq!(r.task_ids, [1, 2]);
    assert_eq!((loaded.finished, loaded.is_partial()), (2, false));
    let sel = &r.selection;
    assert_eq!(sel.source, dmpel::report::SelectionSource::Last);
    assert_eq!((sel.epochs.as_slice(), sel.chosen.as_slice()), (&[2][..], &[0, 0][..]));
    assert!(sel.success.is_none() && sel.nll.is_none() && sel.episodes.is_none());
    for state in states(&run, 2) {
        assert_eq!(state["chosen_epoch"], 2);
    }
    assert!(loaded.metrics.is_none());
    assert_eq!(task_rows(&md), [("0".into(), "1".into(), "task_1".into()), ("1".into(), "2".into(), "task_2".into())]);
    assert!(md.contains("none: the last epoch is kept (`last`)"), "{md}");
}

/// A stand-in for `tools/dmpel-sim eval` (no simulator): writes the evaluation contract's
/// report with success (id + 1)/10 per task on the report split, and on the selection
/// split 0.75 at epoch 1 and 0.25 later; with `--record-coefficients`, a two-step episode
/// of the first task asked.
const FAKE_EVAL: &str = r#"#!/bin/sh
set -e
while [ $# -gt 0 ]; do
  case "$1" in
    --policy) policy=$2; shift 2 ;;
    --tasks) tasks=$2; shift 2 ;;
    --slots) slots=$2; shift 2 ;;
    --split) split=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --record-coefficients) record=1; shift ;;
    *) shift ;;
  esac
done
body=""
i=1
for id in $(echo "$tasks" | tr , ' '); do
  slot=$(echo "$slots" | cut -d, -f$i)
  if [ "$split" = report ]; then
    rate="0.$((id + 1))"
  else
    case "$policy" in *epoch-01*) rate=0.75 ;; *) rate=0.25 ;; esac
  fi
  [ -n "$body" ] && body="$body, "
  body="$body{\"task_id\": $id, \"slot\": $slot, \"name\": \"t$id\", \"success_rate\": $rate, \"episodes\": []}"
  i=$((i + 1))
done
coeffs=""
if [ -n "$record" ]; then
  first=$(echo "$tasks" | cut -d, -f1)
  coeffs=", \"coefficients\": {\"task_id\": $first, \"init_state\": 25, \"steps\": [[1, 0, 0, 0, 0, 0], [0.5, 0.5, 0, 0, 0, 0]]}"
fi
printf '{"format": "dmpel.eval", "policy": "%s", "suite": "libero_object", "split": "%s", "episodes_per_task": %s, "tasks": [%s]%s}\n' \
  "$policy" "$split" "$episodes" "$body" "$coeffs" > "$out"
"#;

/// Closed-loop selection and report evaluation through the evaluator contract (a
/// stand-in evaluator), tasks in the order 2, 0: the matrix is over positions, the
/// recorded episode is placed at its position with its suite id, the metrics follow.
#[test]
fn closed_loop_run_in_another_order_reaches_the_report() {
    use std::os::unix::fs::PermissionsExt;
    let st = setup();
    let sim = st.root.join("fake-eval-closed-loop");
    std::fs::write(&sim, FAKE_EVAL).expect("write the evaluator");
    std::fs::set_permissions(&sim, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    let run = st.root.join("run-closed-2-0");
    let extra = [
        "--eval-every",
        "1",
        "--selection",
        "closed-loop",
        "--sim",
        s(&sim),
        "--selection-episodes",
        "2",
        "--report-episodes",
        "3",
    ];
    ok(&lifelong_on(&manifest_of(&[2, 0]), "dmpel", &run, &extra), "lifelong dmpel closed loop on tasks 2, 0");
    let (loaded, md) = report_of(&run);
    let r = &loaded.results;
    assert_eq!(r.task_ids, [2, 0]);
    let sel = &r.selection;
    assert_eq!(sel.success.as_deref(), Some(&[vec![0.75, 0.25], vec![0.75, 0.25]][..]));
    assert_eq!((sel.chosen.as_slice(), sel.episodes), (&[0, 0][..], Some(2)));
    for state in states(&run, 2) {
        assert_eq!(state["chosen_epoch"], 1, "the earliest best epoch is kept");
    }
    // rows over positions: after K = 0 suite task 2 (0.3); after K = 1 tasks 2, 0 (0.3, 0.1)
    assert_eq!(r.matrix, [vec![0.3], vec![0.3, 0.1]]);
    assert_eq!(r.report_episodes, Some(3));
    let t = r.trajectory.as_ref().expect("trajectory");
    assert_eq!((t.task, t.task_id, t.init_state), (0, Some(2), 25));
    // FWT = (0.3 + 0.1)/2, NBT = (0.3 − 0.3)/2, AUC = ((0.3 + 0.3)/2 + 0.1)/2, Final SR = (0.3 + 0.1)/2
    let m = loaded.metrics.expect("metrics");
    for (got, want) in [(m.fwt, 0.2), (m.nbt, 0.0), (m.auc, 0.2), (Some(m.final_sr), 0.2)] {
        assert!((got.expect("metric") - want).abs() < 1e-12, "{m:?}");
    }
    assert!(md.contains("task K = 0 (suite task 2: task_2), initial state 25"), "{md}");
    // the selection log keeps the evaluator's whole report
    let log = read_json(&run.join("task-01").join("eval-selection.json"));
    assert_eq!(log[0]["result"]["policy"].as_str().map(|p| p.contains("epoch-01")), Some(true), "{log}");
}

/// Issue 13, gate 1: demos with `obs/object_poses` (two objects, the basket fixed):
/// `probe --object goal --object basket_1` finds each file's columns by name (the goal
/// object from the BDDL goal), an unknown object is an error naming the file and the
/// objects there; `pretrain --state-loss` trains the encoders differently and saves
/// exactly the tensors a plain pretraining saves (its heads are not kept).
#[test]
fn probe_objects_and_pretraining_state_loss() {
    let root = tempfile::tempdir().expect("tempdir").keep();
    let (demos, prepared) = (root.join("demos"), root.join("prepared"));
    std::fs::create_dir_all(&demos).expect("mkdir");
    let mut tasks = Vec::new();
    for k in 0..2 {
        let mut f = libero_fixture(3, 16, 32);
        for (name, a) in &mut f.data_attrs {
            if name == "env_args" {
                *a = A::Str(r#"{"type": 1, "env_kwargs": {"control_freq": 20}, "object_poses": {"layout": "xyz wxyz", "objects": ["basket_1", "ketchup_1"]}}"#.into());
            }
        }
        for (d, demo) in f.demos.iter_mut().enumerate() {
            let n = demo.arrays[0].1.shape[0];
            // the ketchup moves with the frame index, the basket stays put
            let v: Vec<f64> = (0..n)
                .flat_map(|s| {
                    let x = 0.01 * (s as f64) + 0.1 * (k + d) as f64;
                    [0.0, 0.26, 0.0, 1.0, 0.0, 0.0, 0.0, x, -0.5 * x, 0.02 + x, 1.0, 0.0, 0.0, 0.0]
                })
                .collect();
            demo.arrays.push((
                "obs/object_poses".into(),
                Array::new(DType::Float64, vec![n, 14], bytemuck::cast_slice(&v).to_vec()),
            ));
        }
        let stem = format!("task_{k}_demo");
        f.write(&demos.join(format!("{stem}.hdf5")));
        tasks.push(serde_json::json!({"task_id": k, "name": format!("task_{k}"),
            "prepared": format!("prepared/{stem}.mcap"), "cache": format!("caches/{stem}.clip.mcap")}));
    }
    ok(&common::run(&["convert", s(&demos), "-o", s(&prepared)]), "convert");
    let manifest = root.join("suite.json");
    let m = serde_json::json!({"format": "dmpel.suite", "suite": "libero_object", "tasks": tasks});
    std::fs::write(&manifest, serde_json::to_string_pretty(&m).expect("json")).expect("write manifest");
    let pre = |dir: &Path, w: &str| {
        let o = learn(&[
            "pretrain",
            "--manifest",
            s(&manifest),
            "--epochs",
            "1",
            "--lr",
            "1e-3",
            "--state-loss",
            w,
            "--shift",
            "2",
            "-o",
            s(dir),
        ]);
        ok(&o, "pretrain");
        o
    };
    let (plain, with) = (root.join("plain"), root.join("state"));
    pre(&plain, "0");
    let o = pre(&with, "1");
    assert!(common::stderr(&o).contains("state loss weight 1, targets per task 11, 11"), "{}", common::stderr(&o));
    let state = read_json(&with.join("state.json"));
    let mse = state["state_mse"].as_array().expect("state_mse");
    assert!(mse.len() == 1 && mse[0].as_f64().is_some_and(f64::is_finite), "{state}");
    let (a, b) = (tensors(&plain, "model.safetensors"), tensors(&with, "model.safetensors"));
    let mut names: Vec<_> = a.keys().collect();
    names.sort();
    let mut names_b: Vec<_> = b.keys().collect();
    names_b.sort();
    assert_eq!(names, names_b, "the state heads are not saved");
    let key = a.keys().find(|k| k.contains("encoders.clip.vision")).expect("a vision tensor");
    assert!(!same(&a[key], &b[key]), "the state loss reaches the image tower ({key})");
    let bad = learn(&["pretrain", "--manifest", s(&manifest), "--state-loss=-1", "-o", s(&root.join("bad"))]);
    assert!(!bad.status.success() && common::stderr(&bad).contains("--state-loss"), "{}", common::stderr(&bad));

    let caches = root.join("caches");
    ok(&common::run(&["cache-embeddings", "--weights", s(&with), "--cache-dir", s(&caches), s(&prepared)]), "cache");
    let out = root.join("probe.json");
    let o = learn(&["probe", "--manifest", s(&manifest), "--object", "goal", "--object", "basket_1", "-o", s(&out)]);
    ok(&o, "probe --object");
    let v = read_json(&out);
    let t = v["targets"].as_array().expect("targets");
    let keys: Vec<&str> = t.iter().map(|t| t["key"].as_str().expect("k")).collect();
    assert_eq!(keys, ["obs/ee_pos", "obs/gripper_states", "object:goal", "object:basket_1"]);
    // the goal (ketchup_1, the second object) moves: its R² is defined; the basket is constant: none
    assert!(t[2]["r2"].as_array().expect("r2").iter().all(|x| x.is_f64()), "{}", t[2]);
    assert!(t[3]["r2"].as_array().expect("r2").iter().all(|x| x.is_null()), "{}", t[3]);
    let o = learn(&["probe", "--manifest", s(&manifest), "--object", "bowl_1", "-o", s(&out)]);
    let err = common::stderr(&o);
    assert!(!o.status.success() && err.contains("task_0_demo.mcap") && err.contains("bowl_1"), "{err}");
    assert!(err.contains("basket_1, ketchup_1"), "{err}");

    // the grid readout: recorded in the checkpoint, (G²+1)·width values per cached frame,
    // read by the probe; a tap cache's tokens probed pooled
    let grid = root.join("grid");
    let o = learn(&["pretrain", "--manifest", s(&manifest), "--epochs", "1", "--readout", "grid:2", "-o", s(&grid)]);
    ok(&o, "pretrain --readout grid:2");
    let cfg = read_json(&grid.join("config.json"));
    assert_eq!(cfg["policy"]["clip"]["vision_config"]["readout"], "grid:2", "{cfg}");
    assert_eq!(cfg["policy"]["image_dim"], 5 * 64, "{cfg}");
    let plain_cfg = std::fs::read_to_string(plain.join("config.json")).expect("config");
    assert!(!plain_cfg.contains("readout"), "the class readout writes no field: {plain_cfg}");
    let gcaches = root.join("grid-caches");
    let o = common::run(&[
        "cache-embeddings",
        "--weights",
        s(&grid),
        "--tap-block",
        "1",
        "--cache-dir",
        s(&gcaches),
        s(&prepared),
    ]);
    ok(&o, "cache-embeddings (grid readout, tap)");
    let cache = dmpel::embed::cache::CacheFile::open(gcaches.join("task_0_demo.clip.mcap")).expect("cache");
    let (shape, _) = cache.read(0, "/embed/obs/agentview_rgb").expect("embedding");
    assert_eq!(shape, [16, 5 * 64]);
    let (shape, _) = cache.read(0, "/tap/obs/agentview_rgb").expect("tap");
    assert_eq!(shape, [16, 5, 64], "a 32×32 frame has 2×2 patches and a class token");
    let gm = root.join("grid-suite.json");
    let text = serde_json::to_string(&m).expect("json").replace("caches/", "grid-caches/");
    std::fs::write(&gm, text).expect("write manifest");
    let probe = |features: &str| {
        let o = learn(&["probe", "--manifest", s(&gm), "--features", features, "-o", s(&out)]);
        ok(&o, features);
        read_json(&out)
    };
    for (features, dim) in [("embedding", 2 * 5 * 64), ("tap-mean", 2 * 2 * 64), ("tap-grid:2", 2 * 5 * 64)] {
        let v = probe(features);
        assert_eq!((v["readout"].as_str(), v["feature_dim"].as_u64()), (Some(features), Some(dim as u64)), "{v}");
    }
    let o = learn(&["probe", "--manifest", s(&gm), "--features", "tap-grid:3", "-o", s(&out)]);
    let err = common::stderr(&o);
    assert!(!o.status.success() && err.contains("finer than the 2×2 patch grid"), "{err}");
    let o = learn(&["probe", "--manifest", s(&manifest), "--features", "tap-mean", "-o", s(&out)]);
    let err = common::stderr(&o);
    assert!(!o.status.success() && err.contains("/tap/obs/") && err.contains("--tap-block"), "{err}");
    // the tap path reads the class token: a grid encoder is refused, naming both
    let o = lifelong_from(&grid, &gm, "dmpel", &root.join("tap-grid"), &["--tap-block", "1"]);
    let err = common::stderr(&o);
    assert!(!o.status.success() && err.contains("tap block 1") && err.contains("grid:2"), "{err}");
    let o = learn(&["pretrain", "--manifest", s(&manifest), "--readout", "grid:9", "-o", s(&root.join("bad"))]);
    let err = common::stderr(&o);
    assert!(!o.status.success() && err.contains("--readout grid:9") && err.contains("8×8"), "{err}");
    // a class-token camera needs a grid readout and one of the policy's cameras
    let bad = root.join("bad");
    for (extra, says) in [
        (["--readout", "class", "--class-token-camera", "obs/agentview_rgb"], "needs a grid readout"),
        (["--readout", "grid:2", "--class-token-camera", "obs/wrist_rgb"], "obs/wrist_rgb"),
    ] {
        let mut args = vec!["pretrain", "--manifest", s(&manifest), "-o", s(&bad)];
        args.extend(extra);
        let o = learn(&args);
        let err = common::stderr(&o);
        assert!(!o.status.success() && err.contains(says) && !bad.exists(), "{err}");
    }
}
