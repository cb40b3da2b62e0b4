//! What every output file gets (`src/atomic.rs`): the mode of an ordinary file (0666
//! minus the umask), whichever command wrote it; and temporaries: a rerun removes those
//! of a killed run, never one a live process holds.
#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

mod common;

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use dmpel::learn::ewc::Ewc;
use dmpel::learn::replay::ReplayBuffer;

fn umask() -> u32 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("Umask:")).unwrap();
    u32::from_str_radix(line.split_whitespace().nth(1).unwrap(), 8).unwrap()
}

fn mode(p: &Path) -> u32 {
    std::fs::metadata(p).unwrap().permissions().mode() & 0o7777
}

/// dmpel-data under a given umask (through the shell, which sets it for the child).
fn run_umask(mask: &str, args: &[&str]) -> std::process::Output {
    no_file_locking();
    let mut cmd = vec![format!("umask {mask}; exec \"$0\" \"$@\""), bin().display().to_string()];
    cmd.extend(args.iter().map(|a| a.to_string()));
    Command::new("sh").arg("-c").args(&cmd).env("HDF5_USE_FILE_LOCKING", "FALSE").output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn prepared_and_exported_files_get_the_mode_the_umask_gives() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join(format!("{}_demo.hdf5", task_name()));
    libero_fixture(2, 8, 8).write(&src);
    for (mask, want) in [("027", 0o640), ("002", 0o664)] {
        let out = tmp.path().join(format!("prepared-{mask}"));
        let o = run_umask(mask, &["convert", s(&src), "-o", s(&out)]);
        assert!(o.status.success(), "{}", stderr(&o));
        let prepared = out.join(format!("{}_demo.mcap", task_name()));
        assert_eq!(mode(&prepared), want, "prepared file under umask {mask}");
        let back = tmp.path().join(format!("back-{mask}"));
        let o = run_umask(mask, &["export", s(&prepared), "-o", s(&back)]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(mode(&back.join(src.file_name().unwrap())), want, "export under umask {mask}");
        assert_eq!(entries(&back).len(), 1, "export left {:?}", entries(&back));
    }
}

#[test]
fn replay_buffers_and_ewc_state_get_the_ordinary_mode() {
    let tmp = tempfile::tempdir().unwrap();
    let mut b = ReplayBuffer::new(2, 3);
    b.push(0, &[0.5, -1.0, 2.0], &[0.0, 0.7, 0.3, 0.0], 2).unwrap();
    let replay = tmp.path().join("task-00.replay.mcap");
    b.write(&replay).unwrap();
    assert_eq!(mode(&replay), 0o666 & !umask());
    let ewc = tmp.path().join("ewc.safetensors");
    Ewc::new(0.9, 5e4).save(&ewc).unwrap();
    assert_eq!(mode(&ewc), 0o666 & !umask());
    assert_eq!(entries(tmp.path()), ["ewc.safetensors", "task-00.replay.mcap"]);
}

/// Waits until `dir` holds a non-empty convert temporary; its path.
fn wait_for_temporary(dir: &Path, child: &mut std::process::Child) -> PathBuf {
    let t0 = Instant::now();
    loop {
        let found = std::fs::read_dir(dir).ok().into_iter().flatten().flatten().map(|e| e.path()).find(|p| {
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            name.starts_with(".dmpel-convert-") && std::fs::metadata(p).is_ok_and(|m| m.len() > 0)
        });
        if let Some(p) = found {
            return p;
        }
        assert!(child.try_wait().unwrap().is_none(), "convert ended before a temporary was seen");
        assert!(t0.elapsed() < Duration::from_secs(120), "no temporary appeared");
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn a_rerun_removes_a_killed_runs_temporaries_and_keeps_a_live_writers() {
    no_file_locking();
    let tmp = tempfile::tempdir().unwrap();
    let demos = tmp.path().join("demos");
    std::fs::create_dir_all(&demos).unwrap();
    for k in 0..3 {
        libero_fixture(6, 40, 96).write(&demos.join(format!("task_{k}_demo.hdf5")));
    }
    let out = tmp.path().join("prepared");
    // A clean conversion, for comparison.
    let clean = tmp.path().join("clean");
    let o = run(&["convert", s(&demos), "-o", s(&clean), "--jobs", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));

    // kill -9 in the middle of a conversion leaves its temporary.
    let mut child = Command::new(bin())
        .args(["convert", s(&demos), "-o", s(&out), "--jobs", "1"])
        .env("HDF5_USE_FILE_LOCKING", "FALSE")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let dead = wait_for_temporary(&out, &mut child);
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(dead.exists(), "the killed run's temporary is gone before the rerun");

    // A live writer's temporary: `flock` holds the lock as a writer does.
    let live = out.join(".dmpel-convert-LIVE01.mcap.tmp");
    std::fs::write(&live, b"being written by another process").unwrap();
    let mut holder = Command::new("flock").arg("-x").arg(&live).args(["sleep", "600"]).spawn().unwrap();
    let t0 = Instant::now();
    while Command::new("flock").args(["-n", "-x"]).arg(&live).arg("true").status().unwrap().success() {
        assert!(t0.elapsed() < Duration::from_secs(10), "flock did not take the lock");
        std::thread::sleep(Duration::from_millis(10));
    }

    let o = run(&["convert", s(&demos), "-o", s(&out), "--jobs", "1"]);
    holder.kill().unwrap();
    holder.wait().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!dead.exists(), "the killed run's temporary was left: {:?}", entries(&out));
    assert!(live.exists(), "the live writer's temporary was removed");
    let mut want: Vec<String> = (0..3).map(|k| format!("task_{k}_demo.mcap")).collect();
    want.insert(0, ".dmpel-convert-LIVE01.mcap.tmp".into());
    assert_eq!(entries(&out), want);
    for k in 0..3 {
        let name = format!("task_{k}_demo.mcap");
        assert!(std::fs::read(out.join(&name)).unwrap() == std::fs::read(clean.join(&name)).unwrap(), "{name} differs");
    }
}
