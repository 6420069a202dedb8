//! `nn::interpolate` against `torch.nn.functional.interpolate` (align_corners=False).

mod common;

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
