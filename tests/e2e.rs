//! End-to-end parity of the control step against `tools/fixtures/e2e.py`
//! (docs/DESIGN.md (One control step) in PyTorch with transformers models: small random configs of all
//! four models, real photographs as goal/current view sets), and the exactness
//! of skipping DINOv2 on views the mask does not touch.
//!
//! Bars: action, classes and stop decisions exact; boxes within 1 px;
//! logits within 1e-3. Intermediate values are checked too, so that a failure
//! says which stage went wrong.

use std::path::{Path, PathBuf};

use lastmeter::checkpoint::{HostTensor, TensorFile, write_safetensors};
use lastmeter::pipeline::{BoxChoice, Models, Observation, Policy, PolicyConfig, ViewSet};
use serde_json::Value;

use crate::common;

/// The e2e fixture: `tests/fixtures/e2e`, or `$LASTMETER_E2E_DIR` (an e2e.py output made with
/// other seeds, kept outside the repository).
fn root() -> PathBuf {
    std::env::var_os("LASTMETER_E2E_DIR").map_or_else(|| common::fixture_root("e2e"), PathBuf::from)
}

fn cases() -> Vec<Value> {
    let path = root().join("cases.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str::<Vec<Value>>(&text).unwrap()
}

fn case(name: &str) -> Value {
    cases().into_iter().find(|c| c["name"] == name).unwrap_or_else(|| panic!("no e2e case {name}"))
}

/// The weights directory of a case: the committed one, or a copy with the case's
/// `owlv2_patch` applied (tensors filled with a constant, as the script does in memory).
fn weights_for(case: &Value, tmp: &Path) -> PathBuf {
    let src = root().join("weights");
    let Some(patch) = case["owlv2_patch"].as_object() else { return src };
    let dst = tmp.join("weights");
    for model in ["dinov2", "owlv2", "sam2", "decoder"] {
        common::copy_dir(&src.join(model), &dst.join(model));
    }
    let file = dst.join("owlv2").join("model.safetensors");
    let mut f = TensorFile::open(&file).unwrap();
    let mut tensors = Vec::new();
    for key in f.remaining() {
        let t = f.take(&key, &[]).unwrap();
        let t = match patch.get(&key) {
            Some(v) => HostTensor::f32(t.shape.clone(), vec![v.as_f64().unwrap() as f32; t.shape.iter().product()]),
            None => HostTensor::f32(t.shape.clone(), t.to_f32().unwrap()),
        };
        tensors.push((key, t));
    }
    for key in patch.keys() {
        assert!(tensors.iter().any(|(k, _)| k == key), "owlv2_patch names {key}, which the checkpoint lacks");
    }
    write_safetensors(&file, &tensors).unwrap();
    dst
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array().unwrap_or_else(|| panic!("expected an array, found {v}")).iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

fn boxes_close(what: &str, got: &Value, expected: &Value) {
    let (g, e) = (f32s(got), f32s(expected));
    assert_eq!(g.len(), 4, "{what}: {got}");
    let worst = g.iter().zip(&e).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(worst <= 1.0, "{what}: {got} vs expected {expected} (more than 1 px apart)");
    eprintln!("{what}: {got}, {worst} px from PyTorch's");
}

fn logits_close(what: &str, got: &Value, expected: &Value) {
    let flat = |v: &Value| v.as_array().unwrap().iter().flat_map(f32s).collect::<Vec<_>>();
    let (g, e) = (flat(got), flat(expected));
    assert_eq!(g.len(), 9, "{what}: {got}");
    let worst = g.iter().zip(&e).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(worst <= 1e-3, "{what}: logits {got} vs expected {expected}: max abs diff {worst:e} > 1e-3");
    eprintln!("{what}: logits max abs diff {worst:.2e}");
}

fn run_step_cli(case: &Value, weights: &Path, extra: &[&std::ffi::OsStr]) -> Value {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter"));
    cmd.arg("step").arg("--weights").arg(weights).args(extra);
    cmd.arg("--goal").arg(root().join(case["goal"].as_str().unwrap()));
    cmd.arg("--current").arg(root().join(case["current"].as_str().unwrap()));
    cmd.args(["--prompt", case["prompt"].as_str().unwrap()]);
    if case["choose"] == "previous" {
        let b = f32s(&case["previous_box"]);
        cmd.args(["--choose", "previous", "--previous-box", &format!("{},{},{},{}", b[0], b[1], b[2], b[3])]);
    }
    let o = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{}: lastmeter step failed: {stderr}", case["name"]);
    let stdout = String::from_utf8(o.stdout).unwrap();
    assert_eq!(stdout.trim().lines().count(), 1, "stdout must be one JSON object: {stdout}");
    serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"))
}

/// The decisions and boxes of `lastmeter step` against PyTorch.
fn check_step_json(name: &str, got: &Value, exp: &Value) {
    for key in ["action", "classes", "aux_stop", "stop"] {
        assert_eq!(got[key], exp[key], "{name}: {key}: got {} expected {}", got[key], exp[key]);
    }
    logits_close(name, &got["logits"], &exp["logits"]);
    boxes_close(&format!("{name}: box"), &got["box"], &exp["current_obs"]["box"]);
    boxes_close(&format!("{name}: goal_box"), &got["goal_box"], &exp["goal_obs"]["box"]);
    for key in ["iou", "com_dx"] {
        assert_eq!(got[key].is_null(), exp[key].is_null(), "{name}: {key}: got {} expected {}", got[key], exp[key]);
        if let (Some(g), Some(e)) = (got[key].as_f64(), exp[key].as_f64()) {
            // Boxes may move by a pixel where a mask logit sits at 0; IoU and CoM move with them.
            let tol = if key == "iou" { 0.02 } else { 2.0 };
            assert!((g - e).abs() <= tol, "{name}: {key}: got {g} expected {e}");
        }
    }
}

#[test]
fn step_cli_matches_pytorch() {
    let all = cases();
    assert!(all.len() >= 4, "expected the e2e cases same, moved, nodetect, previous, ...");
    for c in &all {
        let tmp = common::tempdir();
        let name = c["name"].as_str().unwrap();
        let got = run_step_cli(c, &weights_for(c, tmp.path()), &[]);
        check_step_json(name, &got, c);
        for field in ["timings_ms", "iou", "com_dx"] {
            assert!(got.get(field).is_some(), "{name}: step JSON lacks {field}");
        }
    }
}

/// `--on-lost`: with nothing detected (the `nodetect` case), `act` gives the reference's action on
/// the all-zero embedding; `stop` stands still and ends the episode as lost, never as arrived.
#[test]
fn on_lost_stop_stands_still_and_ends_the_episode() {
    let c = cases().into_iter().find(|c| c["name"] == "nodetect").expect("the nodetect case");
    let tmp = common::tempdir();
    let weights = weights_for(&c, tmp.path());
    let act = run_step_cli(&c, &weights, &[]);
    assert_eq!(act["action"], c["action"], "act: the reference's action");
    assert_eq!((act["lost"].clone(), act["done"].clone()), (Value::Bool(false), Value::Bool(false)), "act: {act}");
    let stop = run_step_cli(&c, &weights, &["--on-lost", "stop"].map(std::ffi::OsStr::new));
    assert_eq!(stop["action"], serde_json::json!({"x": 0, "y": 0, "theta": 0}), "stop: {stop}");
    assert_eq!((stop["lost"].clone(), stop["done"].clone(), stop["consecutive_stops"].clone()), (Value::Bool(true), Value::Bool(true), Value::from(0)), "stop: {stop}");
    assert!(stop["detection"].is_null(), "nothing detected: {stop}");
}

trait Host {
    fn host(&self) -> Vec<f32>;
}

impl Host for burn::tensor::Tensor<3> {
    fn host(&self) -> Vec<f32> {
        lastmeter::checkpoint::to_host(self.clone()).unwrap().to_f32().unwrap()
    }
}

fn read_embedding(path: &Path) -> Vec<f32> {
    TensorFile::open(path).unwrap().take("embedding", &[]).unwrap().to_f32().unwrap()
}

/// One observation's intermediate values against the script's.
fn check_observation(what: &str, got: &Observation, exp: &Value) {
    let dets = exp["detections"].as_array().unwrap();
    assert_eq!(got.detections, dets.len(), "{what}: detections above the threshold");
    assert_eq!(got.kept, exp["kept"].as_array().unwrap().len(), "{what}: detections kept by the overlap filter");
    match (&got.detection, exp["chosen_box"].as_array()) {
        (None, None) => {}
        (Some(d), Some(_)) => {
            for (a, b) in d.bbox.iter().zip(f32s(&exp["chosen_box"])) {
                assert!((a - b).abs() <= 0.05, "{what}: chosen box {:?} vs {}", d.bbox, exp["chosen_box"]);
            }
        }
        (g, _) => panic!("{what}: chosen detection {g:?} vs expected {}", exp["chosen_box"]),
    }
    let mask = common::read_mask(&root().join(exp["mask"].as_str().unwrap()));
    let differ = got.mask.data().iter().zip(&mask).filter(|(a, b)| a != b).count();
    let set = mask.iter().filter(|&&v| v).count();
    assert_eq!(set as u64, exp["mask_pixels"].as_u64().unwrap(), "{what}: the fixture's mask PNG and mask_pixels disagree");
    // Only pixels whose upsampled logit sits at 0 may flip.
    assert!(differ <= 20 + set / 1000, "{what}: {differ} mask pixels differ (of {set} set)");
    let touched: Vec<bool> = exp["views_touched"].as_array().unwrap().iter().map(|v| v.as_bool().unwrap()).collect();
    assert_eq!(got.views_encoded.to_vec(), touched, "{what}: views touched by the mask");
    let emb = read_embedding(&root().join(exp["embedding"].as_str().unwrap()));
    let got_emb = got.object.embedding.host();
    let err = common::rel_err(&got_emb, &emb);
    eprintln!("{what}: {} detections, {} kept, mask {differ} px differ of {set}, embedding rel err {err:.2e}", got.detections, got.kept);
    assert!(err <= 1e-3, "{what}: object embedding rel err {err:e}");
}

fn policy(weights: &Path, case: &Value, skip: bool) -> Policy {
    let device = lastmeter::device::parse("cpu").unwrap();
    let box_choice = if case["choose"] == "previous" { BoxChoice::ClosestToPrevious } else { BoxChoice::HighestScore };
    let config = PolicyConfig { box_choice, skip_unmasked_views: skip, ..PolicyConfig::default() };
    Policy::new(Models::load(weights, &device).unwrap(), config)
}

#[test]
fn observations_match_pytorch() {
    for c in cases() {
        let tmp = common::tempdir();
        let name = c["name"].as_str().unwrap();
        let mut p = policy(&weights_for(&c, tmp.path()), &c, true);
        let goal = ViewSet::from_dir(root().join(c["goal"].as_str().unwrap())).unwrap();
        let current = ViewSet::from_dir(root().join(c["current"].as_str().unwrap())).unwrap();
        let g = p.set_goal(&goal, c["prompt"].as_str().unwrap()).unwrap();
        assert_eq!(g.prompt, c["prompt_used"].as_str().unwrap(), "{name}: prompt");
        check_observation(&format!("{name} goal"), &g.observation, &c["goal_obs"]);
        if let Some(b) = c["previous_box"].as_array() {
            let b: Vec<f32> = b.iter().map(|v| v.as_f64().unwrap() as f32).collect();
            p.set_previous_box(Some([b[0], b[1], b[2], b[3]]));
        }
        let out = p.step(&current).unwrap();
        check_observation(&format!("{name} current"), &out.current, &c["current_obs"]);
        check_step_json(name, &out.to_json(), &c);
    }
}

/// Skipping DINOv2 on views the mask does not touch gives bit-identical embeddings and logits.
#[test]
fn view_skipping_is_exact() {
    let c = case("moved");
    let weights = root().join("weights");
    let goal = ViewSet::from_dir(root().join(c["goal"].as_str().unwrap())).unwrap();
    let current = ViewSet::from_dir(root().join(c["current"].as_str().unwrap())).unwrap();
    let mut results = Vec::new();
    for skip in [true, false] {
        let mut p = policy(&weights, &c, skip);
        let g = p.set_goal(&goal, "chair").unwrap();
        let goal_emb = g.observation.object.embedding.host();
        let goal_views = g.observation.views_encoded;
        let out = p.step(&current).unwrap();
        let emb = out.current.object.embedding.host();
        results.push((goal_emb, emb, out.logits, goal_views, out.current.views_encoded));
    }
    let (skip, all) = (&results[0], &results[1]);
    let skipped = skip.3.iter().chain(&skip.4).filter(|v| !**v).count();
    assert!(skipped > 0, "the case must leave some view untouched, or this test shows nothing: {:?} {:?}", skip.3, skip.4);
    assert!(all.3.iter().chain(&all.4).all(|v| *v), "with skipping off, every view is encoded");
    assert_eq!(skip.0, all.0, "goal embedding differs when views are skipped");
    assert_eq!(skip.1, all.1, "current embedding differs when views are skipped");
    assert_eq!(skip.2, all.2, "logits differ when views are skipped");
    eprintln!("views skipped: {skipped} of 8; outputs bit-identical");
}

#[test]
fn bad_step_inputs_are_clear_errors() {
    let tmp = common::tempdir();
    let weights = root().join("weights");
    let goal = root().join(case("same")["goal"].as_str().unwrap());
    let run = |args: &[&std::ffi::OsStr]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter")).arg("step").args(args).output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(!stderr.contains("panicked") && !stderr.contains("internal error"), "panic: {stderr}");
        assert!(o.stdout.is_empty(), "nothing on stdout on failure: {}", String::from_utf8_lossy(&o.stdout));
        (o.status.success(), stderr)
    };
    let os = |s: &str| std::ffi::OsString::from(s);
    let base = |cur: &Path, prompt: &str, w: &Path| {
        vec![os("--weights"), w.into(), os("--goal"), goal.clone().into(), os("--current"), cur.into(), os("--prompt"), os(prompt)]
    };
    let call = |v: Vec<std::ffi::OsString>| run(&v.iter().map(|s| s.as_os_str()).collect::<Vec<_>>());

    // Empty prompt.
    let (ok, e) = call(base(&goal, "  ", &weights));
    assert!(!ok && e.contains("prompt is empty"), "{e}");
    // Three views only.
    let three = tmp.path().join("three");
    std::fs::create_dir_all(&three).unwrap();
    for i in 0..3 {
        let src = lastmeter::pipeline::views::view_path(&goal, i).unwrap();
        std::fs::copy(&src, three.join(src.file_name().unwrap())).unwrap();
    }
    let (ok, e) = call(base(&three, "chair", &weights));
    assert!(!ok && e.contains("view 3 is missing") && e.contains("three"), "{e}");
    // A truncated image.
    let trunc = tmp.path().join("trunc");
    std::fs::create_dir_all(&trunc).unwrap();
    for i in 0..4 {
        let src = lastmeter::pipeline::views::view_path(&goal, i).unwrap();
        let mut bytes = std::fs::read(&src).unwrap();
        if i == 2 {
            bytes.truncate(bytes.len() / 3);
        }
        std::fs::write(trunc.join(src.file_name().unwrap()), bytes).unwrap();
    }
    let (ok, e) = call(base(&trunc, "chair", &weights));
    assert!(!ok && e.contains("2.png") && e.contains("cannot decode"), "{e}");
    // Not an image at all.
    std::fs::write(trunc.join("2.png"), b"not a png").unwrap();
    let (ok, e) = call(base(&trunc, "chair", &weights));
    assert!(!ok && e.contains("2.png"), "{e}");
    // A weights directory without the decoder.
    let partial = tmp.path().join("weights");
    for m in ["dinov2", "owlv2", "sam2"] {
        common::copy_dir(&weights.join(m), &partial.join(m));
    }
    let (ok, e) = call(base(&goal, "chair", &partial));
    assert!(!ok && e.contains("decoder"), "{e}");
    // A decoder whose embed_dim does not match DINOv2's width.
    common::copy_dir(&weights.join("decoder"), &partial.join("decoder"));
    let cfg_path = partial.join("decoder").join("config.json");
    let mut cfg: Value = serde_json::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
    cfg["embed_dim"] = Value::from(cfg["embed_dim"].as_u64().unwrap() * 2);
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let (ok, e) = call(base(&goal, "chair", &partial));
    assert!(!ok && e.contains("embed_dim"), "{e}");
}

/// The same step on the GPU backend (lavapipe in CI): decisions exact, logits within 1e-2.
#[cfg(feature = "wgpu")]
#[test]
fn step_on_wgpu_matches_pytorch() {
    let Some(device) = common::wgpu_device() else { return };
    let c = case("moved");
    let mut p = Policy::new(Models::load(root().join("weights"), &device).unwrap(), PolicyConfig::default());
    let goal = ViewSet::from_dir(root().join(c["goal"].as_str().unwrap())).unwrap();
    let current = ViewSet::from_dir(root().join(c["current"].as_str().unwrap())).unwrap();
    p.set_goal(&goal, c["prompt"].as_str().unwrap()).unwrap();
    let got = p.step(&current).unwrap().to_json();
    for key in ["action", "classes", "aux_stop", "stop"] {
        assert_eq!(got[key], c[key], "wgpu: {key}");
    }
    boxes_close("wgpu: box", &got["box"], &c["current_obs"]["box"]);
    boxes_close("wgpu: goal_box", &got["goal_box"], &c["goal_obs"]["box"]);
    let flat = |v: &Value| v.as_array().unwrap().iter().flat_map(f32s).collect::<Vec<_>>();
    let worst = flat(&got["logits"]).iter().zip(flat(&c["logits"])).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    eprintln!("wgpu: logits max abs diff {worst:.2e}");
    assert!(worst <= 1e-2, "wgpu: logits {} vs {}: {worst:e}", got["logits"], c["logits"]);
}

/// `--precision f16` on wgpu keeps PyTorch f32's decisions on every case: the same
/// action, classes, aux stop and stop, boxes within 2 px, masks with IoU >= 0.98. Its own
/// process per case (burn fixes a device's dtypes once per process).
#[cfg(feature = "wgpu")]
#[test]
fn step_f16_on_wgpu_keeps_the_decisions() {
    if !crate::half::wgpu_f16() {
        return;
    }
    for c in cases() {
        let tmp = common::tempdir();
        let name = c["name"].as_str().unwrap();
        let debug = tmp.path().join("debug");
        let extra = ["--device", "wgpu", "--precision", "f16", "--debug-dir"].map(std::ffi::OsStr::new);
        let mut extra = extra.to_vec();
        extra.push(debug.as_os_str());
        let got = run_step_cli(&c, &weights_for(&c, tmp.path()), &extra);
        for key in ["action", "classes", "aux_stop", "stop"] {
            assert_eq!(got[key], c[key], "f16 {name}: {key}: got {} expected {}", got[key], c[key]);
        }
        for (what, key, exp) in [("box", "box", &c["current_obs"]), ("goal box", "goal_box", &c["goal_obs"])] {
            let (g, e) = (f32s(&got[key]), f32s(&exp["box"]));
            let worst = g.iter().zip(&e).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            eprintln!("f16 {name}: {what} {worst} px from PyTorch's");
            assert!(worst <= 2.0, "f16 {name}: {what} {} vs {} (more than 2 px apart)", got[key], exp["box"]);
        }
        for (which, exp) in [("current", &c["current_obs"]), ("goal", &c["goal_obs"])] {
            let mask = |p: &Path| lastmeter::pipeline::Mask::new(640, 1920, common::read_mask(p)).unwrap();
            let got_mask = mask(&debug.join(format!("{which}_mask.png")));
            // Both empty (nothing detected) agree fully.
            let m = lastmeter::pipeline::mask_iou(&got_mask, &mask(&root().join(exp["mask"].as_str().unwrap()))).unwrap().unwrap_or(1.0);
            eprintln!("f16 {name}: {which} mask IoU {m:.5} with PyTorch's");
            assert!(m >= 0.98, "f16 {name}: {which} mask IoU {m} < 0.98");
        }
        let flat = |v: &Value| v.as_array().unwrap().iter().flat_map(f32s).collect::<Vec<_>>();
        let worst = flat(&got["logits"]).iter().zip(flat(&c["logits"])).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        eprintln!("f16 {name}: logits max abs diff {worst:.2e}");
    }
}
