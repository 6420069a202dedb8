//! `--segment track`: the step keeps the target's SAM2.1 video memory — in one process
//! (`Policy`), across `lastmeter step --state FILE` processes with the same results, and
//! refuses what does not fit (no video checkpoint, a state of another prompt, `--state`
//! without tracking).

use crate::common;

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use lastmeter::pipeline::{Policy, PolicyConfig, Segment, ViewSet};
use serde_json::Value;

fn e2e() -> PathBuf {
    common::fixture_root("e2e")
}

/// A weights directory: the e2e fixture's DINOv2, OWLv2 and decoder, and a SAM2.1 video
/// checkpoint of the sam2_video fixture.
fn weights(tmp: &Path) -> PathBuf {
    let dst = tmp.join("weights");
    for model in ["dinov2", "owlv2", "decoder"] {
        common::copy_dir(&e2e().join("weights").join(model), &dst.join(model));
    }
    common::copy_dir(&common::fixture_root("sam2_video").join("hiera4_s128_t8_h1").join("checkpoint"), &dst.join("sam2"));
    dst
}

fn views(set: &str) -> PathBuf {
    e2e().join("views").join(set)
}

const SEQUENCE: [&str; 4] = ["moved", "rescaled", "moved", "goal"];

fn step_cli(weights: &Path, current: &str, extra: &[&str]) -> (bool, Value, String) {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter"));
    cmd.arg("step").arg("--weights").arg(weights).arg("--goal").arg(views("goal")).arg("--current").arg(views(current));
    cmd.args(["--prompt", "cat"]).args(extra);
    let o = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    let json = serde_json::from_str(stdout.trim()).unwrap_or(Value::Null);
    (o.status.success(), json, String::from_utf8_lossy(&o.stderr).into_owned())
}

/// The same episode in one process and as one `step --state` process per step: the same
/// masks, boxes, logits and actions, and the memory grows as the steps go.
#[test]
fn tracking_state_carries_across_step_processes() {
    let tmp = common::tempdir();
    let w = weights(tmp.path());
    let device = Device::flex();
    let config = PolicyConfig { segment: Segment::Track { redetect_every: 0 }, ..PolicyConfig::default() };
    let mut policy = Policy::load(&w, &device, config).unwrap();
    policy.set_goal(&ViewSet::from_dir(views("goal")).unwrap(), "cat").unwrap();
    let state = tmp.path().join("state.safetensors");
    let state_arg = state.to_str().unwrap();
    let mut tracked = 0;
    for (i, set) in SEQUENCE.iter().enumerate() {
        let want = policy.step(&ViewSet::from_dir(views(set)).unwrap()).unwrap().to_json();
        let (ok, got, stderr) = step_cli(&w, set, &["--segment", "track", "--state", state_arg]);
        assert!(ok, "step {i}: {stderr}");
        for key in ["action", "box", "mask_pixels", "tracked", "detection"] {
            assert_eq!(got[key], want[key], "step {i} ({set}): {key}");
        }
        let flat = |v: &Value| v.as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap())).collect::<Vec<_>>();
        let worst = flat(&got["logits"]).iter().zip(flat(&want["logits"])).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(worst <= 1e-5, "step {i}: logits {} vs {}", got["logits"], want["logits"]);
        assert_eq!(got["tracking"], want["tracking"], "step {i}: tracking");
        assert!(got["tracking"]["memory_bytes"].as_u64().unwrap() > 0, "step {i}: {}", got["tracking"]);
        tracked += usize::from(got["tracked"] == true);
        eprintln!("step {i} ({set}): tracked {} tracking {}", got["tracked"], got["tracking"]);
    }
    assert!(state.is_file());
    assert!(tracked > 0, "no step of the episode was tracked");
}

/// Misuse is one clear error: a state of another prompt, `--state` while detecting, and
/// tracking with an image-only SAM2 checkpoint.
#[test]
fn tracking_misuse_is_a_clear_error() {
    let tmp = common::tempdir();
    let w = weights(tmp.path());
    let state = tmp.path().join("state.safetensors");
    let s = state.to_str().unwrap();
    let (ok, _, stderr) = step_cli(&w, "moved", &["--state", s]);
    assert!(!ok && stderr.contains("--segment track"), "{stderr}");
    let (ok, _, stderr) = step_cli(&w, "moved", &["--segment", "track", "--state", s]);
    assert!(ok, "{stderr}");
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter"));
    cmd.arg("step").arg("--weights").arg(&w).arg("--goal").arg(views("goal")).arg("--current").arg(views("moved"));
    let o = cmd.args(["--prompt", "dog", "--segment", "track", "--state", s]).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("prompt") && stderr.contains("cat."), "{stderr}");
    std::fs::write(&state, b"not a state").unwrap();
    let (ok, _, stderr) = step_cli(&w, "moved", &["--segment", "track", "--state", s]);
    assert!(!ok && stderr.contains("state.safetensors"), "{stderr}");
    let (ok, _, stderr) = step_cli(&e2e().join("weights"), "moved", &["--segment", "track"]);
    assert!(!ok && stderr.contains("video"), "{stderr}");
}

/// `sim rollout --perception models --segment track`: the session lasts each episode, and the
/// record says how the masks were found.
#[test]
fn simulator_rollouts_track() {
    let tmp = common::tempdir();
    let w = weights(tmp.path());
    let out = tmp.path().join("rollout");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter"))
        .args(["sim", "rollout", "--weights", w.to_str().unwrap(), "--perception", "models", "--segment", "track", "--redetect-every", "2"])
        .args(["--out", out.to_str().unwrap(), "--starts", "1:0:0;1:50:-45", "--max-steps", "3", "--tau-com", "40"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: Value = serde_json::from_str(&std::fs::read_to_string(out.join("rollouts.json")).unwrap()).unwrap();
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["perception"], "models");
    assert_eq!(v["segment"], serde_json::json!({"track": {"redetect_every": 2}}));
}
