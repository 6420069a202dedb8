//! Score-decoder parity against the PyTorch module of `tools/fixtures/decoder.py`,
//! on every compiled backend, plus the `lastmeter infer decoder` error paths.

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Distribution, Tensor, TensorData};
use lastmeter::checkpoint::{HostData, HostTensor, TensorFile, random_file, write_safetensors};
use lastmeter::infer::ModelKind;
use lastmeter::models::decoder::{DecoderConfig, ScoreDecoder, adaptive_avg_pool2d, adaptive_pool_matrix, random_checkpoint};
use serde_json::Value;

fn case_json(case: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(case.join("case.json")).unwrap()).unwrap()
}

/// Writes the checkpoint and inputs of a `seeded` case (weights and embeddings
/// regenerated from seeds, mirroring `tools/fixtures/decoder.py`); returns (checkpoint dir, inputs file).
fn materialise_seeded(spec: &Value, dir: &Path) -> (PathBuf, PathBuf) {
    let config: DecoderConfig = serde_json::from_value(spec["config"].clone()).unwrap();
    let ckpt = dir.join("checkpoint");
    std::fs::create_dir_all(&ckpt).unwrap();
    std::fs::write(ckpt.join("config.json"), serde_json::to_string(&spec["config"]).unwrap()).unwrap();
    let mut weights = random_checkpoint(&config, spec["weights_seed"].as_u64().unwrap());
    let list: Vec<(String, HostTensor)> = weights.remaining().into_iter().map(|k| { let t = weights.take(&k, &[]).unwrap(); (k, t) }).collect();
    write_safetensors(ckpt.join("model.safetensors"), &list).unwrap();

    let e = &spec["embeddings"];
    let boxes = &spec["boxes"];
    let b = boxes["current_boxes"].as_array().unwrap().len();
    let c = config.embed_dim;
    let n = c * 256;
    let shapes = [("offset".to_string(), vec![c]), ("current_embeddings".into(), vec![b, c, 16, 16]), ("goal_embeddings".into(), vec![b, c, 16, 16])];
    let mut generated = random_file(&shapes, e["seed"].as_u64().unwrap(), 1.0);
    let offset = generated.take("offset", &[]).unwrap().to_f32().unwrap();
    let zero_rows: Vec<usize> = e["zero_rows"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    let mut inputs = Vec::new();
    for key in ["current_embeddings", "goal_embeddings"] {
        let mut v = generated.take(key, &[]).unwrap().to_f32().unwrap();
        for row in 0..b {
            let keep: Vec<usize> = e["keep"][key][row].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
            let (y1, y2, x1, x2) = (keep[0], keep[1], keep[2], keep[3]);
            for (ch, off) in offset.iter().enumerate() {
                for y in 0..16 {
                    for x in 0..16 {
                        let i = row * n + ch * 256 + y * 16 + x;
                        let inside = (y1..y2).contains(&y) && (x1..x2).contains(&x);
                        v[i] = (v[i] + off) * if inside { 1.0 } else { 0.0 };
                        if zero_rows.contains(&row) {
                            v[i] = 0.0;
                        }
                    }
                }
            }
        }
        inputs.push((key.to_string(), HostTensor::f32(vec![b, c, 16, 16], v)));
    }
    for key in ["current_boxes", "goal_boxes"] {
        let v: Vec<f32> = boxes[key].as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32)).collect();
        inputs.push((key.to_string(), HostTensor::f32(vec![b, 4], v)));
    }
    let path = dir.join("inputs.safetensors");
    write_safetensors(&path, &inputs).unwrap();
    (ckpt, path)
}

fn parity_on(name: &str, device: &Device, tol: f32) {
    for case in common::cases("decoder") {
        let meta = case_json(&case);
        let tmp = common::tempdir();
        let (ckpt, inputs) = match meta.get("seeded") {
            Some(spec) => materialise_seeded(spec, tmp.path()),
            None => (case.join("checkpoint"), case.join("inputs.safetensors")),
        };
        let out = common::infer_parity(ModelKind::Decoder, &case, (&ckpt, &inputs), tmp.path(), (name, device, tol), common::rel_err_of);
        // Rows with zero boxes and zero embeddings: finite logits and an all-zero score matrix.
        let mut got = TensorFile::open(&out).unwrap();
        let score = got.take("score_matrix", &[]).unwrap();
        let t = score.shape[1] * score.shape[2];
        let score = score.to_f32().unwrap();
        for row in meta["zero_rows"].as_array().or(meta.pointer("/seeded/embeddings/zero_rows").and_then(Value::as_array)).unwrap() {
            let r = row.as_u64().unwrap() as usize;
            assert!(score[r * t..(r + 1) * t].iter().all(|&v| v == 0.0), "{}: zero row {r} has scores", case.display());
        }
        assert!(got.take("logits", &[]).unwrap().to_f32().unwrap().iter().all(|v| v.is_finite()));
    }
}

#[test]
fn parity_cpu_and_gpu() {
    for (name, device, tol) in common::devices(1e-4) {
        parity_on(name, &device, tol);
    }
}

/// The generator behind `real_seeded` and the bench: values and layout as documented.
#[test]
fn random_checkpoint_matches_config() {
    let cfg = DecoderConfig::released();
    let mut f = random_checkpoint(&cfg, 3);
    for (prefix, d_in, d_out) in cfg.layers() {
        assert_eq!(f.shape_of(&format!("{prefix}.weight")), Some(&[d_out, d_in][..]));
        let b = f.take(&format!("{prefix}.bias"), &[]).unwrap().to_f32().unwrap();
        let bound = lastmeter::models::decoder::random_layer_scale(prefix, d_in) * 3f32.sqrt();
        assert!(b.iter().all(|v| v.abs() <= bound) && b.iter().any(|&v| v != 0.0));
    }
    assert_eq!(f.remaining().len(), 9);
    assert_eq!(cfg.layers()[2], ("fc_layer1.0", 8192, 1024));
    assert_eq!(cfg.layers()[1], ("box_fc_layer.2", 512, 4096));
}

#[test]
fn pool_windows_follow_pytorch() {
    // 5 -> 3: [floor(i*5/3), ceil((i+1)*5/3)) = [0,2), [1,4), [3,5): overlapping, unequal.
    let m = adaptive_pool_matrix(5, 3);
    let col = |i: usize| (0..5).map(|j| m[j * 3 + i]).collect::<Vec<_>>();
    assert_eq!(col(0), [0.5, 0.5, 0.0, 0.0, 0.0]);
    assert_eq!(col(1), [0.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0, 0.0]);
    assert_eq!(col(2), [0.0, 0.0, 0.0, 0.5, 0.5]);
    // 3 -> 5 (upsampling): [0,1), [0,2), [1,2), [1,3), [2,3).
    let m = adaptive_pool_matrix(3, 5);
    let col = |i: usize| (0..3).map(|j| m[j * 5 + i]).collect::<Vec<_>>();
    assert_eq!(col(0), [1.0, 0.0, 0.0]);
    assert_eq!(col(1), [0.5, 0.5, 0.0]);
    assert_eq!(col(2), [0.0, 1.0, 0.0]);
    assert_eq!(col(3), [0.0, 0.5, 0.5]);
    assert_eq!(col(4), [0.0, 0.0, 1.0]);
    // 16 -> 8: pairs.
    let m = adaptive_pool_matrix(16, 8);
    assert!((0..16).all(|j| (0..8).all(|i| m[j * 8 + i] == if j / 2 == i { 0.5 } else { 0.0 })));
}

/// Naive host adaptive average pooling with ATen's start/end rule.
fn pool_naive(x: &[f32], (h, w): (usize, usize), (oh, ow): (usize, usize)) -> Vec<f32> {
    let mut out = Vec::new();
    for i in 0..oh {
        let (ys, ye) = (i * h / oh, ((i + 1) * h).div_ceil(oh));
        for j in 0..ow {
            let (xs, xe) = (j * w / ow, ((j + 1) * w).div_ceil(ow));
            let mut s = 0.0f64;
            for y in ys..ye {
                for xx in xs..xe {
                    s += x[y * w + xx] as f64;
                }
            }
            out.push((s / ((ye - ys) * (xe - xs)) as f64) as f32);
        }
    }
    out
}

#[test]
fn adaptive_pool_on_devices() {
    for (name, device, tol) in common::devices(1e-5) {
        for (hw, ohw) in [((16, 16), (8, 8)), ((16, 16), (3, 3)), ((34, 136), (16, 16)), ((5, 3), (16, 16)), ((1, 1), (16, 16)), ((7, 20), (16, 5))] {
            let n = 2 * 3 * hw.0 * hw.1;
            let data: Vec<f32> = (0..n).map(|i| ((i * 7919) % 1000) as f32 / 100.0 - 5.0).collect();
            let x = Tensor::<4>::from_data(TensorData::new(data.clone(), [2, 3, hw.0, hw.1]), &device);
            let got = adaptive_avg_pool2d(x, ohw).into_data().try_into_vec::<f32>().unwrap();
            let plane = hw.0 * hw.1;
            let exp: Vec<f32> = data.chunks(plane).flat_map(|p| pool_naive(p, hw, ohw)).collect();
            let err = common::rel_err(&got, &exp);
            assert!(err <= tol, "{name} {hw:?}->{ohw:?}: {err:e}");
        }
    }
}

/// The released architecture at B = 1 (what the bench times): shapes, finite values.
#[test]
fn released_shapes() {
    let device = lastmeter::device::parse("cpu").unwrap();
    let model = ScoreDecoder::random(DecoderConfig::released(), 0, &device).unwrap();
    let e = || Tensor::<4>::random([1, 1024, 16, 16], Distribution::Normal(0.0, 1.0), &device);
    let boxes = || Tensor::<2>::from_data(TensorData::new(vec![600.0f32, 200.0, 800.0, 450.0], [1, 4]), &device);
    let out = model.forward(boxes(), e(), boxes(), e()).unwrap();
    assert_eq!(out.logits.dims(), [1, 3, 3]);
    assert_eq!(out.score_matrix.dims(), [1, 64, 64]);
    assert!(out.logits.into_data().try_into_vec::<f32>().unwrap().iter().all(|v| v.is_finite()));
    // Mismatched inputs are an error, not a panic.
    let err = model.forward(boxes(), e(), boxes(), Tensor::zeros([1, 1024, 16, 8], &device)).unwrap_err();
    assert!(err.to_string().contains("goal_embeddings"), "{err}");
}

// --- `lastmeter infer decoder` error paths ---

fn small_case() -> PathBuf {
    common::fixture_root("decoder").join("p8_embed32")
}

fn run_cli(ckpt: &Path, inputs: &Path, out_dir: &Path) -> (bool, String, bool) {
    common::infer_cli("decoder", ckpt, inputs, out_dir)
}

fn expect_error(ckpt: &Path, inputs: &Path, dir: &Path, needles: &[&str]) {
    let (ok, stderr, out) = run_cli(ckpt, inputs, dir);
    assert!(!ok, "expected failure, got success");
    assert!(!out, "a failed run left an output file");
    for n in needles {
        assert!(stderr.contains(n), "stderr lacks {n:?}: {stderr}");
    }
    assert_eq!(stderr.trim().lines().count(), 1, "one line expected: {stderr}");
}

fn read_all(path: &Path) -> BTreeMap<String, HostTensor> {
    let mut f = TensorFile::open(path).unwrap();
    f.remaining().into_iter().map(|k| { let t = f.take(&k, &[]).unwrap(); (k, t) }).collect()
}

/// The small fixture's checkpoint, edited.
fn edited_checkpoint(dir: &Path, edit: impl FnOnce(&mut BTreeMap<String, HostTensor>, &mut Value)) -> PathBuf {
    let src = small_case().join("checkpoint");
    let dst = dir.join("ckpt");
    std::fs::create_dir_all(&dst).unwrap();
    let mut tensors = read_all(&src.join("model.safetensors"));
    let mut config: Value = serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap()).unwrap();
    edit(&mut tensors, &mut config);
    write_safetensors(dst.join("model.safetensors"), &tensors.into_iter().collect::<Vec<_>>()).unwrap();
    std::fs::write(dst.join("config.json"), serde_json::to_string_pretty(&config).unwrap()).unwrap();
    dst
}

/// The small fixture's inputs, edited (f32 tensors only).
fn edited_inputs(dir: &Path, edit: impl FnOnce(&mut BTreeMap<String, HostTensor>)) -> PathBuf {
    let mut tensors = read_all(&small_case().join("inputs.safetensors"));
    edit(&mut tensors);
    let path = dir.join("in.safetensors");
    write_safetensors(&path, &tensors.into_iter().collect::<Vec<_>>()).unwrap();
    path
}

#[test]
fn cli_succeeds_on_fixture() {
    let dir = common::tempdir();
    let (ok, stderr, out) = run_cli(&small_case().join("checkpoint"), &small_case().join("inputs.safetensors"), dir.path());
    assert!(ok && out, "{stderr}");
}

#[test]
fn cli_input_wrong_name() {
    let dir = common::tempdir();
    let inputs = edited_inputs(dir.path(), |t| {
        let v = t.remove("goal_boxes").unwrap();
        t.insert("goal_box".into(), v);
    });
    expect_error(&small_case().join("checkpoint"), &inputs, dir.path(), &["in.safetensors", "missing tensor `goal_boxes`"]);
}

#[test]
fn cli_input_extra_tensor() {
    let dir = common::tempdir();
    let inputs = edited_inputs(dir.path(), |t| {
        t.insert("previous_boxes".into(), HostTensor::f32(vec![3, 4], vec![0.0; 12]));
    });
    expect_error(&small_case().join("checkpoint"), &inputs, dir.path(), &["unexpected input", "`previous_boxes`"]);
}

#[test]
fn cli_input_wrong_embed_dim() {
    let dir = common::tempdir();
    let inputs = edited_inputs(dir.path(), |t| {
        t.insert("current_embeddings".into(), HostTensor::f32(vec![3, 16, 16, 16], vec![0.0; 3 * 16 * 256]));
    });
    expect_error(&small_case().join("checkpoint"), &inputs, dir.path(), &["`current_embeddings`", "[3, 16, 16, 16]", "expected [B>=1, 32, 16, 16]"]);
}

#[test]
fn cli_input_unpooled_features() {
    let dir = common::tempdir();
    let inputs = edited_inputs(dir.path(), |t| {
        t.insert("goal_embeddings".into(), HostTensor::f32(vec![3, 32, 34, 136], vec![0.0; 3 * 32 * 34 * 136]));
    });
    expect_error(&small_case().join("checkpoint"), &inputs, dir.path(), &["`goal_embeddings`", "[3, 32, 34, 136]", "expected [3, 32, 16, 16]"]);
}

#[test]
fn cli_input_batch_mismatch() {
    let dir = common::tempdir();
    let inputs = edited_inputs(dir.path(), |t| {
        t.insert("current_boxes".into(), HostTensor::f32(vec![2, 4], vec![0.0; 8]));
    });
    expect_error(&small_case().join("checkpoint"), &inputs, dir.path(), &["`current_boxes`", "[2, 4]", "expected [3, 4]"]);
}

#[test]
fn cli_input_wrong_dtype() {
    let dir = common::tempdir();
    // write_safetensors writes f32 only: build this file from raw bytes.
    let mut tensors = read_all(&small_case().join("inputs.safetensors"));
    tensors.insert("goal_boxes".into(), HostTensor { shape: vec![3, 4], data: HostData::I64(vec![0; 12]) });
    let raw: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = tensors
        .into_iter()
        .map(|(k, t)| match t.data {
            HostData::F32(v) => (k, safetensors::Dtype::F32, t.shape, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            HostData::I64(v) => (k, safetensors::Dtype::I64, t.shape, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            _ => unreachable!(),
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> =
        raw.iter().map(|(k, d, s, b)| (k.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap())).collect();
    let inputs = dir.path().join("in.safetensors");
    std::fs::write(&inputs, safetensors::tensor::serialize(views, None).unwrap()).unwrap();
    expect_error(&small_case().join("checkpoint"), &inputs, dir.path(), &["`goal_boxes`", "dtype I64", "expected F32"]);
}

#[test]
fn cli_config_hidden_mismatch() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |_, c| c["hidden"] = 1024.into());
    expect_error(&ckpt, &small_case().join("inputs.safetensors"), dir.path(), &["model.safetensors", "`fc_layer1.0.weight`", "expected [1024, 8192]"]);
}

#[test]
fn cli_config_pool_mismatch() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |_, c| c["pool_size"] = 4.into());
    expect_error(&ckpt, &small_case().join("inputs.safetensors"), dir.path(), &["`box_fc_layer.2.weight`", "[4096, 12]", "expected [256, 12]"]);
}

#[test]
fn cli_config_invalid() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |_, c| c["pool_size"] = 0.into());
    expect_error(&ckpt, &small_case().join("inputs.safetensors"), dir.path(), &["config.json", "`pool_size`", "positive"]);
    let ckpt = edited_checkpoint(&dir.path().join("b"), |_, c| c["hidden"] = "wide".into());
    expect_error(&ckpt, &small_case().join("inputs.safetensors"), dir.path(), &["config.json", "invalid JSON"]);
}

#[test]
fn cli_missing_and_unexpected_weights() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |t, _| {
        t.remove("fc_layer_r.bias");
    });
    expect_error(&ckpt, &small_case().join("inputs.safetensors"), dir.path(), &["model.safetensors", "missing tensor `fc_layer_r.bias`", "[3]"]);
    let ckpt = edited_checkpoint(&dir.path().join("b"), |t, _| {
        // A DataParallel-style name: the reference strips `module.`; a converter must too.
        let v = t.remove("fc_layer2.0.bias").unwrap();
        t.insert("module.fc_layer2.0.bias".into(), v);
    });
    expect_error(&ckpt, &small_case().join("inputs.safetensors"), dir.path(), &["missing tensor `fc_layer2.0.bias`"]);
    let ckpt = edited_checkpoint(&dir.path().join("c"), |t, _| {
        t.insert("fc_layer5.0.weight".into(), HostTensor::f32(vec![2], vec![0.0; 2]));
    });
    expect_error(&ckpt, &small_case().join("inputs.safetensors"), dir.path(), &["unexpected", "`fc_layer5.0.weight`"]);
}

#[test]
fn cli_missing_checkpoint() {
    let dir = common::tempdir();
    expect_error(&dir.path().join("nope"), &small_case().join("inputs.safetensors"), dir.path(), &["nope", "not found"]);
}
