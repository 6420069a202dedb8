//! DINOv2-with-registers parity against transformers, on every compiled backend.

use crate::common;

use burn::tensor::{Device, Distribution, Tensor};
use lastmeter::infer::ModelKind;
use lastmeter::models::dinov2::{Dinov2Config, Dinov2Model};

fn parity_on(name: &str, device: &Device, tol: f32) {
    for case in common::cases("dinov2") {
        common::infer_case_parity(ModelKind::Dinov2, &case, name, device, tol);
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
    common::full_size_parity("LASTMETER_DINOV2_FULL", ModelKind::Dinov2, 1e-4, common::rel_err_of);
}
