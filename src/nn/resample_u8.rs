//! Fixed-point bilinear (triangle-filter, antialiased) resizing of 8-bit
//! images, bit for bit as the two libraries the reference leans on do it.
//!
//! Both compute the same antialiased float weights (support `max(scale, 1)`,
//! windows rounded the same way), then quantise them and resample separably,
//! width first, with a uint8 result after each pass. They differ only in the
//! quantisation:
//!
//! * [`U8Kernel::Pillow`]: `Image.resize(..., BILINEAR)` (what
//!   `torchvision.transforms.Resize` does to a PIL image, i.e. the reference's
//!   640x480 view resize): int32 weights with a fixed 22-bit precision.
//! * [`U8Kernel::Aten`]: `F.interpolate(uint8, mode="bilinear",
//!   antialias=True)` on CPUs with AVX2 (what `Sam2Processor` does to a uint8
//!   image): int16 weights with the largest precision (< 22 bits) that keeps the
//!   biggest weight below 2^15.

/// Which library's fixed-point rules to follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum U8Kernel {
    /// Pillow's `ImagingResample` (`PRECISION_BITS = 32 - 8 - 2`).
    Pillow,
    /// ATen's `_compute_indices_int16_weights_aa` + `_upsample_bilinear2d_aa` (uint8, AVX2 path).
    Aten,
}

/// One pass's taps: for each output, the first input index and `ksize` quantised weights.
struct FixedTaps {
    starts: Vec<usize>,
    sizes: Vec<usize>,
    weights: Vec<i32>,
    ksize: usize,
    precision: u32,
}

/// The antialiased triangle-filter weights of one pass, quantised per `kernel`.
fn fixed_taps(input: usize, output: usize, kernel: U8Kernel) -> FixedTaps {
    let scale = input as f64 / output as f64;
    let support = if scale >= 1.0 { scale } else { 1.0 };
    let ksize = support.ceil() as usize * 2 + 1;
    let invscale = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let mut starts = Vec::with_capacity(output);
    let mut sizes = Vec::with_capacity(output);
    let mut wf = vec![0.0f64; output * ksize];
    for i in 0..output {
        let center = scale * (i as f64 + 0.5);
        // C casts truncate toward zero before the clamp.
        let xmin = ((center - support + 0.5) as i64).max(0);
        let xsize = ((center + support + 0.5) as i64).min(input as i64) - xmin;
        let xsize = xsize.clamp(0, ksize as i64) as usize;
        let row = &mut wf[i * ksize..(i + 1) * ksize];
        let mut total = 0.0f64;
        for (j, w) in row.iter_mut().enumerate().take(xsize) {
            let x = (((j as i64 + xmin) as f64 - center + 0.5) * invscale).abs();
            *w = if x < 1.0 { 1.0 - x } else { 0.0 };
            total += *w;
        }
        if total != 0.0 {
            row.iter_mut().take(xsize).for_each(|w| *w /= total);
        }
        starts.push(xmin as usize);
        sizes.push(xsize);
    }
    let precision = match kernel {
        U8Kernel::Pillow => 22,
        U8Kernel::Aten => {
            let w_max = wf.iter().copied().fold(wf[0], f64::max);
            let mut p = 0u32;
            while p < 22 && ((0.5 + w_max * (1i64 << (p + 1)) as f64) as i64) < 1 << 15 {
                p += 1;
            }
            p
        }
    };
    let weights = wf
        .iter()
        .map(|&v| {
            let s = v * (1i64 << precision) as f64;
            let q = (if v < 0.0 { -0.5 + s } else { 0.5 + s }) as i32;
            // ATen stores int16.
            if kernel == U8Kernel::Aten { q as i16 as i32 } else { q }
        })
        .collect();
    FixedTaps { starts, sizes, weights, ksize, precision }
}

/// Resamples the middle axis of `[outer, len, inner]` uint8 data with fixed-point taps.
fn fixed_pass(data: &[u8], outer: usize, len: usize, inner: usize, taps: &FixedTaps) -> Vec<u8> {
    let out_len = taps.starts.len();
    let round = 1i32 << (taps.precision - 1);
    let mut out = vec![0u8; outer * out_len * inner];
    for o in 0..outer {
        let src = &data[o * len * inner..(o + 1) * len * inner];
        let dst = &mut out[o * out_len * inner..(o + 1) * out_len * inner];
        for i in 0..out_len {
            let k = &taps.weights[i * taps.ksize..][..taps.sizes[i]];
            let base = taps.starts[i];
            for r in 0..inner {
                let mut acc = round;
                for (j, &w) in k.iter().enumerate() {
                    acc += w * i32::from(src[(base + j) * inner + r]);
                }
                dst[i * inner + r] = (acc >> taps.precision).clamp(0, 255) as u8;
            }
        }
    }
    out
}

/// Resizes `[H, W, C]` interleaved uint8 data (channels independent) to `out_hw`.
pub fn resize_u8(data: &[u8], channels: usize, in_hw: (usize, usize), out_hw: (usize, usize), kernel: U8Kernel) -> Vec<u8> {
    let (ih, iw) = in_hw;
    let (oh, ow) = out_hw;
    assert_eq!(data.len(), ih * iw * channels, "resize_u8: data does not match its shape");
    let horizontal = if ow != iw { fixed_pass(data, ih, iw, channels, &fixed_taps(iw, ow, kernel)) } else { data.to_vec() };
    if oh != ih { fixed_pass(&horizontal, 1, ih, ow * channels, &fixed_taps(ih, oh, kernel)) } else { horizontal }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_weights_sum_to_one_in_fixed_point() {
        for kernel in [U8Kernel::Pillow, U8Kernel::Aten] {
            for (i, o) in [(451, 1024), (300, 256), (1920, 1024), (640, 1024), (7, 3), (320, 640)] {
                let t = fixed_taps(i, o, kernel);
                for k in 0..o {
                    let s: i32 = t.weights[k * t.ksize..][..t.sizes[k]].iter().sum();
                    let one = 1i32 << t.precision;
                    assert!((s - one).abs() <= t.sizes[k] as i32, "{kernel:?} {i}->{o}: {s} vs {one}");
                    assert!(t.starts[k] + t.sizes[k] <= i);
                }
            }
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let data = vec![77u8; 5 * 9 * 3];
        for kernel in [U8Kernel::Pillow, U8Kernel::Aten] {
            assert!(resize_u8(&data, 3, (5, 9), (13, 4), kernel).iter().all(|&v| v == 77));
        }
    }

    #[test]
    fn same_size_is_a_copy() {
        let data: Vec<u8> = (0..4 * 6 * 3).map(|i| i as u8).collect();
        assert_eq!(resize_u8(&data, 3, (4, 6), (4, 6), U8Kernel::Pillow), data);
    }
}
