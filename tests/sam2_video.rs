//! SAM2.1's video model against transformers' `Sam2VideoModel` (streaming, one
//! box on frame 0, the rest tracked): every frame's outputs and stored memory on
//! every compiled backend, the memory-attention and memory-encoder inputs stage by
//! stage, `lastmeter infer sam2_video`, and the session's bad inputs.

use crate::common;

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor};
use lastmeter::checkpoint::{HostTensor, TensorFile, to_device, to_host, write_safetensors};
use lastmeter::infer::ModelKind;
use lastmeter::models::sam2::video::{Sam2VideoModel, VideoSession};
use lastmeter::nn::interpolate::{Filter, resize};

/// The model cases.
fn model_cases() -> Vec<PathBuf> {
    common::cases("sam2_video").into_iter().filter(|c| c.join("checkpoint").is_dir()).collect()
}

fn name(case: &Path) -> String {
    case.file_name().unwrap().to_string_lossy().into_owned()
}

fn take(file: &mut TensorFile, key: &str) -> HostTensor {
    file.take(key, &[]).unwrap_or_else(|e| panic!("{e}"))
}

fn f32s(t: &HostTensor) -> Vec<f32> {
    t.to_f32().unwrap()
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    to_host(t).unwrap().to_f32().unwrap()
}

/// Frame `t` of a leading-T tensor.
fn frame(t: &HostTensor, i: usize) -> Vec<f32> {
    let per = t.shape[1..].iter().product::<usize>();
    f32s(t)[i * per..(i + 1) * per].to_vec()
}

/// `[1, h, w, C]` -> `[C, h, w]`.
fn nhwc_to_chw(x: &[f32], h: usize, w: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    for p in 0..h * w {
        for ch in 0..c {
            out[ch * h * w + p] = x[p * c + ch];
        }
    }
    out
}

/// Checks `got` against `exp` by docs/DESIGN.md's error; returns the error.
fn check(label: &str, got: &[f32], exp: &[f32], tol: f32) -> f32 {
    assert_eq!(got.len(), exp.len(), "{label}: size");
    let err = common::rel_err(got, exp);
    assert!(err <= tol, "{label}: rel err {err:e} > {tol:e}");
    err
}

/// [`check`] for values stored in bfloat16 (the memory features, both sides rounded to bf16):
/// an f32 difference at rounding level can round to the neighbouring bf16 value; such
/// elements (adjacent bf16 numbers, at most 1 %) are counted, the rest held to `tol`.
fn check_bf16(label: &str, got: &[f32], exp: &[f32], tol: f32) -> f32 {
    assert_eq!(got.len(), exp.len(), "{label}: size");
    let scale = exp.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    let bits = |v: f32| i32::from(half::bf16::from_f32(v).to_bits() as i16);
    let (mut worst, mut flips) = (0.0f32, 0);
    for (g, e) in got.iter().zip(exp) {
        if (bits(*g) - bits(*e)).abs() == 1 && g.signum() == e.signum() {
            flips += 1;
        } else {
            worst = worst.max((g - e).abs() / scale);
        }
    }
    assert!(worst <= tol, "{label}: rel err {worst:e} > {tol:e}");
    assert!(flips * 100 <= got.len(), "{label}: {flips} of {} values a bf16 step away", got.len());
    if flips > 0 {
        eprintln!("{label}: {flips} of {} values one bf16 step away (an f32 difference at a rounding boundary)", got.len());
    }
    worst
}

/// The fixture's inputs: the frames `[T, 3, S, S]` as f32, and the box.
fn inputs(case: &Path) -> (usize, usize, Vec<f32>, [f32; 4]) {
    let mut inputs = TensorFile::open(case.join("inputs.safetensors")).unwrap();
    let px = take(&mut inputs, "pixel_values");
    let b = f32s(&take(&mut inputs, "input_boxes"));
    (px.shape[0], px.shape[2], f32s(&px), [b[0], b[1], b[2], b[3]])
}

fn frame_tensor(px: &[f32], t: usize, s: usize, device: &Device) -> Tensor<4> {
    to_device(px[t * 3 * s * s..(t + 1) * 3 * s * s].to_vec(), [1, 3, s, s], device)
}

/// Every frame's outputs and the memory the session stores, against transformers.
fn parity_on(backend: &str, device: &Device, tol: f32) {
    let cases = model_cases();
    assert!(cases.len() >= 2, "expected at least two video fixtures");
    for case in cases {
        let label = format!("{backend} {}", name(&case));
        let model = Sam2VideoModel::from_checkpoint(case.join("checkpoint"), device).unwrap();
        let (frames, s, px, prompt) = inputs(&case);
        let mut exp = TensorFile::open(case.join("expected.safetensors")).unwrap();
        let keys = ["pred_masks", "object_score_logits", "object_pointer", "iou_scores", "maskmem_features", "conditioned_features"];
        let e: Vec<HostTensor> = keys.iter().map(|k| take(&mut exp, k)).collect();
        let pos = take(&mut exp, "maskmem_pos_enc");
        let high = take(&mut exp, "high_res_masks");
        assert!(exp.remaining().is_empty(), "{label}: unchecked {:?}", exp.remaining());
        let mut worst = [0.0f32; 8];
        let mut session = VideoSession::new();
        for t in 0..frames {
            let out = model.track(&mut session, frame_tensor(&px, t, s, device), (t == 0).then_some(prompt)).unwrap();
            assert_eq!(out.conditioning, t == 0);
            let exp_score = frame(&e[1], t)[0];
            assert_eq!(out.object_present(), exp_score > 0.0, "{label} frame {t}: presence (score {} vs {exp_score})", out.object_score_logit);
            let m = session.memory(t).unwrap_or_else(|| panic!("{label}: frame {t} not held"));
            let [_, h, w, c] = out.conditioned_features.dims();
            let errs = [
                check(&format!("{label} t{t} pred_masks"), &out.pred_masks, &frame(&e[0], t), tol),
                check(&format!("{label} t{t} object_score_logits"), &[out.object_score_logit], &frame(&e[1], t), tol),
                check(&format!("{label} t{t} object_pointer"), &host(m.object_pointer.clone()), &frame(&e[2], t), tol),
                check(&format!("{label} t{t} iou_scores"), &[out.iou_score], &frame(&e[3], t), tol),
                check_bf16(&format!("{label} t{t} maskmem_features"), &host(m.memory.features.clone()), &frame(&e[4], t), tol),
                check(
                    &format!("{label} t{t} conditioned_features"),
                    &nhwc_to_chw(&host(out.conditioned_features.clone()), h, w, c),
                    &frame(&e[5], t),
                    tol,
                ),
                check(&format!("{label} t{t} maskmem_pos_enc"), &host(m.memory.pos_enc.clone()), &f32s(&pos), 1e-4),
                if t < 2 {
                    let up = resize(&out.pred_masks, 1, out.mask_hw, (s, s), Filter::Bilinear);
                    check(&format!("{label} t{t} high_res_masks"), &up, &frame(&high, t), tol)
                } else {
                    0.0
                },
            ];
            for (w, e) in worst.iter_mut().zip(errs) {
                *w = w.max(e);
            }
        }
        eprintln!(
            "parity {label} over {frames} frames: pred_masks {:.3e}, object_score_logits {:.3e}, object_pointer {:.3e}, iou {:.3e}, maskmem_features {:.3e}, conditioned_features {:.3e}",
            worst[0], worst[1], worst[2], worst[3], worst[4], worst[5]
        );
    }
}

#[test]
fn parity_every_backend() {
    for (backend, device, tol) in common::devices(1e-3) {
        parity_on(backend, &device, tol);
    }
}

/// The memory-attention inputs (the bank: spatial memories with their temporal
/// encodings, then the split object pointers) and the memory encoder's stages, on flex.
#[cfg(feature = "flex")]
#[test]
fn stages_flex() {
    let device = Device::flex();
    for case in model_cases() {
        let label = name(&case);
        let model = Sam2VideoModel::from_checkpoint(case.join("checkpoint"), &device).unwrap();
        let (frames, s, px, prompt) = inputs(&case);
        let mut st = TensorFile::open(case.join("stages.safetensors")).unwrap();
        let mut exp = TensorFile::open(case.join("expected.safetensors")).unwrap();
        let pred = take(&mut exp, "pred_masks");
        let mut session = VideoSession::new();
        for t in 0..frames {
            let key = format!("memory_attention_t{t}_memory");
            if st.contains(&key) {
                let bank = model.memory.bank(&model.image, &session, t).unwrap();
                let n_ptr = take(&mut st, &format!("memory_attention_t{t}_num_object_pointer_tokens"));
                let n_ptr = match n_ptr.data {
                    lastmeter::checkpoint::HostData::I64(v) => v[0] as usize,
                    other => panic!("{label}: num_object_pointer_tokens is {}", other.dtype_name()),
                };
                assert_eq!(bank.pointers, n_ptr, "{label} t{t}: pointer tokens");
                check_bf16(&format!("{label} t{t} memory"), &host(bank.memory), &f32s(&take(&mut st, &key)), 1e-3);
                check(&format!("{label} t{t} memory_pos"), &host(bank.pos), &f32s(&take(&mut st, &format!("memory_attention_t{t}_memory_pos"))), 1e-3);
                let emb = model.image.image_embeddings(frame_tensor(&px, t, s, &device)).unwrap();
                let vf = take(&mut st, &format!("memory_attention_t{t}_vision_features"));
                check(&format!("{label} t{t} vision_features"), &host(emb.features), &f32s(&vf), 1e-3);
            }
            if t == 0 {
                // The memory encoder on frame 0: the binarised prompt mask, scaled and biased.
                let emb = model.image.image_embeddings(frame_tensor(&px, 0, s, &device)).unwrap();
                let low = frame(&pred, 0);
                let (lh, lw) = (pred.shape[3], pred.shape[4]);
                let v = model.memory.video_config();
                let up: Vec<f32> = resize(&low, 1, (lh, lw), (s, s), Filter::Bilinear)
                    .into_iter()
                    .map(|x| f32::from(u8::from(x > 0.0)) * v.sigmoid_scale_for_mem_enc as f32 + v.sigmoid_bias_for_mem_enc as f32)
                    .collect();
                let mask = to_device(up, [1, 1, s, s], &device);
                let enc = model.memory.memory_encoder();
                let down = enc.downsample_mask(mask.clone());
                let [_, h, w, c] = down.dims();
                check(&format!("{label} mask_downsampler"), &nhwc_to_chw(&host(down), h, w, c), &f32s(&take(&mut st, "memory_encoder_t0_mask_downsampler")), 1e-3);
                let (fused, projected) = enc.fuse(emb.features, mask).unwrap();
                check(&format!("{label} fuser"), &nhwc_to_chw(&host(fused), h, w, c), &f32s(&take(&mut st, "memory_encoder_t0_fuser")), 1e-3);
                let all = take(&mut st, "memory_encoder_features");
                let k = projected.dims()[3];
                check(&format!("{label} memory_encoder t0"), &nhwc_to_chw(&host(projected), h, w, k), &frame(&all, 0), 1e-3);
            }
            model.track(&mut session, frame_tensor(&px, t, s, &device), (t == 0).then_some(prompt)).unwrap();
        }
        for key in st.remaining() {
            // Stages not compared one by one are covered through the frames' outputs.
            assert!(key.starts_with("memory_attention_vision_pos") || key.starts_with("multimask_iou") || key == "memory_encoder_features", "{label}: unchecked stage {key}");
        }
    }
}

/// `lastmeter infer sam2_video` (a video known in advance, `propagate_in_video_iterator`):
/// the same masks and scores as the stream, since the videos are longer than the pointer reach.
#[cfg(feature = "flex")]
#[test]
fn infer_matches_transformers() {
    let device = Device::flex();
    for case in model_cases() {
        let tmp = common::tempdir();
        let (frames, s, px, prompt) = inputs(&case);
        let inputs = tmp.path().join("in.safetensors");
        write_safetensors(
            &inputs,
            &[
                ("pixel_values".into(), HostTensor::f32(vec![frames, 3, s, s], px)),
                ("input_boxes".into(), HostTensor::f32(vec![1, 1, 4], prompt.to_vec())),
            ],
        )
        .unwrap();
        let out = tmp.path().join("out.safetensors");
        lastmeter::infer::run(ModelKind::Sam2Video, &case.join("checkpoint"), &inputs, &out, &device).unwrap();
        let mut got = TensorFile::open(&out).unwrap();
        let mut exp = TensorFile::open(case.join("expected.safetensors")).unwrap();
        let masks = take(&mut got, "pred_masks");
        let e = take(&mut exp, "pred_masks");
        assert_eq!(masks.shape, vec![frames, 1, e.shape[3], e.shape[4]]);
        let err = check(&format!("infer {} pred_masks", name(&case)), &f32s(&masks), &f32s(&e), 1e-3);
        let scores = take(&mut got, "object_score_logits");
        assert_eq!(scores.shape, vec![frames, 1]);
        check(&format!("infer {} object_score_logits", name(&case)), &f32s(&scores), &f32s(&take(&mut exp, "object_score_logits")), 1e-3);
        eprintln!("parity infer {}: pred_masks {err:.3e}", name(&case));
    }
}

/// A tracked frame before any prompt, a batch of frames, and wrong pixel sizes are errors.
#[cfg(feature = "flex")]
#[test]
fn session_misuse_is_a_clear_error() {
    let device = Device::flex();
    let case = &model_cases()[0];
    let model = Sam2VideoModel::from_checkpoint(case.join("checkpoint"), &device).unwrap();
    let (_, s, px, prompt) = inputs(case);
    let mut session = VideoSession::new();
    let e = model.track(&mut session, frame_tensor(&px, 0, s, &device), None).unwrap_err().to_string();
    assert!(e.contains("before any prompt"), "{e}");
    assert_eq!(session.frames(), 0);
    let two = to_device(px[..2 * 3 * s * s].to_vec(), [2, 3, s, s], &device);
    let e = model.track(&mut session, two, Some(prompt)).unwrap_err().to_string();
    assert!(e.contains("one frame at a time"), "{e}");
    let small = to_device(vec![0.0; 3 * 8 * 8], [1, 3, 8, 8], &device);
    let e = model.track(&mut session, small, Some(prompt)).unwrap_err().to_string();
    assert!(e.contains("pixel_values"), "{e}");
    assert_eq!(session.frames(), 0, "nothing entered the session");
}

/// The image model loads a video checkpoint (its video tensors dropped), and gives the
/// video model's prompted-frame mask when the object is present.
#[cfg(feature = "flex")]
#[test]
fn image_model_loads_a_video_checkpoint() {
    let device = Device::flex();
    for case in model_cases() {
        let image = lastmeter::models::sam2::Sam2Model::from_checkpoint(case.join("checkpoint"), &device).unwrap();
        let (_, s, px, prompt) = inputs(&case);
        let pred = image.forward(frame_tensor(&px, 0, s, &device), &prompt, 1).unwrap();
        let mut exp = TensorFile::open(case.join("expected.safetensors")).unwrap();
        let e = take(&mut exp, "pred_masks");
        let score = f32s(&take(&mut exp, "object_score_logits"))[0];
        if score > 0.0 {
            check(&format!("{} image model on frame 0", name(&case)), &host(pred.pred_masks), &frame(&e, 0), 1e-3);
        }
    }
}

/// Full-size parity (sam2.1-hiera-large architecture, random weights) when
/// `LASTMETER_SAM2_VIDEO_FULL` names a directory `tools/make_fixtures.py --model sam2_video --full` wrote.
#[test]
fn parity_full_size() {
    let Some(dir) = std::env::var_os("LASTMETER_SAM2_VIDEO_FULL") else {
        eprintln!("LASTMETER_SAM2_VIDEO_FULL not set: full-size parity skipped");
        return;
    };
    let dir = PathBuf::from(dir);
    let device = lastmeter::device::parse("cpu").unwrap();
    let model = Sam2VideoModel::from_checkpoint(dir.join("checkpoint"), &device).unwrap();
    let (frames, s, px, prompt) = inputs(&dir);
    let mut exp = TensorFile::open(dir.join("expected.safetensors")).unwrap();
    let masks = take(&mut exp, "pred_masks");
    let scores = take(&mut exp, "object_score_logits");
    let features = take(&mut exp, "maskmem_features");
    let mut session = VideoSession::new();
    let mut worst = [0.0f32; 3];
    for t in 0..frames {
        let out = model.track(&mut session, frame_tensor(&px, t, s, &device), (t == 0).then_some(prompt)).unwrap();
        let m = session.memory(t).unwrap();
        worst[0] = worst[0].max(check(&format!("full t{t} pred_masks"), &out.pred_masks, &frame(&masks, t), 1e-3));
        worst[1] = worst[1].max(check(&format!("full t{t} object_score_logits"), &[out.object_score_logit], &frame(&scores, t), 1e-3));
        worst[2] = worst[2].max(check_bf16(&format!("full t{t} maskmem_features"), &host(m.memory.features.clone()), &frame(&features, t), 1e-3));
    }
    eprintln!("parity full-size sam2_video over {frames} frames: pred_masks {:.3e}, object_score_logits {:.3e}, maskmem_features {:.3e}", worst[0], worst[1], worst[2]);
}
