//! OWLv2 against transformers 5.27.1: the detector on every compiled backend, the CLIP
//! tokenizer, pre-processing on a real photograph, post-processing and the box choice.

use crate::common;

use std::io::Read;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Distribution, Tensor};
use lastmeter::checkpoint::{TensorFile, to_device};
use lastmeter::infer::{self, ModelKind};
use lastmeter::models::owlv2::processing::{self, Detection};
use lastmeter::models::owlv2::{ClipTokenizer, Owlv2Config, Owlv2ForObjectDetection, TextInput};

/// Fixture cases of the detector (directories with a checkpoint).
fn model_cases() -> Vec<PathBuf> {
    common::cases("owlv2").into_iter().filter(|c| c.join("checkpoint").is_dir()).collect()
}

/// Relative error as docs/DESIGN.md defines it, except that entries transformers sets to the most
/// negative f32 (padded queries) must be exactly that and are left out of the scale, which they
/// would otherwise make meaningless.
fn masked_rel_err(key: &str, got: &[f32], exp: &[f32]) -> f32 {
    assert_eq!(got.len(), exp.len(), "{key}: length");
    let (mut g, mut e) = (Vec::new(), Vec::new());
    for (&a, &b) in got.iter().zip(exp) {
        if b == f32::MIN {
            assert_eq!(a, f32::MIN, "{key}: a padded query's logit must be f32::MIN");
        } else {
            g.push(a);
            e.push(b);
        }
    }
    common::rel_err(&g, &e)
}

fn compare(got: &Path, expected: &Path) -> Vec<(String, f32)> {
    common::compare_files_by(got, expected, masked_rel_err)
}

fn parity_on(name: &str, device: &Device, tol: f32) {
    let cases = model_cases();
    assert!(cases.len() >= 3, "expected the three committed detector cases");
    for case in cases {
        let dir = common::tempdir();
        let (ckpt, inputs) = (case.join("checkpoint"), case.join("inputs.safetensors"));
        common::infer_parity(ModelKind::Owlv2, &case, (&ckpt, &inputs), dir.path(), (name, device, tol), masked_rel_err);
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

fn host(t: Tensor<3>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

/// The split API: text embedded once, then reused; intermediate results match transformers'
/// `text_embeds` and `image_embeds`, and the outputs match the one-call forward.
#[test]
fn text_embeddings_reused_across_frames() {
    let device = lastmeter::device::parse("cpu").unwrap();
    for case in model_cases() {
        let model = Owlv2ForObjectDetection::from_checkpoint(case.join("checkpoint"), &device).unwrap();
        let mut inputs = TensorFile::open(case.join("inputs.safetensors")).unwrap();
        let px = inputs.take("pixel_values", &[]).unwrap();
        let ids = inputs.take("input_ids", &[]).unwrap();
        let mask = inputs.take("attention_mask", &[]).unwrap();
        let as_i64 = |t: &lastmeter::checkpoint::HostTensor| match &t.data {
            lastmeter::checkpoint::HostData::I64(v) => v.clone(),
            other => panic!("{other:?}"),
        };
        let text = TextInput { input_ids: as_i64(&ids), attention_mask: as_i64(&mask), rows: ids.shape[0], len: ids.shape[1] };
        let queries = model.encode_text(&text).unwrap();
        let mut extra = TensorFile::open(case.join("expected_extra.safetensors")).unwrap();
        let exp_text = extra.take("text_embeds", &[]).unwrap().to_f32().unwrap();
        let got_text = queries.embeds.clone().into_data().try_into_vec::<f32>().unwrap();
        let err = common::rel_err(&got_text, &exp_text);
        assert!(err <= 1e-3, "{}: text_embeds rel err {err:e}", case.display());

        let shape: [usize; 4] = px.shape.clone().try_into().unwrap();
        let b = shape[0];
        let x = to_device(px.to_f32().unwrap(), shape, &device);
        let feats = model.image_features(x.clone()).unwrap();
        let exp_img = extra.take("image_embeds", &[]).unwrap();
        let err = common::rel_err(&host(feats.clone()), &exp_img.to_f32().unwrap());
        assert!(err <= 1e-3, "{}: image_embeds rel err {err:e}", case.display());

        // Two "frames" with the same text embeddings give the one-call forward's results.
        let whole = model.forward(x.clone(), &text).unwrap();
        for _ in 0..2 {
            let out = model.detect(x.clone(), &queries).unwrap();
            assert_eq!(host(out.logits), host(whole.logits.clone()));
            assert_eq!(host(out.pred_boxes), host(whole.pred_boxes.clone()));
        }
        // Queries shared by all images: repeat() lays them out as B * Q rows.
        let q = text.rows / b;
        let first = lastmeter::models::owlv2::TextEmbeds {
            embeds: queries.embeds.clone().narrow(0, 0, q),
            valid: queries.valid[..q].to_vec(),
        };
        let shared = model.heads(feats, &first.repeat(b)).unwrap();
        assert_eq!(shared.logits.dims(), [b, model.config.vision_config.num_patches(), q]);
    }
}

/// `lastmeter infer owlv2` through the binary: outputs as docs/DESIGN.md names them; a bad input
/// is one line on stderr and a non-zero exit.
#[test]
fn cli_infer_owlv2() {
    let case = common::fixture_root("owlv2").join("one_image_bf16");
    let dir = common::tempdir();
    let out = dir.path().join("out.safetensors");
    let run = |inputs: &Path| common::infer_cli("owlv2", &case.join("checkpoint"), inputs, dir.path());
    let (ok, stderr, _) = run(&case.join("inputs.safetensors"));
    assert!(ok, "{stderr}");
    for (key, err) in compare(&out, &case.join("expected.safetensors")) {
        assert!(err <= 1e-3, "{key}: {err:e}");
    }
    std::fs::remove_file(&out).unwrap();
    // The checkpoint given as inputs: wrong tensors.
    let (ok, stderr, written) = run(&case.join("checkpoint").join("model.safetensors"));
    assert!(!ok && !written);
    assert!(stderr.contains("pixel_values") && stderr.trim().lines().count() == 1, "{stderr}");
}

/// Bad inputs are errors naming the tensor, never panics.
#[test]
fn bad_inputs_are_errors() {
    let device = lastmeter::device::parse("cpu").unwrap();
    let case = common::fixture_root("owlv2").join("two_images_f16");
    let mut file = TensorFile::open(case.join("inputs.safetensors")).unwrap();
    let mut tensors: std::collections::BTreeMap<String, lastmeter::checkpoint::HostTensor> =
        file.remaining().into_iter().map(|k| { let t = file.take(&k, &[]).unwrap(); (k, t) }).collect();
    let dir = common::tempdir();
    let run = |tensors: &std::collections::BTreeMap<String, lastmeter::checkpoint::HostTensor>| {
        let inp = dir.path().join("in.safetensors");
        write_any(&inp, tensors);
        let out = dir.path().join("out.safetensors");
        let r = infer::run(ModelKind::Owlv2, &case.join("checkpoint"), &inp, &out, &device);
        assert!(!out.exists(), "a failed run left an output");
        r.err().map(|e| e.to_string())
    };
    // A token id outside the vocabulary.
    let mut bad = tensors.clone();
    if let lastmeter::checkpoint::HostData::I64(v) = &mut bad.get_mut("input_ids").unwrap().data {
        v[3] = 49408;
    }
    let e = run(&bad).expect("out-of-range id must fail");
    assert!(e.contains("input_ids") && e.contains("49408"), "{e}");
    // Rows that are not a multiple of the images.
    let mut bad = tensors.clone();
    for k in ["input_ids", "attention_mask"] {
        let t = bad.get_mut(k).unwrap();
        if let lastmeter::checkpoint::HostData::I64(v) = &mut t.data {
            v.truncate(5 * 16);
        }
        t.shape = vec![5, 16];
    }
    let e = run(&bad).expect("5 queries for 2 images must fail");
    assert!(e.contains("input_ids") && e.contains("[5, 16]"), "{e}");
    // A wrong image size.
    let px = tensors.get_mut("pixel_values").unwrap();
    px.shape = vec![2, 3, 32, 128];
    let e = run(&tensors).expect("a 32x128 image must fail");
    assert!(e.contains("pixel_values") && e.contains("64"), "{e}");
}

/// Writes f32 / i64 tensors (the crate's writer is f32-only).
fn write_any(path: &Path, tensors: &std::collections::BTreeMap<String, lastmeter::checkpoint::HostTensor>) {
    use safetensors::Dtype;
    let bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, t)| match &t.data {
            lastmeter::checkpoint::HostData::I64(v) => (k.clone(), Dtype::I64, t.shape.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            _ => (k.clone(), Dtype::F32, t.shape.clone(), t.to_f32().unwrap().iter().flat_map(|x| x.to_le_bytes()).collect()),
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(k, d, s, b)| (k.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(path, safetensors::tensor::serialize(views, None).unwrap()).unwrap();
}

// ------------------------------------------------------------------ tokenizer

fn gunzip(path: &Path) -> String {
    let mut s = String::new();
    flate2::read::GzDecoder::new(std::fs::File::open(path).unwrap()).read_to_string(&mut s).unwrap();
    s
}

/// The committed files as Hugging Face writes them: `(dir with vocab.json + merges.txt +
/// tokenizer_config.json, dir with tokenizer.json + tokenizer_config.json)`.
fn tokenizer_dirs(root: &Path) -> (PathBuf, PathBuf) {
    let src = common::fixture_root("owlv2").join("tokenizer");
    let vocab = gunzip(&src.join("vocab.json.gz"));
    let merges = gunzip(&src.join("merges.txt.gz"));
    let a = root.join("vocab_merges");
    std::fs::create_dir_all(&a).unwrap();
    std::fs::write(a.join("vocab.json"), &vocab).unwrap();
    std::fs::write(a.join("merges.txt"), &merges).unwrap();
    std::fs::copy(src.join("tokenizer_config.json"), a.join("tokenizer_config.json")).unwrap();
    // tokenizer.json = transformers' file with its vocabulary and merges put back.
    let mut json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(src.join("tokenizer_skeleton.json")).unwrap()).unwrap();
    json["model"]["vocab"] = serde_json::from_str(&vocab).unwrap();
    json["model"]["merges"] = merges
        .lines()
        .skip(1)
        .filter(|l| !l.is_empty())
        .map(|l| {
            let (x, y) = l.split_once(' ').unwrap();
            serde_json::json!([x, y])
        })
        .collect();
    let b = root.join("tokenizer_json");
    std::fs::create_dir_all(&b).unwrap();
    std::fs::write(b.join("tokenizer.json"), serde_json::to_string(&json).unwrap()).unwrap();
    std::fs::copy(src.join("tokenizer_config.json"), b.join("tokenizer_config.json")).unwrap();
    (a, b)
}

#[test]
fn tokenizer_parity() {
    let tmp = common::tempdir();
    let (vocab_dir, json_dir) = tokenizer_dirs(tmp.path());
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(common::fixture_root("owlv2").join("tokenizer_cases.json")).unwrap()).unwrap();
    let cases = cases["cases"].as_array().unwrap();
    assert!(cases.len() >= 100);
    for dir in [&vocab_dir, &json_dir] {
        let tok = ClipTokenizer::from_dir(dir, 16).unwrap();
        assert_eq!(tok.max_length(), 16);
        assert_eq!(tok.pad_id(), 0, "OWLv2's files pad with `!`");
        let mut failures = Vec::new();
        for c in cases {
            let text = c["text"].as_str().unwrap();
            let ids: Vec<i64> = c["input_ids"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
            let mask: Vec<i64> = c["attention_mask"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap()).collect();
            let (gi, gm) = tok.encode_one(text).unwrap();
            if gi != ids || gm != mask {
                failures.push(format!("{text:?}: got {gi:?} {gm:?}, expected {ids:?} {mask:?}"));
            }
        }
        assert!(failures.is_empty(), "{}: {} of {} differ:\n{}", dir.display(), failures.len(), cases.len(), failures.join("\n"));
        // Batch encoding lays the rows out as the model takes them.
        let batch = tok.encode(&["chair.", "a photo of a cat"]).unwrap();
        assert_eq!((batch.rows, batch.len, batch.input_ids.len()), (2, 16, 32));
    }
}

#[test]
fn tokenizer_missing_files_are_errors() {
    let tmp = common::tempdir();
    let e = ClipTokenizer::from_dir(tmp.path(), 16).unwrap_err().to_string();
    assert!(e.contains("merges.txt") || e.contains("vocab.json"), "{e}");
}

// ------------------------------------------------------------------ pre-processing

fn photo() -> (Vec<u8>, usize, usize) {
    let img = image::open(common::fixture_root("owlv2").join("preprocess").join("chelsea.png")).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    (img.into_raw(), h as usize, w as usize)
}

/// The variants of `tools/fixtures/owlv2.py`'s `photo_variants`, by the same pixel copies.
fn variant(name: &str, rgb: &[u8], h: usize, w: usize) -> (Vec<u8>, usize, usize) {
    match name {
        "landscape" => (rgb.to_vec(), h, w),
        "portrait" => {
            let mut out = vec![0u8; rgb.len()];
            for y in 0..h {
                for x in 0..w {
                    out[(x * h + y) * 3..][..3].copy_from_slice(&rgb[(y * w + x) * 3..][..3]);
                }
            }
            (out, w, h)
        }
        "panorama" => {
            let mut out = Vec::with_capacity(rgb.len() * 4);
            for y in 0..h {
                for _ in 0..4 {
                    out.extend_from_slice(&rgb[y * w * 3..(y + 1) * w * 3]);
                }
            }
            (out, h, 4 * w)
        }
        other => panic!("unknown variant {other}"),
    }
}

#[test]
fn preprocess_parity_on_photo() {
    let root = common::fixture_root("owlv2").join("preprocess");
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root.join("case.json")).unwrap()).unwrap();
    let tol = meta["tolerance"].as_f64().unwrap() as f32;
    let mut expected = TensorFile::open(root.join("expected.safetensors")).unwrap();
    let (rgb, h, w) = photo();
    let variants = meta["variants"].as_object().unwrap();
    assert_eq!(variants.len(), 6);
    for (key, m) in variants {
        let (name, _) = key.rsplit_once('_').unwrap();
        let size = m["size"].as_u64().unwrap() as usize;
        let (img, vh, vw) = variant(name, &rgb, h, w);
        assert_eq!((vh, vw), (m["height"].as_u64().unwrap() as usize, m["width"].as_u64().unwrap() as usize));
        let got = processing::preprocess_rgb8(&img, vh, vw, size).unwrap();
        let mut checks: Vec<(String, Vec<f32>, Vec<f32>)> = Vec::new();
        if size == 960 {
            let stride = m["stride"].as_u64().unwrap() as usize;
            let win: Vec<usize> = m["window"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
            let (r0, c0, n) = (win[0], win[1], win[2]);
            let mut strided = Vec::new();
            let mut window = Vec::new();
            for c in 0..3 {
                for y in (0..size).step_by(stride) {
                    for x in (0..size).step_by(stride) {
                        strided.push(got[(c * size + y) * size + x]);
                    }
                }
                for y in r0..r0 + n {
                    window.extend_from_slice(&got[(c * size + y) * size + c0..][..n]);
                }
            }
            checks.push((format!("{key}.strided"), strided, expected.take_f32(&format!("{key}.strided"), &[3, size.div_ceil(stride), size.div_ceil(stride)]).unwrap()));
            checks.push((format!("{key}.window"), window, expected.take_f32(&format!("{key}.window"), &[3, n, n]).unwrap()));
        } else {
            checks.push((format!("{key}.full"), got, expected.take_f32(&format!("{key}.full"), &[3, size, size]).unwrap()));
        }
        for (k, g, e) in checks {
            let err = common::rel_err(&g, &e);
            eprintln!("preprocess {k}: max rel err {err:.3e}");
            assert!(err <= tol, "{k}: {err:e} > {tol:e}");
        }
    }
    assert!(expected.remaining().is_empty(), "untested expectations {:?}", expected.remaining());
}

#[test]
fn gaussian_kernel_is_normalised_and_symmetric() {
    for (k, s) in [(3, 0.1f32), (5, 0.44), (7, 1.0), (19, 3.0)] {
        let g = processing::gaussian_kernel(k, s);
        assert!((g.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        for i in 0..k / 2 {
            assert!((g[i] - g[k - 1 - i]).abs() < 1e-7);
        }
    }
}

// ------------------------------------------------------------------ post-processing

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array().unwrap().iter().flat_map(|x| match x.as_array() { Some(a) => a.iter().map(|y| y.as_f64().unwrap() as f32).collect(), None => vec![x.as_f64().unwrap() as f32] }).collect()
}

#[test]
fn postprocess_parity() {
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(common::fixture_root("owlv2").join("postprocess.json")).unwrap()).unwrap();
    let cases = cases["cases"].as_array().unwrap();
    assert!(cases.len() >= 5);
    let (mut chosen, mut filtered) = (0, 0);
    for c in cases {
        let label = format!("{} image {}", c["source"], c["image"]);
        let logits = floats(&c["logits"]);
        let boxes = floats(&c["pred_boxes"]);
        let p = boxes.len() / 4;
        let q = logits.len() / p;
        let size = (c["height"].as_f64().unwrap() as usize, c["width"].as_f64().unwrap() as usize);
        let thr = c["threshold"].as_f64().unwrap() as f32;
        let dets = processing::postprocess(&logits, &boxes, q, size, thr).unwrap();
        let exp_scores = floats(&c["scores"]);
        let exp_boxes = floats(&c["boxes"]);
        let exp_labels: Vec<usize> = c["labels"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(dets.len(), exp_scores.len(), "{label}: detections kept");
        for (i, d) in dets.iter().enumerate() {
            assert!((d.score - exp_scores[i]).abs() <= 1e-6, "{label}: score {i}");
            assert_eq!(d.label, exp_labels[i], "{label}: label {i}");
            for k in 0..4 {
                let e = exp_boxes[i * 4 + k];
                assert!((d.bbox[k] - e).abs() <= 1e-5 * e.abs().max(1.0), "{label}: box {i}: {:?} vs {e}", d.bbox);
            }
        }
        // The overlap filter and the choice, on transformers' boxes (so that they are judged alone).
        let hf: Vec<Detection> = (0..exp_scores.len())
            .map(|i| Detection { score: exp_scores[i], label: exp_labels[i], bbox: exp_boxes[i * 4..i * 4 + 4].try_into().unwrap(), index: i })
            .collect();
        let kept = processing::filter_overlaps(&hf);
        let exp_kept: Vec<usize> = c["kept"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(kept, exp_kept, "{label}: kept");
        let best = processing::choose(&hf, &kept, None);
        assert_eq!(best, c["best"].as_u64().map(|v| v as usize), "{label}: best");
        let prev: [f32; 4] = floats(&c["previous"]).try_into().unwrap();
        let best_prev = processing::choose(&hf, &kept, Some(&prev));
        assert_eq!(best_prev, c["best_with_previous"].as_u64().map(|v| v as usize), "{label}: best with previous");
        if let Some(best) = best {
            chosen += 1;
            let whole = processing::best_box(&logits, &boxes, q, size, thr, None).unwrap().unwrap();
            assert_eq!(whole.index, dets[best].index);
        }
        if exp_kept.len() < exp_scores.len() {
            filtered += 1;
        }
    }
    assert!(chosen >= 3, "too few cases with a detection");
    assert!(filtered >= 2, "too few cases where the overlap filter drops boxes");
}

// ------------------------------------------------------------------ full size

/// The real base-patch16 architecture (random weights) at 960x960, one prompt.
#[test]
fn base_patch16_shapes() {
    let device = lastmeter::device::parse("cpu").unwrap();
    let cfg = Owlv2Config::base_patch16();
    cfg.validate(Path::new("<base_patch16>")).unwrap();
    let model = Owlv2ForObjectDetection::random(cfg, 3, &device).unwrap();
    let mut ids = vec![49406, 320, 1125, 539, 320, 4269, 49407];
    let mut mask = vec![1; ids.len()];
    ids.resize(16, 0);
    mask.resize(16, 0);
    let text = TextInput { input_ids: ids, attention_mask: mask, rows: 1, len: 16 };
    let x = Tensor::<4>::random([1, 3, 960, 960], Distribution::Normal(0.0, 1.0), &device);
    let out = model.forward(x, &text).unwrap();
    assert_eq!(out.logits.dims(), [1, 3600, 1]);
    assert_eq!(out.pred_boxes.dims(), [1, 3600, 4]);
    assert_eq!(out.objectness_logits.dims(), [1, 3600]);
    let boxes = host(out.pred_boxes);
    assert!(boxes.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
    assert!(host(out.logits).iter().all(|v| v.is_finite()));
}

/// Full-size parity, when `LASTMETER_OWLV2_FULL` points at the output of
/// `tools/make_fixtures.py --model owlv2 --full DIR` (not in CI).
#[test]
fn parity_full_size() {
    common::full_size_parity("LASTMETER_OWLV2_FULL", ModelKind::Owlv2, 1e-3, masked_rel_err);
}
