//! `--precision f16`: f16 weights and activations on a GPU device, LayerNorm and
//! the other range-bound ops in f32 (`nn::half`). Each run is its own `lastmeter` process:
//! burn fixes a device's dtypes once per process, and this test binary's other wgpu tests
//! run f32 on the same device.
//!
//! Bars, against PyTorch's f32 outputs (the fixtures): every model's outputs within the f16
//! bars below (docs/DESIGN.md's relative error; measured worst on lavapipe in the note), and on
//! every end-to-end case the f32 decisions: the same action, classes, aux stop and stop,
//! boxes within 2 px, masks with IoU >= 0.98 against PyTorch's.

use std::path::Path;
use std::process::Command;

use crate::common;

/// The CPU keeps f32: a clear error, not a silent f32 run.
#[test]
fn f16_on_the_cpu_is_refused() {
    let case = common::fixture_root("decoder").join("p8_embed32");
    let tmp = common::tempdir();
    let (ok, stderr, out) =
        common::infer_cli_with("decoder", &case.join("checkpoint"), &case.join("inputs.safetensors"), tmp.path(), &["--precision", "f16"]);
    assert!(!ok, "f16 on the CPU ran: {stderr}");
    assert!(stderr.contains("--precision f16 runs on GPU devices") && stderr.contains("--device cpu"), "{stderr}");
    assert!(!out, "a refused run left an output");
}

/// `lastmeter compare`: the error of a file against itself is 0, a changed tensor is found and
/// named, and `--tol` decides the exit status.
#[test]
fn compare_names_the_worst_tensor() {
    use lastmeter::checkpoint::{HostTensor, TensorFile, write_safetensors};
    let expected = common::fixture_root("decoder").join("real_seeded").join("expected.safetensors");
    let compare = |got: &Path, tol: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_lastmeter")).arg("compare").arg(got).arg(&expected).args(["--tol", tol]).output().unwrap();
        let json: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap_or(serde_json::Value::Null);
        (o.status.success(), json, String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (ok, json, stderr) = compare(&expected, "0");
    assert!(ok, "{stderr}");
    assert_eq!(json["max_rel_err"], 0.0, "{json}");

    let tmp = common::tempdir();
    let changed = tmp.path().join("changed.safetensors");
    let mut f = TensorFile::open(&expected).unwrap();
    let mut tensors = Vec::new();
    for key in f.remaining() {
        let t = f.take(&key, &[]).unwrap();
        let mut v = t.to_f32().unwrap();
        if key == "logits" {
            v[0] += 0.5;
        }
        tensors.push((key, HostTensor::f32(t.shape, v)));
    }
    write_safetensors(&changed, &tensors).unwrap();
    let (ok, json, stderr) = compare(&changed, "1e-3");
    assert!(!ok, "a 0.5 change passed 1e-3: {json}");
    assert!(json["rel_err"]["logits"].as_f64().unwrap() > 1e-3, "{json}");
    assert_eq!(json["rel_err"]["score_matrix"], 0.0, "{json}");
    assert!(stderr.contains("changed.safetensors"), "{stderr}");
}

/// The f16 bar of each model (relative error against PyTorch f32).
#[cfg(feature = "wgpu")]
fn f16_bar(model: &str) -> f32 {
    match model {
        "dinov2" | "decoder" => 5e-3,
        _ => 1e-2,
    }
}

/// Whether the wgpu adapter runs f16 (`lastmeter devices`); without one, or without f16
/// shaders, the f16 tests skip loudly, unless LASTMETER_REQUIRE_WGPU=1 (CI, where lavapipe
/// has f16 shaders): then both fail.
#[cfg(feature = "wgpu")]
pub fn wgpu_f16() -> bool {
    if common::wgpu_device().is_none() {
        return false;
    }
    let o = Command::new(env!("CARGO_BIN_EXE_lastmeter")).arg("devices").output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let line = stdout.lines().find(|l| l.contains("\"device\":\"wgpu\"")).unwrap_or_else(|| panic!("devices lists no wgpu: {stdout}"));
    let f16 = line.contains("\"f16\":true");
    assert!(f16 || std::env::var("LASTMETER_REQUIRE_WGPU").as_deref() != Ok("1"), "LASTMETER_REQUIRE_WGPU=1, but no f16 shaders: {line}");
    if !f16 {
        eprintln!("skipped: the wgpu adapter has no f16 shaders ({line})");
    }
    f16
}

#[cfg(feature = "wgpu")]
#[test]
fn f16_models_near_pytorch_f32() {
    if !wgpu_f16() {
        return;
    }
    for model in ["dinov2", "owlv2", "sam2", "decoder"] {
        // Cases with a checkpoint and inputs (decoder/real_seeded builds its weights in-process).
        for case in common::cases(model).into_iter().filter(|c| c.join("checkpoint").is_dir()) {
            let tmp = common::tempdir();
            let f16 = ["--device", "wgpu", "--precision", "f16"];
            let (ok, stderr, _) = common::infer_cli_with(model, &case.join("checkpoint"), &case.join("inputs.safetensors"), tmp.path(), &f16);
            assert!(ok, "{}: {stderr}", case.display());
            let bar = f16_bar(model);
            let out = tmp.path().join("out.safetensors");
            for (key, err) in lastmeter::infer::compare(&out, &case.join("expected.safetensors")).unwrap() {
                eprintln!("f16 {model} {} {key}: max rel err {err:.3e} (bar {bar:e})", case.file_name().unwrap().to_string_lossy());
                assert!(err <= bar, "f16 {}: {key} rel err {err:e} > {bar:e}", case.display());
            }
        }
    }
}

/// `lastmeter devices`: one JSON line per device name of this build; a GPU line says which
/// adapter it selected and whether it runs f16, or why there is none.
#[test]
fn devices_reports_every_device_of_the_build() {
    let o = Command::new(env!("CARGO_BIN_EXE_lastmeter")).arg("devices").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8(o.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}"))).collect();
    let names: Vec<&str> = lines.iter().map(|l| l["device"].as_str().unwrap()).collect();
    assert_eq!(names, lastmeter::device::available(), "{lines:?}");
    for l in &lines {
        if l["gpu"] == true {
            assert!(l.get("selected").is_some() != l.get("error").is_some(), "a GPU line has a selected adapter or an error: {l}");
            assert!(l.get("selected").is_none() || l["f16"].is_boolean(), "{l}");
        } else {
            assert!(l["threads"].as_u64().unwrap() >= 1, "{l}");
        }
    }
}

/// `lastmeter bench` takes several cases and prints one JSON line each, with the warm-up
/// times kept (the first holds a GPU's shader compilation and autotune); `--alternate` holds
/// them all and times them in turn, with the same line per case.
#[test]
fn bench_runs_several_cases_in_one_process() {
    for alternate in [false, true] {
        let mut args = vec!["bench", "decoder", "owlv2-text", "--runs", "2", "--warmup", "1", "--threads", "1"];
        if alternate {
            args.push("--alternate");
        }
        let o = Command::new(env!("CARGO_BIN_EXE_lastmeter")).args(&args).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let lines: Vec<serde_json::Value> = String::from_utf8(o.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 2, "{lines:?}");
        for (l, case) in lines.iter().zip(["decoder", "owlv2_text"]) {
            assert_eq!(l["case"], case);
            assert_eq!(l["runs_ms"].as_array().unwrap().len(), 2, "{l}");
            assert_eq!(l["warmup_ms"].as_array().unwrap().len(), 1, "{l}");
            assert!(l["median_ms"].as_f64().unwrap() > 0.0 && l["prepare_ms"].as_f64().unwrap() > 0.0, "{l}");
            assert_eq!((l["device"].as_str(), l["precision"].as_str()), (Some("cpu"), Some("f32")), "{l}");
            assert_eq!(l.get("alternated").is_some(), alternate, "{l}");
        }
    }
}
