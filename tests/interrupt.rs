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
    let mut kills = 0;
    for attempt in 0..40 {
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
        // Whatever checkpoint is on disk must be readable.
        if dir.join("last.safetensors").exists() {
            Checkpoint::load(&dir.join("last.safetensors"), &Config::default()).unwrap_or_else(
                |e| panic!("attempt {attempt}: unreadable checkpoint after a kill: {e:#}"),
            );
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
