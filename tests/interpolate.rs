//! `nn::interpolate` against `torch.nn.functional.interpolate` (align_corners=False).

use crate::common;

use lastmeter::checkpoint::TensorFile;
use lastmeter::nn::interpolate::{Filter, resize, resize_nearest};

#[test]
fn matches_torch() {
    let path = common::fixture_root("interpolate").join("cases.safetensors");
    let mut f = TensorFile::open(&path).unwrap();
    let names: Vec<String> = f.remaining().iter().filter_map(|k| k.strip_suffix(".input").map(String::from)).collect();
    assert!(names.len() >= 9);
    for name in names {
        let x = f.take(&format!("{name}.input"), &[]).unwrap();
        let y = f.take(&format!("{name}.output"), &[]).unwrap();
        let (c, ih, iw) = (x.shape[0], x.shape[1], x.shape[2]);
        let (oh, ow) = (y.shape[1], y.shape[2]);
        let xv = x.to_f32().unwrap();
        let got = if name.starts_with("nearest") {
            assert_eq!(c, 1);
            resize_nearest(&xv, (ih, iw), (oh, ow))
        } else {
            let filter = if name.starts_with("bicubic_aa") {
                Filter::BicubicAntialias
            } else if name.starts_with("bilinear_aa") {
                Filter::BilinearAntialias
            } else {
                Filter::Bilinear
            };
            resize(&xv, c, (ih, iw), (oh, ow), filter)
        };
        let err = common::rel_err(&got, &y.to_f32().unwrap());
        eprintln!("{name}: {err:.2e}");
        assert!(err < 1e-5, "{name}: rel err {err:e}");
    }
}

/// The view resize against Pillow (`transforms.Resize([640, 480])` on a PIL image), bit for bit,
/// up- and downscaling: checksums and sampled bytes written by `tools/fixtures/pil_resize.py`.
#[test]
fn view_resize_matches_pillow() {
    let root = common::fixture_root("pil_resize");
    let cases: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(root.join("cases.json")).unwrap()).unwrap();
    assert!(cases.len() >= 3, "expected several photographs of other sizes");
    for c in cases {
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(c["source"].as_str().unwrap());
        let mut img = image::open(&src).unwrap().to_rgb8();
        if let Some(t) = c["tile"].as_array() {
            let (ty, tx) = (t[0].as_u64().unwrap() as u32, t[1].as_u64().unwrap() as u32);
            let (w, h) = img.dimensions();
            let mut big = image::RgbImage::new(w * tx, h * ty);
            for y in 0..ty {
                for x in 0..tx {
                    image::imageops::replace(&mut big, &img, i64::from(x * w), i64::from(y * h));
                }
            }
            img = big;
        }
        assert_eq!([img.height() as u64, img.width() as u64], [c["size"][0].as_u64().unwrap(), c["size"][1].as_u64().unwrap()]);
        let out = lastmeter::pipeline::views::resize_view(img);
        assert_eq!(out.dimensions(), (480, 640));
        let raw = out.as_raw();
        let sum: u64 = raw.iter().map(|&b| u64::from(b)).sum();
        let weighted: u64 = raw.iter().enumerate().map(|(i, &b)| (i as u64 % 65521 + 1) * u64::from(b)).sum();
        let stride = c["stride"].as_u64().unwrap() as usize;
        let samples: Vec<u64> = raw.iter().step_by(stride).map(|&b| u64::from(b)).collect();
        let expected: Vec<u64> = c["samples"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        let off = samples.iter().zip(&expected).filter(|(a, b)| a != b).count();
        assert_eq!(off, 0, "{}: {off} of {} sampled bytes differ from Pillow", src.display(), samples.len());
        assert_eq!((sum, weighted), (c["sum"].as_u64().unwrap(), c["weighted_sum"].as_u64().unwrap()), "{}: checksums", src.display());
        eprintln!("{}: {:?} -> 640x480 bit-exact", src.display(), c["size"]);
    }
}
