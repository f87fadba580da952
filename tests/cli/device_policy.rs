//! The device policy every command shares, on a machine whose only adapter is software (Mesa
//! lavapipe): `--device gpu` alone falls back to the CPU backend with a notice, `--adapter`
//! (a name substring or an index into `lanegcn info`'s list) uses the adapter, a name that
//! matches nothing is an error listing the adapters, and adapter probing prints no display
//! server errors.

use crate::common::adapter;
use lanegcn::config::{Config, ModelConfig};
use lanegcn::model::checkpoint::{Checkpoint, Progress};
use lanegcn::model::ParamSet;
use std::path::{Path, PathBuf};
use std::process::Command;

/// A scratch folder, removed when the test ends (passed or not).
struct Tmp(PathBuf);

impl std::ops::Deref for Tmp {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Tmp {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn tmp(name: &str) -> Tmp {
    let d = std::env::temp_dir().join(format!("lanegcn-test-dev-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    Tmp(d)
}

/// Run the CLI as on a headless machine with no adapter preference; (success, stdout, stderr).
fn cli(args: &[&str], env: &[(&str, &str)]) -> (bool, String, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lanegcn"));
    for k in [
        "WGPU_ADAPTER_NAME",
        "WGPU_BACKEND",
        "XDG_RUNTIME_DIR",
        "WAYLAND_DISPLAY",
        "DISPLAY",
        "NODEVICE_SELECT",
    ] {
        c.env_remove(k);
    }
    c.envs(env.iter().copied());
    let o = c.args(args).output().unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

/// A tiny model with the synthetic world's horizons, saved as a checkpoint.
fn tiny_checkpoint(dir: &Path) -> PathBuf {
    let mut cfg = Config {
        model: ModelConfig::tiny(),
        ..Default::default()
    };
    cfg.model.obs_steps = 20;
    cfg.model.pred_steps = 30;
    let p = dir.join("tiny.safetensors");
    Checkpoint {
        params: ParamSet::init(&cfg.model, 3),
        m: Vec::new(),
        v: Vec::new(),
        progress: Progress::default(),
        config: cfg,
    }
    .save(&p)
    .unwrap();
    p
}

/// `predict` of 2 synthetic scenarios with the given device options.
fn predict(dir: &Path, device: &[&str]) -> (bool, String, String) {
    let ck = tiny_checkpoint(dir);
    let out = dir.join("p.json");
    let mut args = vec![
        "predict",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--data",
        "synthetic:2:1",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(device);
    let r = cli(&args, &[]);
    if r.0 {
        assert!(out.exists());
    }
    r
}

#[test]
fn info_lists_indexed_adapters_without_display_errors() {
    let (ok, out, err) = cli(&["info"], &[]);
    assert!(ok, "{err}");
    assert!(out.contains("adapter 0: "), "{out}");
    assert!(out.contains("--device gpu: "), "{out}");
    assert!(!err.contains("XDG_RUNTIME_DIR"), "{err}");
    assert!(!err.contains("error"), "{err}");
}

#[test]
fn gl_adapters_only_when_asked() {
    let (ok, out, err) = cli(&["info"], &[]);
    assert!(ok, "{err}");
    assert!(
        !out.contains("| Gl |"),
        "GL probed without WGPU_BACKEND: {out}"
    );
    let (ok, out, err) = cli(&["info"], &[("WGPU_BACKEND", "gl")]);
    assert!(ok, "{err}");
    // Every adapter listed is a GL one (a machine may have none).
    for l in out.lines().filter(|l| l.starts_with("adapter ")) {
        assert!(l.contains("| Gl |"), "{l}");
    }
}

#[test]
fn unknown_adapter_is_an_error_listing_the_adapters() {
    let dir = tmp("unknown");
    for cmd in [
        vec!["bench", "--device", "gpu", "--adapter", "no-such-gpu"],
        vec!["train", "--device", "gpu", "--adapter", "no-such-gpu"],
        vec!["bench", "--device", "gpu", "--adapter", "99"],
    ] {
        let mut args = cmd.clone();
        let out = dir.join("run");
        if cmd[0] == "train" {
            args.extend(["--out", out.to_str().unwrap()]);
        }
        let (ok, _, err) = cli(&args, &[]);
        assert!(!ok, "{cmd:?} succeeded: {err}");
        assert!(err.contains("no adapter matches"), "{err}");
        assert!(err.contains("  0: "), "the error lists the adapters: {err}");
        assert!(!err.contains("CPU backend"), "no silent fallback: {err}");
    }
}

#[test]
fn an_invalid_memory_variable_is_refused_naming_it() {
    let args = ["predict", "--data", "synthetic:2:1", "--out", "unused.json"];
    let (ok, _, err) = cli(&args, &[("LANEGCN_GPU_MEMORY", "lots")]);
    assert!(!ok, "{err}");
    assert!(
        err.contains("LANEGCN_GPU_MEMORY=lots") && err.contains("not a size like 6G"),
        "{err}"
    );
    // On the command line the option alone is named.
    let (ok, _, err) = cli(&[&args[..], &["--gpu-memory", "lots"]].concat(), &[]);
    assert!(!ok && err.contains("--gpu-memory"), "{err}");
    assert!(!err.contains("LANEGCN_GPU_MEMORY="), "{err}");
}

#[test]
fn software_adapter_alone_means_the_cpu_backend_with_a_notice() {
    let dir = tmp("fallback");
    let (ok, _, err) = predict(&dir, &["--device", "gpu"]);
    assert!(ok, "{err}");
    assert!(
        err.contains("only a software adapter") && err.contains("CPU backend"),
        "{err}"
    );
    assert!(!err.contains("adapter: "), "no device was opened: {err}");
}

#[test]
fn named_or_indexed_software_adapter_runs_the_gpu_backend() {
    let dir = tmp("named");
    for sel in ["llvmpipe", "0"] {
        let (ok, _, err) = predict(&dir, &["--device", "gpu", "--adapter", sel]);
        assert!(ok, "{err}");
        assert!(err.contains("adapter: llvmpipe"), "--adapter {sel}: {err}");
        assert!(!err.contains("CPU backend"), "--adapter {sel}: {err}");
    }
}

#[test]
fn the_library_policy_picks_by_index_pci_bus_id_or_name_and_refuses_software_unless_named() {
    use lanegcn::device::{choose, choose_for_rank, Choice, Software};
    let list = [
        adapter("NVIDIA GeForce RTX 4090", "0000:01:00.0", false),
        adapter("NVIDIA GeForce RTX 4090", "0000:02:00.0", false),
        adapter("llvmpipe (LLVM 15.0.7, 256 bits)", "", true),
    ];
    let pick = |want: Option<&str>, sw| match choose(&list, want, sw).unwrap() {
        Choice::Adapter(i) => i,
        Choice::OnlySoftware(a) => panic!("refused {}", a.name),
    };
    assert_eq!(pick(None, Software::Refuse), 0);
    assert_eq!(pick(Some("2"), Software::Refuse), 2);
    assert_eq!(pick(Some("0000:02:00.0"), Software::Refuse), 1);
    assert_eq!(pick(Some("LLVMpipe"), Software::Refuse), 2);
    let err = choose(&list, Some("radeon"), Software::Allow)
        .unwrap_err()
        .to_string();
    assert!(err.contains("no adapter matches `radeon`"), "{err}");
    assert!(
        err.contains("PCI 0000:02:00.0"),
        "the list shows bus ids: {err}"
    );
    // Only a software adapter: refused unless allowed or named.
    let sw = [adapter("llvmpipe", "", true)];
    assert!(matches!(
        choose(&sw, None, Software::Refuse).unwrap(),
        Choice::OnlySoftware(_)
    ));
    assert!(matches!(
        choose(&sw, None, Software::Allow).unwrap(),
        Choice::Adapter(0)
    ));
    assert!(choose(&[], None, Software::Allow).is_err());
    // Ranks: the i-th hardware adapter, a named software one counts, indices refused.
    assert_eq!(choose_for_rank(&list, None, 1).unwrap(), Some(1));
    assert!(choose_for_rank(&list, None, 2).is_err());
    assert_eq!(choose_for_rank(&list, Some("llvm"), 0).unwrap(), Some(2));
    assert_eq!(choose_for_rank(&sw, None, 0).unwrap(), None);
    assert!(choose_for_rank(&list, Some("1"), 0).is_err());
}

#[test]
fn info_estimates_the_memory_of_a_training_step() {
    let (ok, out, err) = cli(&["info", "--batch-size", "4", "--memory", "2G"], &[]);
    assert!(ok, "{err}");
    for part in [
        "GPU memory of a training step at batch 4",
        "AV1-sized synthetic scenes",
        "parameters, gradients and Adam state:",
        "live tensors at their peak:",
        "expected pool peak:",
        "within 2048.0 MiB: a batch of about",
    ] {
        assert!(out.contains(part), "lacks `{part}`: {out}");
    }
    let (ok, _, err) = cli(&["info", "--memory", "2G"], &[]);
    assert!(!ok && err.contains("--batch-size"), "{err}");
    let (ok, _, err) = cli(
        &["info", "--batch-size", "2", "--data", "av1:/no/such/dir"],
        &[],
    );
    assert!(!ok && err.contains("/no/such/dir"), "{err}");
}
