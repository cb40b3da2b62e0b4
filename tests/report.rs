//! The run report end to end: results.json files for three methods (κ = 3, six
//! sub-modules, the library growing 1 → 3 experts) written to a temp dir, the report
//! written, its numbers and figures checked.
#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dmpel::report::{self, ReportError, Results};
use serde_json::{json, Value};

const SUBMODULES: [&str; 6] = ["vision", "text", "state", "fusion", "temporal", "head"];

// dmpel (hand-worked in src/metrics.rs, three_tasks_with_positive_backward_transfer):
//   curves [0.2,0.4,0.8,0.8,0.6] [0.5,0.3,0.5,0.1,0.0] [0,0,0,0,1.0], e* = 2, 0, 4
//   matrix [[0.7],[0.5,0.6],[0.8,0.7,0.9]]
//   FWT 0.44, NBT −0.05/3 = −0.0167, AUC (1.84/3 + 0.65 + 0.18)/3 = 0.4811, Final SR 0.8
const DMPEL: [f64; 4] = [0.44, -0.05 / 3.0, (1.84 / 3.0 + 0.65 + 0.18) / 3.0, 0.8];

// er:
//   task 0: [0.6,0.8,0.4,0.8,0.2], e* = 1, S00 = 0.9 → held [0.6,0.9,0.9,0.9,0.9], mean 0.84
//   task 1: [0.1,0.2,0.3,0.4,0.5], e* = 4, S11 = 0.8 → held [0.1,0.2,0.3,0.4,0.8], mean 0.36
//   task 2: [0.5; 5],              e* = 0, S22 = 0.6 → held [0.6; 5], mean 0.6
//   matrix [[0.9],[0.3,0.8],[0.1,0.2,0.6]]
//   FWT = (0.84 + 0.36 + 0.6)/3 = 0.6
//   NBT = (1/2·(0.6 + 0.8) + 1/1·0.6 + 0)/3 = 1.3/3 = 0.4333
//   AUC = (1/3·(0.84 + 0.3 + 0.1) + 1/2·(0.36 + 0.2) + 0.6)/3 = (1.24/3 + 0.28 + 0.6)/3 = 0.4311
//   Final SR = (0.1 + 0.2 + 0.6)/3 = 0.3
const ER: [f64; 4] = [0.6, 1.3 / 3.0, (1.24 / 3.0 + 0.28 + 0.6) / 3.0, 0.3];

// multitask: one row [0.9, 0.7, 0.8] → Final SR 0.8, nothing else.
const MULTITASK_SR: f64 = 0.8;

fn base(method: &str, curves: Value, chosen: Value, matrix: Value) -> Value {
    json!({
        "format": "dmpel.results",
        "method": method,
        "suite": "libero_object",
        "tasks": ["pick up the alphabet soup", "pick up the cream cheese", "pick up the salad dressing"],
        "task_ids": [0, 1, 2],
        "selection": {"source": "closed-loop", "epochs": [2, 4, 6, 8, 10], "success": curves, "chosen": chosen, "episodes": 10},
        "matrix": matrix,
        "report_episodes": 10,
        "params": {"trainable": [1_200_000, 1_200_100, 1_200_200], "total": 174_000_000},
        "wall_s": {"task-00": 120.5, "task-01": 118.25, "task-02": 131.0},
        "some_future_key": {"ignored": true}
    })
}

fn dmpel_json() -> Value {
    let mut v = base(
        "dmpel",
        json!([[0.2, 0.4, 0.8, 0.8, 0.6], [0.5, 0.3, 0.5, 0.1, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]]),
        json!([2, 0, 4]),
        json!([[0.7], [0.5, 0.6], [0.8, 0.7, 0.9]]),
    );
    let activation: Vec<Vec<Vec<f64>>> = (1..=3)
        .map(|d| (0..6).map(|m| (0..d).map(|j| ((m + j) % 4) as f64 * 0.25 + 0.1).collect()).collect())
        .collect();
    // the router after task 2 on each task's samples: three experts everywhere
    let routing: Vec<Vec<Vec<f64>>> = (0..3)
        .map(|l| {
            (0..6)
                .map(|m| (0..3).map(|j| if j == l && m != 5 { 1.5 } else { 0.2 + 0.1 * j as f64 }).collect())
                .collect()
        })
        .collect();
    // 20 steps of (M = 6, D = 3) coefficients, row-major.
    let steps: Vec<Vec<f64>> =
        (0..20).map(|s| (0..18).map(|i| ((s * 7 + i * 3) % 11) as f64 / 5.5).collect()).collect();
    let extra = json!({
        "submodules": SUBMODULES,
        "experts": [[1, 1, 1, 1, 1, 1], [2, 2, 2, 2, 2, 2], [3, 3, 3, 3, 3, 3]],
        "replay_bytes": [4096, 8192, 12288],
        "er_bytes": [1_000_000, 2_000_000, 3_000_000],
        "activation": activation,
        "routing": routing,
        "trajectory": {"task": 2, "init_state": 25, "coefficients": steps},
    });
    merge(&mut v, extra);
    v
}

fn er_json() -> Value {
    let mut v = base(
        "er",
        json!([[0.6, 0.8, 0.4, 0.8, 0.2], [0.1, 0.2, 0.3, 0.4, 0.5], [0.5, 0.5, 0.5, 0.5, 0.5]]),
        json!([1, 4, 0]),
        json!([[0.9], [0.3, 0.8], [0.1, 0.2, 0.6]]),
    );
    merge(&mut v, json!({"er_bytes": [1_000_000, 2_000_000, 3_000_000]}));
    v
}

fn multitask_json() -> Value {
    let mut v = base("multitask", json!([[0.3, 0.6, 0.7, 0.7, 0.5]]), json!([2]), json!([[0.9, 0.7, 0.8]]));
    merge(&mut v, json!({"params": {"trainable": [174_000_000], "total": 174_000_000}, "wall_s": {"train": 900.0}}));
    v
}

fn merge(v: &mut Value, extra: Value) {
    if let (Value::Object(a), Value::Object(b)) = (v, extra) {
        a.extend(b);
    }
}

/// A run directory `dir/name/results.json`.
fn write_run(dir: &Path, name: &str, v: &Value) -> PathBuf {
    let run = dir.join(name);
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("results.json"), serde_json::to_string_pretty(v).unwrap()).unwrap();
    run
}

fn three_runs(dir: &Path) -> Vec<PathBuf> {
    vec![
        write_run(dir, "dmpel", &dmpel_json()),
        write_run(dir, "er", &er_json()),
        write_run(dir, "mt", &multitask_json()),
    ]
}

/// The comparison table's rows: run number → cells.
fn table(md: &str) -> BTreeMap<String, Vec<String>> {
    let start = md.find("## libero_object: ").expect("comparison (or summary) section");
    md[start..]
        .lines()
        .skip_while(|l| !l.starts_with("| run |"))
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            let cells: Vec<String> = l.trim_matches('|').split('|').map(|c| c.trim().to_string()).collect();
            (cells[0].clone(), cells)
        })
        .collect()
}

fn number(cell: &str) -> f64 {
    cell.trim_end_matches(" †").parse().unwrap_or_else(|_| panic!("not a number: {cell:?}"))
}

fn count_class(svg: &str, class: &str) -> usize {
    let doc = roxmltree::Document::parse(svg).expect("SVG parses as XML");
    doc.descendants().filter(|n| n.attribute("class") == Some(class)).count()
}

#[test]
fn table_numbers_are_the_paper_metrics() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = three_runs(tmp.path());
    let out = tmp.path().join("out");
    let report_path = report::write_report(&runs, None, &out).unwrap();
    assert_eq!(report_path, out.join("report.md"));
    let md = std::fs::read_to_string(&report_path).unwrap();
    let rows = table(&md);
    assert_eq!(rows.len(), 3, "{md}");

    // Columns: run, method, tasks, FWT, NBT, AUC, Final SR, trainable, coef. replay, ER, wall.
    for (run, method, expected) in [("1", "dmpel", DMPEL), ("2", "er", ER)] {
        let row = &rows[run];
        assert_eq!(row[1], method);
        assert_eq!(row[2], "3");
        for (col, want) in (3..7).zip(expected) {
            let got = number(&row[col]);
            assert!((got - want).abs() <= 5e-4, "{method} column {col}: {got} vs {want}");
        }
    }
    // Formatting to three decimals: the negative NBT stays negative.
    assert_eq!(rows["1"][4], "-0.017");
    // every success rate says how many episodes it is from: report (selection) per task
    assert_eq!(rows["1"][7], "10 (10)");
    assert_eq!(rows["1"][8], "1200200");
    assert_eq!(rows["1"][9], "12.3 kB"); // 12288 B
    assert_eq!(rows["1"][10], "3.0 MB");
    assert_eq!(rows["1"][11], "6 min 10 s"); // 120.5 + 118.25 + 131.0 = 369.75 s
    assert_eq!(rows["2"][9], "—");

    let mt = &rows["3"];
    assert_eq!(mt[1], "multitask");
    assert_eq!((mt[3].as_str(), mt[4].as_str(), mt[5].as_str()), ("—", "—", "—"));
    assert!((number(&mt[6]) - MULTITASK_SR).abs() <= 5e-4);

    // The metrics the loader computes are the hand-worked ones, to full precision.
    let run = report::load_run(&runs[0]).unwrap();
    let m = run.metrics.unwrap();
    for (got, want) in [m.fwt.unwrap(), m.nbt.unwrap(), m.auc.unwrap(), m.final_sr].into_iter().zip(DMPEL) {
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    }

    // The selection source and episode counts are stated.
    assert!(
        md.contains("closed-loop success on the selection set of initial states (`closed-loop`), 10 episodes"),
        "{md}"
    );
    assert!(md.contains("- report set: 10 episodes per task"));
    assert!(md.starts_with(report::REPORT_MARK));
}

#[test]
fn figures_parse_and_have_one_element_per_datum() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = three_runs(tmp.path());
    let stages = tmp.path().join("stages.json");
    // Order of the file is kept (not sorted): pretrain before embed.
    std::fs::write(&stages, r#"{"setup": 30.0, "pretrain": 3600.0, "embed": 120.0, "lifelong": 5400.0}"#).unwrap();
    let out = tmp.path().join("out");
    report::write_report(&runs, Some(&stages), &out).unwrap();
    let plots = out.join("plots");
    let read = |rel: &str| std::fs::read_to_string(plots.join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"));

    // Every SVG written parses.
    let mut svgs = 0;
    for dir in std::fs::read_dir(&plots).unwrap() {
        let dir = dir.unwrap().path();
        let files: Vec<PathBuf> = if dir.is_dir() {
            std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect()
        } else {
            vec![dir]
        };
        for f in files.into_iter().filter(|f| f.extension().is_some_and(|e| e == "svg")) {
            roxmltree::Document::parse(&std::fs::read_to_string(&f).unwrap())
                .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            svgs += 1;
        }
    }
    // dmpel: matrix, curves, activation, routing, trajectory, storage, wall; er: matrix,
    // curves, storage, wall; multitask: matrix, curves, wall; the main job's stages.
    assert_eq!(svgs, 7 + 4 + 3 + 1);

    let d = "run-01-dmpel";
    assert_eq!(count_class(&read(&format!("{d}/matrix.svg")), "cell"), 6); // 1 + 2 + 3
    let curves = read(&format!("{d}/curves.svg"));
    assert_eq!(count_class(&curves, "curve"), 3);
    assert_eq!(count_class(&curves, "chosen"), 3);
    assert_eq!(count_class(&curves, "report"), 3);
    assert_eq!(count_class(&curves, "held"), 2); // e* = 2, 0, 4: task 2's best is the last epoch
    assert_eq!(count_class(&read(&format!("{d}/activation.svg")), "cell"), 6 * (1 + 2 + 3));
    assert_eq!(count_class(&read(&format!("{d}/routing.svg")), "cell"), 6 * 3 * 3);
    assert_eq!(count_class(&read(&format!("{d}/trajectory.svg")), "line"), 6 * 3);
    assert_eq!(count_class(&read(&format!("{d}/storage.svg")), "bar"), 3 + 3);
    assert_eq!(count_class(&read(&format!("{d}/wall.svg")), "bar"), 3);

    assert_eq!(count_class(&read("run-02-er/storage.svg"), "bar"), 3);
    assert!(!plots.join("run-02-er/activation.svg").exists());
    assert_eq!(count_class(&read("run-03-multitask/matrix.svg"), "cell"), 3);
    let mt_curves = read("run-03-multitask/curves.svg");
    assert_eq!((count_class(&mt_curves, "curve"), count_class(&mt_curves, "held")), (1, 0));
    assert!(mt_curves.contains(">all tasks (multitask)</text>"));

    let stage_svg = read("stages.svg");
    assert_eq!(count_class(&stage_svg, "bar"), 4);
    let (p, e) = (stage_svg.find(">pretrain<").unwrap(), stage_svg.find(">embed<").unwrap());
    assert!(p < e, "stages keep the file's order");

    // Cell values are printed in the heatmap.
    let matrix = read(&format!("{d}/matrix.svg"));
    for v in ["0.70", "0.50", "0.60", "0.80", "0.90"] {
        assert!(matrix.contains(&format!(">{v}</text>")), "{v} missing");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    for link in [
        "plots/run-01-dmpel/matrix.svg",
        "plots/run-01-dmpel/routing.svg",
        "plots/run-01-dmpel/trajectory.svg",
        "plots/stages.svg",
    ] {
        assert!(md.contains(&format!("({link})")), "{link} not linked");
    }
    // the fixture's routing: own experts 1.5 except in the head (0.2, 0.3, 0.4); earlier
    // and later experts 0.2 + 0.1·j
    assert!(
        md.contains(
            "on the task's own expert 1.300, on experts added before it 0.233, on experts added after it 0.367"
        ),
        "{md}"
    );
}

fn expect_field_error(dir: &Path, name: &str, v: &Value, field: &str) -> String {
    let run = write_run(dir, name, v);
    let err = report::write_report(std::slice::from_ref(&run), None, &dir.join(format!("out-{name}"))).unwrap_err();
    let msg = err.to_string();
    match &err {
        ReportError::Field { path, field: f, .. } => {
            assert_eq!(path, &run.join("results.json"));
            assert!(f.contains(field) || msg.contains(field), "{msg}");
        }
        other => panic!("expected a field error, got {other:?}"),
    }
    assert!(msg.contains(&run.join("results.json").display().to_string()), "{msg}");
    assert!(msg.contains(field), "{msg}");
    assert!(!dir.join(format!("out-{name}/report.md")).exists(), "no output on error");
    msg
}

#[test]
fn bad_results_name_the_file_and_the_field() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();

    // without closed-loop evaluation there is neither `matrix` nor `report_episodes`
    let mut v = dmpel_json();
    v.as_object_mut().unwrap().remove("matrix");
    let msg = expect_field_error(dir, "no-matrix", &v, "report_episodes");
    assert!(msg.contains("given, but there is no `matrix`"), "{msg}");
    let mut v = dmpel_json();
    v.as_object_mut().unwrap().remove("report_episodes");
    let msg = expect_field_error(dir, "no-report-episodes", &v, "report_episodes");
    assert!(msg.contains("missing, but `matrix` is given"), "{msg}");

    // each selection source has its own curves and only those
    let mut v = dmpel_json();
    v["selection"].as_object_mut().unwrap().remove("episodes");
    let msg = expect_field_error(dir, "no-episodes", &v, "selection.episodes");
    assert!(msg.contains("missing, but selection.source is \"closed-loop\""), "{msg}");
    let mut v = dmpel_json();
    v["selection"]["source"] = json!("heldout-nll");
    let msg = expect_field_error(dir, "nll-with-success", &v, "selection.success");
    assert!(msg.contains("given, but selection.source is \"heldout-nll\""), "{msg}");
    let mut v = dmpel_json();
    v["selection"]["source"] = json!("last");
    v["selection"].as_object_mut().unwrap().remove("success");
    v["selection"].as_object_mut().unwrap().remove("episodes");
    let msg = expect_field_error(dir, "last-chosen", &v, "selection.chosen[0]");
    assert!(msg.contains("2 but the last epoch is index 4"), "{msg}");
    let mut v = dmpel_json();
    v["selection"]["source"] = json!("heldout-nll");
    v["selection"]["nll"] = v["selection"]["success"].take();
    v["selection"].as_object_mut().unwrap().remove("success");
    v["selection"].as_object_mut().unwrap().remove("episodes");
    // NLL: the earliest LOWEST is chosen (task 0: index 0)
    let msg = expect_field_error(dir, "nll-chosen", &v, "selection.chosen[0]");
    assert!(msg.contains("2 but the earliest lowest of selection.nll[0] is index 0"), "{msg}");

    // the trajectory's task is a position; its suite id must be that position's
    let mut v = dmpel_json();
    v["task_ids"] = json!([4, 7, 9]);
    v["trajectory"]["task_id"] = json!(7);
    let msg = expect_field_error(dir, "trajectory-id", &v, "trajectory.task_id");
    assert!(msg.contains("7 but the task at position 2 has id 9"), "{msg}");

    let mut v = dmpel_json();
    v["matrix"] = json!([[0.7], [0.5], [0.8, 0.7, 0.9]]);
    let msg = expect_field_error(dir, "ragged", &v, "matrix[1]");
    assert!(msg.contains("1 entries, expected 2"), "{msg}");

    let mut v = dmpel_json();
    v["selection"]["success"][1][2] = json!("high");
    expect_field_error(dir, "type", &v, "selection.success[1][2]");

    let mut v = dmpel_json();
    v["selection"]["chosen"] = json!([3, 0, 4]); // index 3 ties index 2: the earliest is 2
    expect_field_error(dir, "chosen", &v, "selection.chosen[0]");

    let mut v = dmpel_json();
    v["matrix"][2][1] = json!(1.5);
    expect_field_error(dir, "range", &v, "matrix[2][1]");

    let mut v = dmpel_json();
    v["activation"][1][4] = json!([0.1, 0.2, 0.3]); // three coefficients, two experts at task 1
    expect_field_error(dir, "activation", &v, "activation[1][4]");

    let mut v = dmpel_json();
    v["routing"][0][2] = json!([0.1, 0.2, 0.3, 0.4]); // four coefficients, three experts after task 2
    expect_field_error(dir, "routing", &v, "routing[0][2]");

    let mut v = dmpel_json();
    v["routing"].as_array_mut().unwrap().pop(); // two tasks' rows for three finished tasks
    expect_field_error(dir, "routing", &v, "routing");

    let mut v = dmpel_json();
    v["trajectory"]["coefficients"][3] = json!(vec![0.5; 17]);
    expect_field_error(dir, "trajectory", &v, "trajectory.coefficients[3]");

    let mut v = dmpel_json();
    v["format"] = json!("dmpel.eval");
    expect_field_error(dir, "format", &v, "format");

    // A missing file names the file.
    let missing = dir.join("nowhere");
    let err = report::write_report(std::slice::from_ref(&missing), None, &dir.join("out-missing")).unwrap_err();
    assert!(matches!(err, ReportError::Read { .. }), "{err:?}");
    assert!(err.to_string().contains(&missing.display().to_string()));

    // A bad stages file names the file and the stage.
    let stages = dir.join("stages.json");
    std::fs::write(&stages, r#"{"pretrain": -3}"#).unwrap();
    let run = write_run(dir, "good", &dmpel_json());
    let err = report::write_report(&[run], Some(&stages), &dir.join("out-stages")).unwrap_err().to_string();
    assert!(err.contains("stages.json") && err.contains("pretrain"), "{err}");
}

#[test]
fn existing_output_is_replaced_atomically() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = three_runs(tmp.path());
    let out = tmp.path().join("out");
    report::write_report(&runs, None, &out).unwrap();
    assert!(out.join("plots/run-03-multitask/matrix.svg").exists());
    std::fs::write(out.join("notes.txt"), "mine").unwrap();

    // Replaced: two runs now; the third run's plots are gone, the user's file stays.
    report::write_report(&runs[..2], None, &out).unwrap();
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(!md.contains("## Run 3"));
    assert!(!out.join("plots/run-03-multitask").exists());
    assert!(out.join("plots/run-02-er/matrix.svg").exists());
    assert_eq!(std::fs::read_to_string(out.join("notes.txt")).unwrap(), "mine");
    let mut names: Vec<String> =
        std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["notes.txt", "plots", "report.md"], "no temporaries left");

    // A failing report (bad input) leaves the previous one as it was.
    let before = std::fs::read(out.join("report.md")).unwrap();
    let mut bad = er_json();
    bad["matrix"] = json!([[0.9], [0.3]]);
    let bad_run = write_run(tmp.path(), "bad", &bad);
    assert!(report::write_report(&[runs[0].clone(), bad_run], None, &out).is_err());
    assert_eq!(std::fs::read(out.join("report.md")).unwrap(), before);
    assert!(out.join("plots/run-02-er/matrix.svg").exists());

    // What the user wrote is never replaced.
    let theirs = tmp.path().join("theirs");
    std::fs::create_dir_all(&theirs).unwrap();
    std::fs::write(theirs.join("report.md"), "# my notes\n").unwrap();
    let err = report::write_report(&runs, None, &theirs).unwrap_err();
    assert!(matches!(err, ReportError::NotOurs { .. }), "{err:?}");
    assert_eq!(std::fs::read_to_string(theirs.join("report.md")).unwrap(), "# my notes\n");
    std::fs::remove_file(theirs.join("report.md")).unwrap();
    std::fs::create_dir_all(theirs.join("plots")).unwrap();
    std::fs::write(theirs.join("plots/figure.png"), "png").unwrap();
    let err = report::write_report(&runs, None, &theirs).unwrap_err();
    assert!(err.to_string().contains("plots"), "{err}");
    assert!(theirs.join("plots/figure.png").exists());
    assert!(!theirs.join("report.md").exists());
}

#[test]
fn partial_runs_and_heldout_selection_are_labelled() {
    let tmp = tempfile::tempdir().unwrap();
    // A run after two of three tasks: per-task arrays have two entries. Selected by
    // held-out NLL: the earliest lowest, e* = 1, 4; no success curves, no episodes.
    let mut v = er_json();
    v["selection"] = json!({"source": "heldout-nll", "epochs": [2, 4, 6, 8, 10],
        "nll": [[2.0, 1.5, 1.7, 1.5, 1.9], [1.0, 0.9, 0.8, 0.7, -0.6]], "chosen": [1, 4]});
    v["matrix"] = json!([[0.9], [0.3, 0.8]]);
    v["params"]["trainable"] = json!([10, 10]);
    v["er_bytes"] = json!([1, 2]);
    let partial = write_run(tmp.path(), "partial", &v);
    let full = write_run(tmp.path(), "dmpel", &dmpel_json());
    let out = tmp.path().join("out");
    report::write_report(&[full, partial], None, &out).unwrap();
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    let rows = table(&md);
    assert_eq!(rows["2"][2], "2 of 3 (partial)");
    // κ = 2 over the finished tasks: NBT = (0.9 − 0.3)/2 = 0.3, Final SR = (0.3 + 0.8)/2 = 0.55;
    // FWT and AUC need closed-loop selection curves.
    assert_eq!(&rows["2"][3..7], ["— †", "0.300", "— †", "0.550"]);
    assert_eq!(rows["2"][7], "10 (—)");
    assert!(md.contains("† selection by held-out NLL or the last epoch"), "{md}");
    assert!(md.contains("NLL on held-out demonstrations (a proxy, not a success rate) (`heldout-nll`)"), "{md}");
    // the NLL at e* per task: 1.5 and −0.6
    assert!(md.contains("| 0 | 0 | pick up the alphabet soup | 4 | 1.500 | 0.900 | 0.300 | 10 |"), "{md}");
    assert!(md.contains("| 1 | 1 | pick up the cream cheese | 10 | -0.600 | 0.800 | 0.800 | 10 |"), "{md}");
    assert!(!out.join("plots/run-02-er/curves.svg").exists(), "no success curves to draw");
    assert!(out.join("plots/run-02-er/matrix.svg").exists());
}

#[test]
fn a_run_without_closed_loop_evaluation_is_reported_without_metrics() {
    let tmp = tempfile::tempdir().unwrap();
    // selection by the last epoch, no evaluator: no matrix, no report episodes
    let mut v = er_json();
    v["selection"] = json!({"source": "last", "epochs": [10], "chosen": [0, 0, 0]});
    let obj = v.as_object_mut().unwrap();
    obj.remove("matrix");
    obj.remove("report_episodes");
    let run = write_run(tmp.path(), "last", &v);
    let loaded = report::load_run(&run).unwrap();
    assert!(loaded.metrics.is_none());
    assert_eq!((loaded.finished, loaded.is_partial()), (3, false));
    let out = tmp.path().join("out");
    report::write_report(&[run], None, &out).unwrap();
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    let rows = table(&md);
    assert_eq!(&rows["1"][3..8], ["—", "—", "—", "—", "— (—)"], "{md}");
    assert!(md.contains("none: the last epoch is kept (`last`)"), "{md}");
    assert!(md.contains("- report set: not evaluated"), "{md}");
    assert!(md.contains("Runs without a closed-loop evaluator"), "{md}");
    assert!(!out.join("plots/run-01-er/matrix.svg").exists());
    assert!(out.join("plots/run-01-er/wall.svg").exists());
    // the finished tasks come from the per-task arrays: two of three is a partial run
    let mut v2 = v.clone();
    v2["params"]["trainable"] = json!([10, 10]);
    v2["selection"]["chosen"] = json!([0, 0]);
    v2["er_bytes"] = json!([1, 2]);
    let partial = report::load_run(&write_run(tmp.path(), "last-partial", &v2)).unwrap();
    assert_eq!((partial.finished, partial.is_partial()), (2, true));
}

#[test]
fn results_round_trip_through_serde() {
    let results: Results = serde_json::from_value(dmpel_json()).unwrap();
    let again: Results = serde_json::from_str(&serde_json::to_string(&results).unwrap()).unwrap();
    assert_eq!(results, again);
    // A baseline's optional fields stay absent when written.
    let er: Results = serde_json::from_value(er_json()).unwrap();
    let text = serde_json::to_string(&er).unwrap();
    assert!(!text.contains("activation") && !text.contains("replay_bytes") && text.contains("er_bytes"));
    assert_eq!(er.wall_s.0[1], ("task-01".to_string(), 118.25));
}

#[test]
fn report_files_and_folders_get_the_ordinary_mode() {
    use std::os::unix::fs::PermissionsExt;
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let umask = status.lines().find_map(|l| l.strip_prefix("Umask:")).unwrap().trim();
    let umask = u32::from_str_radix(umask, 8).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let runs = three_runs(tmp.path());
    let out = tmp.path().join("out");
    // A killed report run's temporaries, removed by the next run.
    std::fs::create_dir_all(out.join(".plots.tmp-dead01")).unwrap();
    std::fs::write(out.join(".plots.tmp-dead01/matrix.svg"), "partial").unwrap();
    std::fs::write(out.join(".report.md.tmp-dead02"), "partial").unwrap();
    report::write_report(&runs, None, &out).unwrap();
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o7777;
    assert_eq!(mode(&out.join("report.md")), 0o666 & !umask);
    assert_eq!(mode(&out.join("plots")), 0o777 & !umask);
    assert_eq!(mode(&out.join("plots/run-01-dmpel")), 0o777 & !umask);
    assert_eq!(mode(&out.join("plots/run-03-multitask/matrix.svg")), 0o666 & !umask);
    let mut names: Vec<String> =
        std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["plots", "report.md"], "temporaries left");
}
