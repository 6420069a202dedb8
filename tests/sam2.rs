//! SAM2.1 parity against transformers (model, stage by stage, and the processor),
//! on every compiled backend, plus the real hiera-large architecture's shapes.

use crate::common;

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Distribution, Tensor};
use lastmeter::checkpoint::{HostTensor, TensorFile, to_device, to_host};
use lastmeter::infer::ModelKind;
use lastmeter::models::sam2::processing::{postprocess_masks, preprocess, resize_u8_bilinear_aa, scale_boxes};
use lastmeter::models::sam2::{Sam2Config, Sam2Model};

/// The model cases (those with a checkpoint).
fn model_cases() -> Vec<PathBuf> {
    common::cases("sam2").into_iter().filter(|c| c.join("checkpoint").is_dir()).collect()
}

fn name(case: &Path) -> String {
    case.file_name().unwrap().to_string_lossy().into_owned()
}

fn parity_on(backend: &str, device: &Device, tol: f32) {
    let cases = model_cases();
    assert!(cases.len() >= 2, "expected at least two model fixtures");
    for case in cases {
        common::infer_case_parity(ModelKind::Sam2, &case, backend, device, tol);
    }
}

#[cfg(feature = "flex")]
#[test]
fn parity_flex() {
    parity_on("flex", &Device::flex(), 1e-3);
}

#[cfg(feature = "ndarray")]
#[test]
fn parity_ndarray() {
    parity_on("ndarray", &lastmeter::device::ndarray(), 1e-3);
}

#[cfg(feature = "wgpu")]
#[test]
fn parity_wgpu() {
    let Some(device) = common::wgpu_device() else { return };
    parity_on("wgpu", &device, 1e-2);
}

fn take(file: &mut TensorFile, key: &str) -> HostTensor {
    file.take(key, &[]).unwrap_or_else(|e| panic!("{e}"))
}

fn check(label: &str, got: &[f32], exp: &HostTensor, tol: f32) {
    let e = exp.to_f32().unwrap();
    assert_eq!(got.len(), e.len(), "{label}: size");
    let err = common::rel_err(got, &e);
    eprintln!("stage {label}: max rel err {err:.3e}");
    assert!(err <= tol, "{label}: rel err {err:e} > {tol:e}");
}

/// `[B, H, W, C]` host data -> `[B, C, H, W]`.
fn nhwc_to_nchw(t: &HostTensor) -> Vec<f32> {
    let [b, h, w, c] = t.shape[..] else { panic!("4-D expected") };
    let d = t.to_f32().unwrap();
    let mut out = vec![0.0; d.len()];
    for bi in 0..b {
        for p in 0..h * w {
            for ci in 0..c {
                out[(bi * c + ci) * h * w + p] = d[(bi * h * w + p) * c + ci];
            }
        }
    }
    out
}

/// Each stage against the intermediate tensors transformers produced (flex), to
/// locate a mismatch: trunk stages, FPN-derived embeddings, positional grids,
/// prompt embeddings, every mask token before selection.
#[cfg(feature = "flex")]
#[test]
fn stages_flex() {
    let device = Device::flex();
    for case in model_cases() {
        let label = name(&case);
        let model = Sam2Model::from_checkpoint(case.join("checkpoint"), &device).unwrap();
        let mut inputs = TensorFile::open(case.join("inputs.safetensors")).unwrap();
        let mut st = TensorFile::open(case.join("stages.safetensors")).unwrap();
        let px = take(&mut inputs, "pixel_values");
        let boxes = take(&mut inputs, "input_boxes");
        let shape: [usize; 4] = px.shape.clone().try_into().unwrap();
        let x = to_device(px.to_f32().unwrap(), shape, &device);
        for (i, s) in model.trunk(x.clone()).unwrap().into_iter().enumerate() {
            let exp = take(&mut st, &format!("backbone_stage{i}"));
            assert_eq!(s.dims().to_vec(), exp.shape, "{label} stage {i} shape");
            check(&format!("{label} backbone_stage{i}"), &to_host(s).unwrap().to_f32().unwrap(), &exp, 1e-3);
        }
        let emb = model.image_embeddings(x).unwrap();
        for (key, t) in [("image_embeddings", &emb.image), ("feat_s0", &emb.feat_s0), ("feat_s1", &emb.feat_s1)] {
            let got = nhwc_to_nchw(&to_host(t.clone()).unwrap());
            check(&format!("{label} {key}"), &got, &take(&mut st, key), 1e-3);
        }
        check(&format!("{label} image_positional_embeddings"), model.image_positional_embeddings(), &take(&mut st, "image_positional_embeddings"), 1e-4);
        let pos = take(&mut st, "neck_position_encoding");
        let (h, w) = (pos.shape[2], pos.shape[3]);
        check(&format!("{label} neck_position_encoding"), &model.neck().position_encoding(h, w), &pos, 1e-4);
        let b = boxes.to_f32().unwrap();
        let n = boxes.shape[1];
        check(&format!("{label} sparse_embeddings"), &model.sparse_embeddings(&b).unwrap(), &take(&mut st, "sparse_embeddings"), 1e-4);
        let dense = take(&mut st, "dense_embeddings");
        let no_mask = model.prompt_encoder().no_mask_embedding();
        let per_channel = dense.shape[2] * dense.shape[3];
        let broadcast: Vec<f32> = (0..dense.shape[0] * dense.shape[1]).flat_map(|i| vec![no_mask[i % no_mask.len()]; per_channel]).collect();
        check(&format!("{label} dense_embeddings"), &broadcast, &dense, 0.0);
        let pred = model.predict(&emb, &b, n).unwrap();
        check(&format!("{label} all_masks"), &to_host(pred.all_masks).unwrap().to_f32().unwrap(), &take(&mut st, "all_masks"), 1e-3);
        check(&format!("{label} all_iou_scores"), &to_host(pred.all_iou_scores).unwrap().to_f32().unwrap(), &take(&mut st, "all_iou_scores"), 1e-3);
        assert!(st.remaining().is_empty(), "{label}: unchecked stages {:?}", st.remaining());
    }
}

/// Image embeddings computed once serve several prompt sets, and each box's
/// result does not depend on the other boxes decoded with it.
#[cfg(feature = "flex")]
#[test]
fn embeddings_reused_across_prompts() {
    let device = Device::flex();
    let case = &model_cases()[0];
    let model = Sam2Model::from_checkpoint(case.join("checkpoint"), &device).unwrap();
    let mut inputs = TensorFile::open(case.join("inputs.safetensors")).unwrap();
    let px = take(&mut inputs, "pixel_values");
    let boxes = take(&mut inputs, "input_boxes");
    let [b, n, _] = boxes.shape[..] else { panic!() };
    let all = boxes.to_f32().unwrap();
    let shape: [usize; 4] = px.shape.clone().try_into().unwrap();
    let emb = model.image_embeddings(to_device(px.to_f32().unwrap(), shape, &device)).unwrap();
    let together = to_host(model.predict(&emb, &all, n).unwrap().pred_masks).unwrap().to_f32().unwrap();
    let per_mask = together.len() / (b * n);
    for k in 0..n {
        let one: Vec<f32> = (0..b).flat_map(|bi| all[(bi * n + k) * 4..][..4].to_vec()).collect();
        let alone = to_host(model.predict(&emb, &one, 1).unwrap().pred_masks).unwrap().to_f32().unwrap();
        for bi in 0..b {
            let a = &alone[bi * per_mask..][..per_mask];
            let t = &together[(bi * n + k) * per_mask..][..per_mask];
            let err = common::rel_err(a, t);
            assert!(err <= 1e-5, "box {k} of image {bi}: {err:e}");
        }
    }
}

/// Bad inputs are errors, not panics.
#[cfg(feature = "flex")]
#[test]
fn bad_inputs_are_errors() {
    let device = Device::flex();
    let case = &model_cases()[0];
    let model = Sam2Model::from_checkpoint(case.join("checkpoint"), &device).unwrap();
    let s = model.input_size();
    let wrong = Tensor::<4>::zeros([1, 3, s + 16, s + 16], &device);
    let e = model.image_embeddings(wrong).unwrap_err().to_string();
    assert!(e.contains("pixel_values") && e.contains(&s.to_string()), "{e}");
    let emb = model.image_embeddings(Tensor::<4>::zeros([1, 3, s, s], &device)).unwrap();
    assert!(model.predict(&emb, &[1.0, 2.0, 3.0], 1).is_err());
    assert!(model.predict(&emb, &[], 0).is_err());
    assert!(model.predict(&emb, &[0.0, 0.0, f32::NAN, 4.0], 1).is_err());
}

fn load_png(path: &Path) -> image::RgbImage {
    image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8()
}

/// `Sam2Processor` on a real photograph (451x300): the uint8 resize exactly, the
/// normalised pixel values, the box scaling; `post_process_masks` exactly.
#[test]
fn processor_parity() {
    let dir = common::fixture_root("sam2").join("processor_chelsea");
    let photo = load_png(&dir.join("photo.png"));
    let (w, h) = photo.dimensions();
    let (h, w) = (h as usize, w as usize);
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
    let boxes: Vec<f32> = meta["boxes"][0].as_array().unwrap().iter().flat_map(|b| b.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32)).collect();
    let mut exp = TensorFile::open(dir.join("expected.safetensors")).unwrap();
    for size in [1024usize, 256] {
        let want = load_png(&dir.join(format!("resized_{size}.png")));
        let got = resize_u8_bilinear_aa(photo.as_raw(), 3, (h, w), (size, size));
        let diff = got.iter().zip(want.as_raw()).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "{size}: {diff} resized values differ from torchvision's");
        let pv = preprocess(&photo, size);
        // The processor's own float output at every (size/8)-th row.
        let rows = take(&mut exp, &format!("pixel_values_rows_{size}"));
        let step = (size / 8).max(1);
        let picked: Vec<f32> = (0..3).flat_map(|c| (0..size).step_by(step).flat_map(move |y| (0..size).map(move |x| (c, y, x)))).map(|(c, y, x)| pv[(c * size + y) * size + x]).collect();
        let err = common::rel_err(&picked, &rows.to_f32().unwrap());
        eprintln!("processor pixel_values {size}: max rel err {err:.3e}");
        assert!(err <= 1e-6, "{size}: pixel_values rel err {err:e}");
        let sb = take(&mut exp, &format!("input_boxes_{size}"));
        let err = common::rel_err(&scale_boxes(&boxes, (h, w), size), &sb.to_f32().unwrap());
        assert!(err <= 1e-6, "{size}: input_boxes rel err {err:e}");
    }
    let mut inputs = TensorFile::open(dir.join("inputs.safetensors")).unwrap();
    let low = take(&mut inputs, "low_res_masks");
    let n = low.shape[1];
    let (lh, lw) = (low.shape[3], low.shape[4]);
    let masks = postprocess_masks(&low.to_f32().unwrap(), n, (lh, lw), (h, w));
    for i in 0..n {
        let want = image::open(dir.join(format!("post_mask_{i}.png"))).unwrap().to_luma8();
        let got = &masks[i * h * w..][..h * w];
        let diff = got.iter().zip(want.as_raw()).filter(|(g, wv)| **g != (**wv > 127)).count();
        assert_eq!(diff, 0, "mask {i}: {diff} pixels differ from post_process_masks");
    }
}

/// The whole pipeline on the photograph with the `hiera4_s128` model: processor,
/// model, post-processing, against transformers. Low-resolution logits and IoU at
/// the parity bar; the full-size masks exactly, except where the expected
/// upsampled logit is within the parity bar of the threshold.
#[cfg(feature = "flex")]
#[test]
fn pipeline_parity() {
    let device = Device::flex();
    let dir = common::fixture_root("sam2").join("processor_chelsea");
    let model = Sam2Model::from_checkpoint(common::fixture_root("sam2").join("hiera4_s128").join("checkpoint"), &device).unwrap();
    let photo = load_png(&dir.join("photo.png"));
    let (w, h) = photo.dimensions();
    let (h, w) = (h as usize, w as usize);
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("case.json")).unwrap()).unwrap();
    let boxes: Vec<f32> = meta["boxes"][0].as_array().unwrap().iter().flat_map(|b| b.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32)).collect();
    let n = boxes.len() / 4;
    let mut exp = TensorFile::open(dir.join("expected.safetensors")).unwrap();
    let exp_low = take(&mut exp, "pipeline_pred_masks");
    let exp_iou = take(&mut exp, "pipeline_iou_scores");

    let s = model.input_size();
    let px = to_device(preprocess(&photo, s), [1, 3, s, s], &device);
    let emb = model.image_embeddings(px).unwrap();
    let pred = model.predict(&emb, &scale_boxes(&boxes, (h, w), s), n).unwrap();
    check("pipeline pred_masks", &to_host(pred.pred_masks).unwrap().to_f32().unwrap(), &exp_low, 1e-3);
    check("pipeline iou_scores", &to_host(pred.iou_scores).unwrap().to_f32().unwrap(), &exp_iou, 1e-3);

    let seg = model.segment(&photo, &boxes).unwrap();
    assert_eq!(seg.size, (h, w));
    check("segment iou_scores", &seg.iou_scores, &exp_iou, 1e-3);
    let (lh, lw) = (exp_low.shape[3], exp_low.shape[4]);
    let low = exp_low.to_f32().unwrap();
    let scale = low.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    let upsampled = lastmeter::nn::interpolate::resize(&low, n, (lh, lw), (h, w), lastmeter::nn::interpolate::Filter::Bilinear);
    for i in 0..n {
        let want = image::open(dir.join(format!("pipeline_mask_{i}.png"))).unwrap().to_luma8();
        let mut flips = 0;
        for p in 0..h * w {
            if seg.masks[i * h * w + p] != (want.as_raw()[p] > 127) {
                let v = upsampled[i * h * w + p];
                assert!(v.abs() <= 1e-3 * scale, "mask {i} pixel {p}: differs where the expected logit is {v}");
                flips += 1;
            }
        }
        eprintln!("pipeline mask {i}: {flips} pixels on the threshold differ");
    }
}

/// `lastmeter infer sam2` with bad inputs: one clear line, non-zero exit, no OUT.
#[test]
fn cli_errors() {
    let case = common::fixture_root("sam2").join("hiera4_s128");
    let tmp = common::tempdir();
    let run = |inputs: &Path| common::infer_cli("sam2", &case.join("checkpoint"), inputs, tmp.path());
    let mut file = TensorFile::open(case.join("inputs.safetensors")).unwrap();
    let px = take(&mut file, "pixel_values");
    let boxes = take(&mut file, "input_boxes");
    let bad_boxes = HostTensor::f32(vec![boxes.shape[0], 3, 2], vec![1.0; boxes.shape[0] * 6]);
    let small_px = HostTensor::f32(vec![1, 3, 64, 64], vec![0.0; 3 * 64 * 64]);
    for (label, tensors, needles) in [
        ("boxes shape", vec![("pixel_values", px.clone()), ("input_boxes", bad_boxes)], vec!["input_boxes", "[2, N>=1, 4]"]),
        ("pixel size", vec![("pixel_values", small_px), ("input_boxes", boxes.clone())], vec!["pixel_values", "128"]),
        ("missing boxes", vec![("pixel_values", px.clone())], vec!["input_boxes"]),
    ] {
        let path = tmp.path().join("in.safetensors");
        let list: Vec<(String, HostTensor)> = tensors.into_iter().map(|(k, t)| (k.to_string(), t)).collect();
        lastmeter::checkpoint::write_safetensors(&path, &list).unwrap();
        let (ok, stderr, out) = run(&path);
        assert!(!ok && !out, "{label}: expected a failure without output");
        for needle in needles {
            assert!(stderr.contains(needle), "{label}: stderr lacks {needle:?}: {stderr}");
        }
        assert_eq!(stderr.trim().lines().count(), 1, "{label}: one line expected: {stderr}");
    }
    let (ok, stderr, out) = run(&case.join("inputs.safetensors"));
    assert!(ok && out, "fixture inputs should succeed: {stderr}");
}

/// The video-model tensors a hub SAM2 checkpoint may carry are skipped, as
/// transformers skips them; any other unknown tensor is an error.
#[cfg(feature = "flex")]
#[test]
fn video_tensors_ignored_unknown_rejected() {
    let device = Device::flex();
    let src = common::fixture_root("sam2").join("hiera4_s128").join("checkpoint");
    let config: Sam2Config = serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap()).unwrap();
    let load = |extra: &[&str]| {
        let mut file = TensorFile::open(src.join("model.safetensors")).unwrap();
        let mut tensors: std::collections::BTreeMap<String, HostTensor> =
            file.remaining().into_iter().map(|k| (k.clone(), file.take(&k, &[]).unwrap())).collect();
        for k in extra {
            tensors.insert(k.to_string(), HostTensor::f32(vec![2, 3], vec![0.5; 6]));
        }
        let w = lastmeter::checkpoint::Weights::new(TensorFile::from_tensors("<edited>", tensors), &device);
        Sam2Model::load(&w, config.clone()).and_then(|_| w.finish())
    };
    load(&["memory_attention.layers.0.self_attn.q_proj.weight", "mask_downsample.weight", "no_object_pointer", "occlusion_spatial_embedding_parameter"])
        .unwrap();
    let e = load(&["mask_decoder.extra.weight"]).unwrap_err().to_string();
    assert!(e.contains("mask_decoder.extra.weight"), "{e}");
}

/// The real `facebook/sam2.1-hiera-large` architecture (random weights) at
/// 1024x1024, one box: shapes and finiteness.
#[test]
fn hiera_large_shapes() {
    let device = lastmeter::device::parse("cpu").unwrap();
    let start = std::time::Instant::now();
    let model = Sam2Model::random(Sam2Config::hiera_large(), 3, &device).unwrap();
    let x = Tensor::<4>::random([1, 3, 1024, 1024], Distribution::Normal(0.0, 1.0), &device);
    let emb = model.image_embeddings(x).unwrap();
    assert_eq!(emb.image.dims(), [1, 64, 64, 256]);
    assert_eq!(emb.feat_s0.dims(), [1, 256, 256, 32]);
    assert_eq!(emb.feat_s1.dims(), [1, 128, 128, 64]);
    let pred = model.predict(&emb, &[100.0, 200.0, 600.0, 900.0], 1).unwrap();
    assert_eq!(pred.pred_masks.dims(), [1, 1, 1, 256, 256]);
    assert_eq!(pred.iou_scores.dims(), [1, 1, 1]);
    let v = to_host(pred.pred_masks).unwrap().to_f32().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));
    eprintln!("hiera-large 1024x1024 (load + image embeddings + 1 box) on CPU: {:.1} s", start.elapsed().as_secs_f64());
}

/// Full-size parity, when `LASTMETER_SAM2_FULL` points at the output of
/// `cd tools && python -c "from fixtures import sam2; sam2.make_full('DIR')"`
/// (0.9 GB; not in CI).
#[test]
fn parity_full_size() {
    common::full_size_parity("LASTMETER_SAM2_FULL", ModelKind::Sam2, 1e-3, common::rel_err_of);
}
