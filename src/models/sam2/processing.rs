//! Pre- and post-processing as `Sam2Processor` / `Sam2ImageProcessor` do it.
//!
//! * Image: resized to `S x S` (aspect ratio not kept) by torchvision's
//!   `resize(antialias=True, BILINEAR)` on the uint8 image. On CPUs with AVX2
//!   (the machines this targets) torchvision hands uint8 straight to ATen's
//!   PIL-SIMD-derived kernel, which works in fixed point: separable passes
//!   (width, then height), int16 weights with a per-pass precision, a uint8
//!   result after each pass. [`resize_u8_bilinear_aa`] reproduces that bit for
//!   bit. Then `(x - 255 mean) / (255 std)` with the ImageNet mean and std.
//! * Boxes: x scaled by `S / width`, y by `S / height` (in f32).
//! * Masks: low-resolution logits resized bilinearly (align_corners=False, no
//!   antialias) straight to the original size, then `> 0`.

use burn::tensor::Tensor;

use crate::checkpoint::to_host;
use crate::error::{Error, Result};
use crate::nn::interpolate::{Filter, resize};

use super::Sam2Model;

/// `IMAGENET_DEFAULT_MEAN`.
pub const IMAGE_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// `IMAGENET_DEFAULT_STD`.
pub const IMAGE_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// One pass's taps: for each output, the first input index and `ksize` int16 weights.
struct FixedTaps {
    starts: Vec<usize>,
    sizes: Vec<usize>,
    weights: Vec<i32>,
    ksize: usize,
    precision: u32,
}

/// ATen `_compute_indices_int16_weights_aa` for the bilinear (triangle) filter,
/// `align_corners=False`: the antialiased float weights in f64, then scaled to
/// int16 with the largest precision (< 22 bits) that keeps the biggest weight below 2^15.
fn fixed_taps(input: usize, output: usize) -> FixedTaps {
    let scale = input as f64 / output as f64;
    let support = if scale >= 1.0 { scale } else { 1.0 };
    let ksize = support.ceil() as usize * 2 + 1;
    let invscale = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let mut starts = Vec::with_capacity(output);
    let mut sizes = Vec::with_capacity(output);
    let mut wf = vec![0.0f64; output * ksize];
    for i in 0..output {
        let center = scale * (i as f64 + 0.5);
        // C++ casts truncate toward zero before the clamp.
        let xmin = ((center - support + 0.5) as i64).max(0);
        let xsize = ((center + support + 0.5) as i64).min(input as i64) - xmin;
        let xsize = xsize.clamp(0, ksize as i64) as usize;
        let row = &mut wf[i * ksize..(i + 1) * ksize];
        let mut total = 0.0f64;
        for (j, w) in row.iter_mut().enumerate().take(xsize) {
            let x = ((j as i64 + xmin) as f64 - center + 0.5) * invscale;
            let x = x.abs();
            *w = if x < 1.0 { 1.0 - x } else { 0.0 };
            total += *w;
        }
        if total != 0.0 {
            row.iter_mut().take(xsize).for_each(|w| *w /= total);
        }
        starts.push(xmin as usize);
        sizes.push(xsize);
    }
    let w_max = wf.iter().copied().fold(wf[0], f64::max);
    let mut precision = 0u32;
    while precision < 22 {
        let next = (0.5 + w_max * (1i64 << (precision + 1)) as f64) as i64;
        if next >= 1 << 15 {
            break;
        }
        precision += 1;
    }
    let weights = wf
        .iter()
        .map(|&v| {
            let s = v * (1i64 << precision) as f64;
            (if v < 0.0 { -0.5 + s } else { 0.5 + s }) as i32 as i16 as i32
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
        for i in 0..out_len {
            let k = &taps.weights[i * taps.ksize..][..taps.sizes[i]];
            for r in 0..inner {
                let mut acc = round;
                for (j, &w) in k.iter().enumerate() {
                    acc += w * i32::from(src[(taps.starts[i] + j) * inner + r]);
                }
                out[(o * out_len + i) * inner + r] = (acc >> taps.precision).clamp(0, 255) as u8;
            }
        }
    }
    out
}

/// `F.interpolate(uint8, size, mode="bilinear", align_corners=False, antialias=True)`
/// on CPU with AVX2, on `[H, W, C]` interleaved data (each channel independent).
pub fn resize_u8_bilinear_aa(data: &[u8], channels: usize, in_hw: (usize, usize), out_hw: (usize, usize)) -> Vec<u8> {
    let (ih, iw) = in_hw;
    let (oh, ow) = out_hw;
    assert_eq!(data.len(), ih * iw * channels, "resize_u8_bilinear_aa: data does not match its shape");
    let horizontal = if ow != iw { fixed_pass(data, ih, iw, channels, &fixed_taps(iw, ow)) } else { data.to_vec() };
    if oh != ih { fixed_pass(&horizontal, 1, ih, ow * channels, &fixed_taps(ih, oh)) } else { horizontal }
}

/// `Sam2ImageProcessor`: an RGB image -> `pixel_values` `[3, size, size]` row-major.
pub fn preprocess(image: &image::RgbImage, size: usize) -> Vec<f32> {
    let (w, h) = image.dimensions();
    let resized = resize_u8_bilinear_aa(image.as_raw(), 3, (h as usize, w as usize), (size, size));
    let mut out = vec![0.0f32; 3 * size * size];
    for c in 0..3 {
        // The processor fuses rescale into normalisation: mean and std times 255, in f32.
        let mean = IMAGE_MEAN[c] * 255.0;
        let std = IMAGE_STD[c] * 255.0;
        for p in 0..size * size {
            out[c * size * size + p] = (f32::from(resized[p * 3 + c]) - mean) / std;
        }
    }
    out
}

/// `Sam2Processor` box normalisation: `[x1, y1, x2, y2]` boxes in original pixels
/// (image `(height, width)`) -> model-input pixels of an `size x size` input.
pub fn scale_boxes(boxes: &[f32], original_hw: (usize, usize), size: usize) -> Vec<f32> {
    let (h, w) = original_hw;
    let sx = (size as f64 / w as f64) as f32;
    let sy = (size as f64 / h as f64) as f32;
    boxes.iter().enumerate().map(|(i, &v)| if i % 2 == 0 { v * sx } else { v * sy }).collect()
}

/// `post_process_masks`: `[N, lh, lw]` low-resolution logits -> `[N, h, w]`
/// binary masks at the original size (bilinear, align_corners=False, `> 0`).
pub fn postprocess_masks(low_res: &[f32], n: usize, low_hw: (usize, usize), original_hw: (usize, usize)) -> Vec<bool> {
    resize(low_res, n, low_hw, original_hw, Filter::Bilinear).into_iter().map(|v| v > 0.0).collect()
}

/// One image's masks at its own size.
#[derive(Debug, Clone)]
pub struct ImageMasks {
    /// `(height, width)` of the image.
    pub size: (usize, usize),
    /// `[N, height, width]` row-major, one mask per box.
    pub masks: Vec<bool>,
    /// `[N]` predicted IoU per mask.
    pub iou_scores: Vec<f32>,
    /// `[N]` object-score logit per box.
    pub object_score_logits: Vec<f32>,
}

impl Sam2Model {
    /// The whole processor + model + post-processing for one image and `[N, 4]`
    /// boxes in its own pixel coordinates (x1, y1, x2, y2).
    pub fn segment(&self, image: &image::RgbImage, boxes: &[f32]) -> Result<ImageMasks> {
        if boxes.is_empty() || boxes.len() % 4 != 0 {
            return Err(Error::Input(format!("sam2: {} box coordinates; expected a positive multiple of 4", boxes.len())));
        }
        let (w, h) = image.dimensions();
        let (h, w) = (h as usize, w as usize);
        if h == 0 || w == 0 {
            return Err(Error::Input("sam2: empty image".into()));
        }
        let s = self.input_size();
        let n = boxes.len() / 4;
        let px = crate::checkpoint::to_device(preprocess(image, s), [1, 3, s, s], self.device());
        let emb = self.image_embeddings(px)?;
        let pred = self.predict(&emb, &scale_boxes(boxes, (h, w), s), n)?;
        let [_, _, _, lh, lw] = pred.pred_masks.dims();
        let low = to_host(pred.pred_masks.reshape([n, lh, lw]))?;
        let vec3 = |t: Tensor<3>| -> Result<Vec<f32>> { Ok(to_host(t)?.to_f32().expect("f32")) };
        Ok(ImageMasks {
            size: (h, w),
            masks: postprocess_masks(&low.to_f32().expect("f32"), n, (lh, lw), (h, w)),
            iou_scores: vec3(pred.iou_scores)?,
            object_score_logits: vec3(pred.object_score_logits)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_weights_sum_to_one_in_fixed_point() {
        for (i, o) in [(451, 1024), (300, 256), (1920, 1024), (640, 1024), (7, 3)] {
            let t = fixed_taps(i, o);
            for k in 0..o {
                let s: i32 = t.weights[k * t.ksize..][..t.sizes[k]].iter().sum();
                let one = 1i32 << t.precision;
                assert!((s - one).abs() <= t.sizes[k] as i32, "{i}->{o}: {s} vs {one}");
                assert!(t.starts[k] + t.sizes[k] <= i);
            }
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let data = vec![77u8; 5 * 9 * 3];
        let out = resize_u8_bilinear_aa(&data, 3, (5, 9), (13, 4));
        assert!(out.iter().all(|&v| v == 77));
    }
}
