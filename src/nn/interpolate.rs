//! Resizing with PyTorch's exact index and weight rules, on host data.
//!
//! burn's `interpolate` defaults to `align_corners = true` and has no
//! antialias, while the models need `torch.nn.functional.interpolate` with
//! `align_corners=False` (and, for DINOv2's position embeddings, bicubic *with*
//! antialias). These resizes are small (position grids, masks, one image per
//! view), so they run on the host, in f32, following ATen's CPU kernels:
//! separable, width first, then height.

/// Interpolation filters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filter {
    /// `mode="bilinear", align_corners=False, antialias=False`.
    Bilinear,
    /// `mode="bilinear", align_corners=False, antialias=True`.
    BilinearAntialias,
    /// `mode="bicubic", align_corners=False, antialias=True` (Keys cubic, a = -0.5).
    BicubicAntialias,
}

/// For one output position: first input index and the weights from there on.
#[derive(Debug, Clone)]
struct Taps {
    start: usize,
    weights: Vec<f32>,
}

/// ATen `area_pixel_compute_scale` for `align_corners=False` and no explicit scale factor.
fn scale(input: usize, output: usize) -> f32 {
    input as f32 / output as f32
}

/// ATen `upsample_bilinear2d` (no antialias) source indices and lambdas.
fn linear_taps(input: usize, output: usize) -> Vec<Taps> {
    let s = scale(input, output);
    (0..output)
        .map(|i| {
            if input == output {
                return Taps { start: i, weights: vec![1.0] };
            }
            let src = (s * (i as f32 + 0.5) - 0.5).max(0.0);
            let i0 = src as usize; // truncation of a non-negative value = floor
            let offset = usize::from(i0 < input - 1);
            let l1 = src - i0 as f32;
            let l0 = 1.0 - l1;
            if offset == 0 { Taps { start: i0, weights: vec![l0 + l1] } } else { Taps { start: i0, weights: vec![l0, l1] } }
        })
        .collect()
}

fn cubic_aa(x: f32) -> f32 {
    // Keys' cubic convolution with a = -0.5, as ATen's antialiased bicubic (and PIL) use.
    const A: f32 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
    } else {
        0.0
    }
}

fn triangle(x: f32) -> f32 {
    let x = x.abs();
    if x < 1.0 { 1.0 - x } else { 0.0 }
}

/// ATen `_compute_indices_weights_aa`: the filter is widened by the scale when
/// downsampling, and the weights of each output are normalised to sum to 1.
fn aa_taps(input: usize, output: usize, interp_size: usize, filter: fn(f32) -> f32) -> Vec<Taps> {
    let s = scale(input, output);
    let support = if s >= 1.0 { (interp_size as f32 * 0.5) * s } else { interp_size as f32 * 0.5 };
    let invscale = if s >= 1.0 { 1.0 / s } else { 1.0 };
    let max_interp = support.ceil() as i64 * 2 + 1;
    (0..output)
        .map(|i| {
            let center = s * (i as f32 + 0.5);
            let xmin = ((center - support + 0.5) as i64).max(0);
            let xmax = ((center + support + 0.5) as i64).min(input as i64);
            let xsize = (xmax - xmin).clamp(0, max_interp);
            let mut weights: Vec<f32> =
                (0..xsize).map(|j| filter((j as f32 + xmin as f32 - center + 0.5) * invscale)).collect();
            let total: f32 = weights.iter().sum();
            if total != 0.0 {
                weights.iter_mut().for_each(|w| *w /= total);
            }
            Taps { start: xmin as usize, weights }
        })
        .collect()
}

fn taps(filter: Filter, input: usize, output: usize) -> Vec<Taps> {
    match filter {
        Filter::Bilinear => linear_taps(input, output),
        Filter::BilinearAntialias => aa_taps(input, output, 2, triangle),
        Filter::BicubicAntialias => aa_taps(input, output, 4, cubic_aa),
    }
}

/// Resamples the middle axis of `[outer, len, inner]` data.
fn resample_axis(data: &[f32], outer: usize, len: usize, inner: usize, taps: &[Taps]) -> Vec<f32> {
    let out_len = taps.len();
    let mut out = vec![0.0f32; outer * out_len * inner];
    for o in 0..outer {
        let src = &data[o * len * inner..(o + 1) * len * inner];
        let dst = &mut out[o * out_len * inner..(o + 1) * out_len * inner];
        for (i, t) in taps.iter().enumerate() {
            let row = &mut dst[i * inner..(i + 1) * inner];
            for (j, &w) in t.weights.iter().enumerate() {
                let s = &src[(t.start + j) * inner..(t.start + j + 1) * inner];
                for (r, &v) in row.iter_mut().zip(s) {
                    *r += w * v;
                }
            }
        }
    }
    out
}

/// Resizes `[channels, in_h, in_w]` row-major data to `[channels, out_h, out_w]`
/// exactly as `torch.nn.functional.interpolate(..., align_corners=False)` does on CPU.
pub fn resize(data: &[f32], channels: usize, in_hw: (usize, usize), out_hw: (usize, usize), filter: Filter) -> Vec<f32> {
    let (in_h, in_w) = in_hw;
    let (out_h, out_w) = out_hw;
    assert_eq!(data.len(), channels * in_h * in_w, "resize: data does not match its shape");
    // Width first (the contiguous axis), then height, as ATen's separable kernel.
    let tmp = if out_w != in_w {
        resample_axis(data, channels * in_h, in_w, 1, &taps(filter, in_w, out_w))
    } else {
        data.to_vec()
    };
    if out_h != in_h { resample_axis(&tmp, channels, in_h, out_w, &taps(filter, in_h, out_h)) } else { tmp }
}

/// Source index of output `i` for `mode="nearest"` (ATen `nearest_idx`: floor of
/// `i * in/out` in f32, clamped), the legacy rule `F.interpolate` uses by default.
pub fn nearest_index(i: usize, input: usize, output: usize) -> usize {
    if input == output {
        i
    } else if output == 2 * input {
        i >> 1
    } else {
        ((i as f32 * scale(input, output)).floor() as usize).min(input - 1)
    }
}

/// Nearest resize of one `[in_h, in_w]` plane of any element type.
pub fn resize_nearest<T: Copy>(data: &[T], in_hw: (usize, usize), out_hw: (usize, usize)) -> Vec<T> {
    let (in_h, in_w) = in_hw;
    let (out_h, out_w) = out_hw;
    assert_eq!(data.len(), in_h * in_w, "resize_nearest: data does not match its shape");
    let cols: Vec<usize> = (0..out_w).map(|x| nearest_index(x, in_w, out_w)).collect();
    let mut out = Vec::with_capacity(out_h * out_w);
    for y in 0..out_h {
        let row = &data[nearest_index(y, in_h, out_h) * in_w..][..in_w];
        out.extend(cols.iter().map(|&x| row[x]));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_when_sizes_match() {
        let d: Vec<f32> = (0..12).map(|x| x as f32).collect();
        for f in [Filter::Bilinear, Filter::BilinearAntialias, Filter::BicubicAntialias] {
            assert_eq!(resize(&d, 1, (3, 4), (3, 4), f), d);
        }
    }

    #[test]
    fn aa_weights_sum_to_one() {
        for (i, o) in [(37, 34), (37, 16), (16, 37), (5, 3)] {
            for t in aa_taps(i, o, 4, cubic_aa) {
                let s: f32 = t.weights.iter().sum();
                assert!((s - 1.0).abs() < 1e-5, "{i}->{o}: {s}");
                assert!(t.start + t.weights.len() <= i);
            }
        }
    }

    #[test]
    fn bilinear_halving_averages_pairs() {
        // 4 -> 2 with align_corners=False samples at 0.5 and 2.5: means of pairs.
        let d = vec![0.0, 2.0, 4.0, 6.0];
        assert_eq!(resize(&d, 1, (1, 4), (1, 2), Filter::Bilinear), vec![1.0, 5.0]);
    }

    #[test]
    fn nearest_rules() {
        // 10 -> 4: floor(i * 2.5) = 0, 2, 5, 7.
        let idx: Vec<usize> = (0..4).map(|i| nearest_index(i, 10, 4)).collect();
        assert_eq!(idx, vec![0, 2, 5, 7]);
        assert_eq!(resize_nearest(&[1u8, 2, 3, 4], (2, 2), (4, 4))[..4], [1, 1, 2, 2]);
    }
}
