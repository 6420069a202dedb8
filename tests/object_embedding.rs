//! Object-centric embedding parity against `tools/fixtures/object_embedding.py`
//! (PyTorch nearest resize, tight box, crop, adaptive average pool) on every
//! compiled backend, and the mask geometry (tight boxes, CoM) on its edge cases.

use crate::common;

use burn::tensor::{Device, Tensor, TensorData};
use lastmeter::checkpoint::{HostData, TensorFile};
use lastmeter::pipeline::{Mask, PixelBox, center_of_mass, object_embedding, panorama_features};

fn ints(f: &mut TensorFile, key: &str) -> (Vec<usize>, Vec<i64>) {
    let t = f.take(key, &[]).unwrap();
    match t.data {
        HostData::I64(v) => (t.shape, v),
        other => panic!("{key}: {}", other.dtype_name()),
    }
}

/// The fixture's mask from its row runs (y, x_start, x_end exclusive).
fn load_mask(f: &mut TensorFile) -> Mask {
    let (_, shape) = ints(f, "mask_shape");
    let (rs, runs) = ints(f, "mask_runs");
    assert_eq!(rs.len(), 2);
    let mut m = Mask::empty(shape[0] as usize, shape[1] as usize);
    for r in runs.chunks_exact(3) {
        for x in r[1]..r[2] {
            m.set(r[0] as usize, x as usize, true);
        }
    }
    m
}

fn to_box(v: &[f32]) -> [f32; 4] {
    v.try_into().unwrap()
}

fn parity_on(name: &str, device: &Device, tol: f32) {
    for case in common::cases("object_embedding") {
        let label = case.file_name().unwrap().to_string_lossy().into_owned();
        let mut inputs = TensorFile::open(case.join("inputs.safetensors")).unwrap();
        let mut exp = TensorFile::open(case.join("expected.safetensors")).unwrap();
        let mask = load_mask(&mut inputs);
        let f = inputs.take("features", &[]).unwrap();
        let shape: [usize; 3] = f.shape.clone().try_into().unwrap();
        let features = Tensor::<3>::from_data(TensorData::new(f.to_f32().unwrap(), shape), device);
        let out = object_embedding(features, &mask).unwrap();
        let got = out.embedding.clone().into_data().try_into_vec::<f32>().unwrap();
        let e = exp.take("embedding", &[]).unwrap();
        assert_eq!(out.embedding.dims().to_vec(), e.shape, "{label}");
        let err = common::rel_err(&got, &e.to_f32().unwrap());
        eprintln!("parity {name} {label} embedding: max rel err {err:.3e}");
        assert!(err <= tol, "{name} {label}: rel err {err:e} > {tol:e}");
        let take = |exp: &mut TensorFile, k: &str| exp.take(k, &[]).unwrap().to_f32().unwrap();
        assert_eq!(out.box_input(), to_box(&take(&mut exp, "box")), "{label}: panorama box");
        assert_eq!(PixelBox::or_zeros(out.feature_box), to_box(&take(&mut exp, "feature_box")), "{label}: feature box");
        let com = take(&mut exp, "com");
        match center_of_mass(&mask) {
            None => assert!(mask.is_empty() && com == [0.0, 0.0], "{label}"),
            Some((cx, cy)) => {
                // PyTorch's float32 mean vs the exact mean.
                assert!((cx - com[0] as f64).abs() < 1e-3 && (cy - com[1] as f64).abs() < 1e-3, "{label}: com {cx},{cy} vs {com:?}");
            }
        }
        if out.feature_box.is_none() {
            assert!(got.iter().all(|&v| v == 0.0), "{label}: empty grid mask must give zeros");
        }
    }
}

#[test]
fn parity_cpu_and_gpu() {
    for (name, device, tol) in common::devices(1e-4) {
        parity_on(name, &device, tol);
    }
}

/// The fixtures cover what the issue lists; guard against them silently shrinking.
#[test]
fn fixture_cases_present() {
    let names: Vec<String> = common::cases("object_embedding").iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    for n in ["empty", "spans_views_0_1", "border_top_left", "border_bottom_right", "wraps_left_right", "single_pixel_sampled", "single_pixel_skipped", "full", "odd_geometry_up"] {
        assert!(names.iter().any(|x| x == n), "missing fixture {n}");
    }
}

#[test]
fn panorama_layout_is_views_side_by_side() {
    let device = lastmeter::device::parse("cpu").unwrap();
    let (n, d, h, w) = (4, 2, 3, 5);
    // value = view*1000 + channel*100 + y*10 + x
    let data: Vec<f32> = (0..n * d * h * w)
        .map(|i| {
            let (v, c, y, x) = (i / (d * h * w), i / (h * w) % d, i / w % h, i % w);
            (v * 1000 + c * 100 + y * 10 + x) as f32
        })
        .collect();
    let p = panorama_features(Tensor::<4>::from_data(TensorData::new(data, [n, d, h, w]), &device));
    assert_eq!(p.dims(), [d, h, n * w]);
    let got = p.into_data().try_into_vec::<f32>().unwrap();
    for c in 0..d {
        for y in 0..h {
            for px in 0..n * w {
                let (v, x) = (px / w, px % w);
                assert_eq!(got[(c * h + y) * n * w + px], (v * 1000 + c * 100 + y * 10 + x) as f32);
            }
        }
    }
}

#[test]
fn tight_box_edge_cases() {
    assert_eq!(Mask::empty(640, 1920).tight_box(), None);
    let mut m = Mask::empty(640, 1920);
    m.set(0, 0, true);
    assert_eq!(m.tight_box(), Some(PixelBox { x1: 0, y1: 0, x2: 0, y2: 0 }));
    // Same float box as "nothing detected", as in the reference.
    assert_eq!(PixelBox::or_zeros(m.tight_box()), [0.0; 4]);
    m.set(639, 1919, true);
    assert_eq!(m.tight_box(), Some(PixelBox { x1: 0, y1: 0, x2: 1919, y2: 639 }));
    let mut m = Mask::empty(10, 12);
    m.set(3, 7, true);
    m.set(8, 2, true);
    m.set(5, 11, true);
    let b = m.tight_box().unwrap();
    assert_eq!(b, PixelBox { x1: 2, y1: 3, x2: 11, y2: 8 });
    assert_eq!((b.width(), b.height()), (10, 6));
    assert!(Mask::new(2, 2, vec![true; 3]).is_err());
}

#[test]
fn nearest_resize_of_masks() {
    // 640 -> 34 rows sample floor(i * 18.8235...) : row 18 is sampled (i = 1), row 19 is not.
    let mut m = Mask::empty(640, 1920);
    m.set(18, 14, true);
    let g = m.resize_nearest(34, 136);
    assert_eq!(g.tight_box(), Some(PixelBox { x1: 1, y1: 1, x2: 1, y2: 1 }));
    let mut m = Mask::empty(640, 1920);
    m.set(19, 15, true);
    assert!(m.resize_nearest(34, 136).is_empty());
}

#[test]
fn empty_mask_gives_zeros_and_no_box() {
    let device = lastmeter::device::parse("cpu").unwrap();
    let f = Tensor::<3>::ones([8, 34, 136], &device);
    let out = object_embedding(f.clone(), &Mask::empty(640, 1920)).unwrap();
    assert_eq!(out.embedding.dims(), [8, 16, 16]);
    assert!(out.embedding.into_data().try_into_vec::<f32>().unwrap().iter().all(|&v| v == 0.0));
    assert_eq!((out.panorama_box, out.feature_box), (None, None));
    // A full mask over constant features pools to the constant.
    let full = Mask::from_fn(640, 1920, |_, _| true);
    let out = object_embedding(f, &full).unwrap();
    assert!(out.embedding.into_data().try_into_vec::<f32>().unwrap().iter().all(|&v| (v - 1.0).abs() < 1e-6));
    let err = object_embedding(Tensor::<3>::ones([8, 34, 136], &device), &Mask::empty(0, 5)).unwrap_err();
    assert!(err.to_string().contains("non-empty"), "{err}");
}
