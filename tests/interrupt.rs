//! Interruption: a training run killed (SIGKILL) at random points — including during
//! checkpoint writes — and resumed each time ends with the same parameters as an
//! uninterrupted run, and no checkpoint on disk is ever unreadable.

use lanegcn::checkpoint::Checkpoint;
use lanegcn::config::Config;
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const CONFIG: &str = r#"
[model]
channels = 8
actor_widths = [4, 6, 8]
num_scales = 2
num_lane_blocks = 1
num_att_blocks = 1
"#;

fn train_cmd(dir: &Path, cfg: &Path, resume: bool) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lanegcn"));
    c.args([
        "train",
        "--device",
        "cpu",
        "--data",
        "synthetic",
        "--scenarios",
        "24",
        "--val",
        "synthetic:8:5",
    ])
    .args([
        "--epochs",
        "3",
        "--batch-size",
        "4",
        "--checkpoint-every",
        "1",
        "--seed",
        "3",
    ])
    .arg("--config")
    .arg(cfg)
    .arg("--out")
    .arg(dir)
    .stdout(std::process::Stdio::null())
    .stderr(std::process::Stdio::null());
    if resume {
        c.arg("--resume").arg(dir.join("last.safetensors"));
    } else {
        // A run killed before its first checkpoint is started again over its files.
        c.arg("--overwrite");
    }
    c
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lanegcn-int-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn killed_and_resumed_run_equals_an_uninterrupted_one() {
    let base = tmp("cfg");
    let cfg_path = base.join("tiny.toml");
    std::fs::write(&cfg_path, CONFIG).unwrap();

    let full = tmp("full");
    let st = train_cmd(&full, &cfg_path, false).status().unwrap();
    assert!(st.success());
    let t_full = {
        // Time an uninterrupted run to choose kill points inside it.
        let d = tmp("timing");
        let t = Instant::now();
        assert!(train_cmd(&d, &cfg_path, false).status().unwrap().success());
        let _ = std::fs::remove_dir_all(d);
        t.elapsed()
    };

    let dir = tmp("killed");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut kills, mut starts, mut checked) = (0, 0, 0);
    for attempt in 0..40 {
        starts += 1;
        let resume = dir.join("last.safetensors").exists();
        let mut child = train_cmd(&dir, &cfg_path, resume).spawn().unwrap();
        let wait = Duration::from_secs_f64(t_full.as_secs_f64() * rng.gen_range(0.05..0.6));
        let t = Instant::now();
        let mut finished = None;
        while t.elapsed() < wait {
            if let Some(s) = child.try_wait().unwrap() {
                finished = Some(s);
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        match finished {
            Some(s) => {
                assert!(s.success(), "attempt {attempt}: training failed");
                break;
            }
            None => {
                child.kill().unwrap();
                child.wait().unwrap();
                kills += 1;
            }
        }
        // No temp file of a dead run survives the next start; whatever checkpoint is on
        // disk must be readable.
        if dir.join("last.safetensors").exists() {
            Checkpoint::load(&dir.join("last.safetensors"), &Config::default()).unwrap_or_else(
                |e| panic!("attempt {attempt}: unreadable checkpoint after a kill: {e:#}"),
            );
            checked += 1;
        }
    }
    assert!(
        kills >= 2,
        "the run should have been interrupted a few times ({kills})"
    );
    let a = Checkpoint::load(&full.join("last.safetensors"), &Config::default()).unwrap();
    let b = Checkpoint::load(&dir.join("last.safetensors"), &Config::default()).unwrap();
    assert_eq!(a.progress.step, b.progress.step);
    for (i, (x, y)) in a.params.values.iter().zip(&b.params.values).enumerate() {
        assert!(
            x == y,
            "parameter {} differs after {kills} interruptions",
            a.params.names[i]
        );
    }
    // The figures of the loop (docs/results.md, Reliability).
    eprintln!(
        "interrupt: {kills} SIGKILLs survived in {starts} starts (uninterrupted run {:.1} s); \
         {checked} checkpoints read back after a kill, all readable; the resumed run's {} \
         parameter tensors at step {} equal the uninterrupted run's bit for bit",
        t_full.as_secs_f64(),
        b.params.values.len(),
        b.progress.step
    );
    for d in [base, full, dir] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn atomic_write_keeps_the_old_file_when_the_write_fails() {
    let d = tmp("atomic");
    let p = d.join("ck.safetensors");
    lanegcn::files::write_atomic(&p, b"old").unwrap();
    // Make the temp path a directory so creating the temp file fails mid-way.
    let tmp_path = d.join(format!(".ck.safetensors.tmp{}", std::process::id()));
    std::fs::create_dir_all(&tmp_path).unwrap();
    assert!(lanegcn::files::write_atomic(&p, b"new").is_err());
    assert_eq!(std::fs::read(&p).unwrap(), b"old");
    std::fs::remove_dir_all(&tmp_path).unwrap();
    lanegcn::files::write_atomic(&p, b"new").unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), b"new");
    let leftovers: Vec<_> = std::fs::read_dir(&d)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "no temp file is left behind");
    let _ = std::fs::remove_dir_all(d);
}

/// Temp files (`.NAME.tmpPID`) in `d`.
fn temp_files(d: &Path) -> Vec<String> {
    std::fs::read_dir(d)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp"))
        .collect()
}

#[test]
fn a_failed_rename_removes_the_temp_file() {
    let d = tmp("rename");
    // A non-empty directory under the target name: the rename fails after the write.
    let p = d.join("ck.safetensors");
    std::fs::create_dir_all(p.join("x")).unwrap();
    let e = lanegcn::files::write_atomic(&p, &[7u8; 4096]).unwrap_err();
    assert!(format!("{e:#}").contains("ck.safetensors"), "{e:#}");
    assert!(
        temp_files(&d).is_empty(),
        "temp file left: {:?}",
        temp_files(&d)
    );
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn a_full_disk_leaves_nothing_partial() {
    let d = tmp("full-disk");
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=1m", "tmpfs"])
        .arg(&d)
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        eprintln!("skipped: mounting a 1 MiB tmpfs needs root (mount -t tmpfs failed)");
        let _ = std::fs::remove_dir_all(d);
        return;
    }
    let p = d.join("last.safetensors");
    lanegcn::files::write_atomic(&p, b"old").unwrap();
    let e = lanegcn::files::write_atomic(&p, &vec![1u8; 2 << 20]).unwrap_err();
    let msg = format!("{e:#}");
    let left = temp_files(&d);
    let old = std::fs::read(&p).unwrap();
    let _ = Command::new("umount").arg(&d).status();
    let _ = std::fs::remove_dir_all(&d);
    assert!(msg.contains("last.safetensors was not written"), "{msg}");
    assert!(left.is_empty(), "partial temp file left: {left:?}");
    assert_eq!(old, b"old");
}
