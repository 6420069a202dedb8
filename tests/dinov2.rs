//! DINOv2-with-registers parity against transformers, on every compiled backend.

use crate::common;

use burn::tensor::{Device, Distribution, Tensor};
use lastmeter::infer::{self, ModelKind};
use lastmeter::models::dinov2::{Dinov2Config, Dinov2Model};

fn parity_on(name: &str, device: &Device, tol: f32) {
    for case in common::cases("dinov2") {
        let dir = common::tempdir();
        let out = dir.path().join("out.safetensors");
        infer::run(ModelKind::Dinov2, &case.join("checkpoint"), &case.join("inputs.safetensors"), &out, device)
            .unwrap_or_else(|e| panic!("{}: {e}", case.display()));
        for (key, err) in common::compare_files(&out, &case.join("expected.safetensors")) {
            eprintln!("parity {name} {} {key}: max rel err {err:.3e}", case.file_name().unwrap().to_string_lossy());
            assert!(err <= tol, "{name} {}: {key} rel err {err:e} > {tol:e}", case.display());
        }
    }
}

#[cfg(feature = "flex")]
#[test]
fn parity_flex() {
    parity_on("flex", &Device::flex(), 1e-4);
}

#[cfg(feature = "ndarray")]
#[test]
fn parity_ndarray() {
    parity_on("ndarray", &lastmeter::device::ndarray(), 1e-4);
}

#[cfg(feature = "wgpu")]
#[test]
fn parity_wgpu() {
    let Some(device) = common::wgpu_device() else { return };
    parity_on("wgpu", &device, 1e-3);
}

/// The real ViT-L/14-reg4 architecture (random weights) on one 476x476 view.
#[test]
fn vit_large_shapes() {
    let device = lastmeter::device::parse("cpu").unwrap();
    let model = Dinov2Model::random(Dinov2Config::vit_large_reg4(), 7, &device).unwrap();
    let x = Tensor::<4>::random([1, 3, 476, 476], Distribution::Normal(0.0, 1.0), &device);
    let out = model.forward(x.clone()).unwrap();
    assert_eq!(out.last_hidden_state.dims(), [1, 1161, 1024]);
    assert_eq!(out.pooler_output.dims(), [1, 1024]);
    let feats = model.patch_features(x).unwrap();
    assert_eq!(feats.dims(), [1, 1024, 34, 34]);
    let v = feats.into_data().try_into_vec::<f32>().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));
}

/// Full-size parity, when `LASTMETER_DINOV2_FULL` points at the output of
/// `tools/make_fixtures.py --full DIR` (1.2 GB; not in CI).
#[test]
fn parity_full_size() {
    let Some(dir) = std::env::var_os("LASTMETER_DINOV2_FULL") else {
        eprintln!("LASTMETER_DINOV2_FULL not set: full-size parity skipped");
        return;
    };
    let dir = std::path::PathBuf::from(dir);
    let tmp = common::tempdir();
    let out = tmp.path().join("out.safetensors");
    let device = lastmeter::device::parse("cpu").unwrap();
    infer::run(ModelKind::Dinov2, &dir.join("checkpoint"), &dir.join("inputs.safetensors"), &out, &device).unwrap();
    for (key, err) in common::compare_files(&out, &dir.join("expected.safetensors")) {
        eprintln!("full-size parity {key}: {err:.3e}");
        assert!(err <= 1e-4, "{key}: {err:e}");
    }
}
