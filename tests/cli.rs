//! `lastmeter infer` error paths: each bad input gives one clear message naming
//! the file, the tensor and expected vs found, a non-zero exit, and no OUT.

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use lastmeter::checkpoint::{HostTensor, TensorFile, write_safetensors};

fn case() -> PathBuf {
    common::fixture_root("dinov2").join("square_trained")
}

/// Runs `lastmeter infer dinov2`; returns (success, stderr, whether OUT exists).
fn infer(ckpt: &Path, inputs: &Path, out_dir: &Path) -> (bool, String, bool) {
    common::infer_cli("dinov2", ckpt, inputs, out_dir)
}

/// Copies the fixture checkpoint, letting `edit` change its tensors and config.
fn edited_checkpoint(dir: &Path, edit: impl FnOnce(&mut BTreeMap<String, HostTensor>, &mut serde_json::Value)) -> PathBuf {
    let src = case().join("checkpoint");
    let dst = dir.join("ckpt");
    std::fs::create_dir_all(&dst).unwrap();
    let mut file = TensorFile::open(src.join("model.safetensors")).unwrap();
    let mut tensors: BTreeMap<String, HostTensor> =
        file.remaining().into_iter().map(|k| { let t = file.take(&k, &[]).unwrap(); (k, t) }).collect();
    let mut config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap()).unwrap();
    edit(&mut tensors, &mut config);
    let list: Vec<(String, HostTensor)> = tensors.into_iter().collect();
    write_safetensors(dst.join("model.safetensors"), &list).unwrap();
    std::fs::write(dst.join("config.json"), serde_json::to_string_pretty(&config).unwrap()).unwrap();
    dst
}

fn expect_error(ckpt: &Path, inputs: &Path, dir: &Path, needles: &[&str]) {
    let (ok, stderr, out) = infer(ckpt, inputs, dir);
    assert!(!ok, "expected failure, got success");
    assert!(!out, "a failed run left an output file");
    for n in needles {
        assert!(stderr.contains(n), "stderr lacks {n:?}: {stderr}");
    }
    assert_eq!(stderr.trim().lines().count(), 1, "one line expected: {stderr}");
}

#[test]
fn succeeds_on_fixture() {
    let dir = common::tempdir();
    let (ok, stderr, out) = infer(&case().join("checkpoint"), &case().join("inputs.safetensors"), dir.path());
    assert!(ok && out, "{stderr}");
}

#[test]
fn missing_checkpoint_dir() {
    let dir = common::tempdir();
    expect_error(&dir.path().join("nope"), &case().join("inputs.safetensors"), dir.path(), &["nope", "not found"]);
}

#[test]
fn missing_inputs_file() {
    let dir = common::tempdir();
    expect_error(&case().join("checkpoint"), &dir.path().join("in.safetensors"), dir.path(), &["in.safetensors"]);
}

#[test]
fn missing_weights_file() {
    let dir = common::tempdir();
    let ckpt = dir.path().join("ckpt");
    std::fs::create_dir_all(&ckpt).unwrap();
    std::fs::copy(case().join("checkpoint/config.json"), ckpt.join("config.json")).unwrap();
    expect_error(&ckpt, &case().join("inputs.safetensors"), dir.path(), &["model.safetensors"]);
}

#[test]
fn wrong_key() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |t, _| {
        let v = t.remove("layernorm.weight").unwrap();
        t.insert("layernorm.gamma".into(), v);
    });
    expect_error(&ckpt, &case().join("inputs.safetensors"), dir.path(), &["model.safetensors", "missing tensor `layernorm.weight`", "[48]"]);
}

#[test]
fn unexpected_key() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |t, _| {
        t.insert("encoder.extra.weight".into(), HostTensor::f32(vec![2], vec![0.0, 1.0]));
    });
    expect_error(&ckpt, &case().join("inputs.safetensors"), dir.path(), &["unexpected", "`encoder.extra.weight`"]);
}

#[test]
fn wrong_shape() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |t, _| {
        t.insert("encoder.layer.1.norm2.bias".into(), HostTensor::f32(vec![47], vec![0.0; 47]));
    });
    expect_error(&ckpt, &case().join("inputs.safetensors"), dir.path(), &["`encoder.layer.1.norm2.bias`", "[47]", "expected [48]"]);
}

#[test]
fn config_has_more_layers_than_weights() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |_, c| c["num_hidden_layers"] = 3.into());
    expect_error(&ckpt, &case().join("inputs.safetensors"), dir.path(), &["missing tensor `encoder.layer.2."]);
}

#[test]
fn config_has_fewer_layers_than_weights() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |_, c| c["num_hidden_layers"] = 1.into());
    expect_error(&ckpt, &case().join("inputs.safetensors"), dir.path(), &["unexpected", "`encoder.layer.1."]);
}

#[test]
fn config_width_mismatch() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |_, c| c["hidden_size"] = 96.into());
    expect_error(&ckpt, &case().join("inputs.safetensors"), dir.path(), &["model.safetensors", "expected [96"]);
}

#[test]
fn corrupt_config() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |_, _| {});
    std::fs::write(ckpt.join("config.json"), "{\"hidden_size\": ").unwrap();
    expect_error(&ckpt, &case().join("inputs.safetensors"), dir.path(), &["config.json", "invalid JSON"]);
}

#[test]
fn truncated_weights() {
    let dir = common::tempdir();
    let ckpt = edited_checkpoint(dir.path(), |_, _| {});
    let bytes = std::fs::read(ckpt.join("model.safetensors")).unwrap();
    std::fs::write(ckpt.join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    expect_error(&ckpt, &case().join("inputs.safetensors"), dir.path(), &["model.safetensors", "not a valid safetensors"]);
}

fn write_inputs(path: &Path, name: &str, dtype: safetensors::Dtype, shape: Vec<usize>, bytes: Vec<u8>) {
    let view = safetensors::tensor::TensorView::new(dtype, shape, &bytes).unwrap();
    std::fs::write(path, safetensors::tensor::serialize(vec![(name.to_string(), view)], None).unwrap()).unwrap();
}

#[test]
fn input_wrong_name() {
    let dir = common::tempdir();
    let inputs = dir.path().join("in.safetensors");
    write_inputs(&inputs, "pixels", safetensors::Dtype::F32, vec![1, 3, 56, 56], vec![0; 4 * 3 * 56 * 56]);
    expect_error(&case().join("checkpoint"), &inputs, dir.path(), &["in.safetensors", "missing tensor `pixel_values`"]);
}

#[test]
fn input_wrong_dtype() {
    let dir = common::tempdir();
    let inputs = dir.path().join("in.safetensors");
    write_inputs(&inputs, "pixel_values", safetensors::Dtype::I64, vec![1, 3, 56, 56], vec![0; 8 * 3 * 56 * 56]);
    expect_error(&case().join("checkpoint"), &inputs, dir.path(), &["`pixel_values`", "dtype I64", "expected F32"]);
}

#[test]
fn input_wrong_shape() {
    let dir = common::tempdir();
    let inputs = dir.path().join("in.safetensors");
    write_inputs(&inputs, "pixel_values", safetensors::Dtype::F32, vec![1, 3, 50, 56], vec![0; 4 * 3 * 50 * 56]);
    expect_error(&case().join("checkpoint"), &inputs, dir.path(), &["`pixel_values`", "[1, 3, 50, 56]", "multiple of 14"]);
}

#[test]
fn input_extra_tensor() {
    let dir = common::tempdir();
    let inputs = dir.path().join("in.safetensors");
    let px = vec![0u8; 4 * 3 * 56 * 56];
    let mask = vec![0u8; 16];
    let views = vec![
        ("pixel_values".to_string(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1, 3, 56, 56], &px).unwrap()),
        ("bool_masked_pos".to_string(), safetensors::tensor::TensorView::new(safetensors::Dtype::BOOL, vec![1, 16], &mask).unwrap()),
    ];
    std::fs::write(&inputs, safetensors::tensor::serialize(views, None).unwrap()).unwrap();
    expect_error(&case().join("checkpoint"), &inputs, dir.path(), &["unexpected input", "`bool_masked_pos`"]);
}
