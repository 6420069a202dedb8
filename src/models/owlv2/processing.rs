//! Pre- and post-processing around the detector.
//!
//! Pre-processing is transformers 5.27.1's default `Owlv2ImageProcessor` (the
//! torchvision backend), step by step: rescale by 1/255, pad bottom and right
//! to a square with 0 (after the rescale, so the padding is 0.0), a Gaussian
//! blur when downscaling (sigma `(s/size - 1)/2`, kernel `2*ceil(3 sigma)+1`,
//! reflect padding, as `tvF.gaussian_blur`), a bilinear resize without
//! antialias (`align_corners=False`), then CLIP mean/std normalisation.
//!
//! Post-processing is `post_process_object_detection` (max logit over the
//! queries, sigmoid, `score > threshold`, cxcywh -> xyxy, scaled by the
//! longer side of the original image, since the input was padded to a square)
//! followed by docs/DESIGN.md (One control step) step 2 as the reference implementation does it: of
//! any two overlapping boxes (IoU > 0) the smaller is dropped, greedily in
//! detection order, and the highest score among the rest is chosen.

use crate::error::{Error, Result};
use crate::nn::interpolate::{Filter, resize};

/// `OPENAI_CLIP_MEAN`.
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
/// `OPENAI_CLIP_STD`.
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];
/// The score threshold of the reference pipeline.
pub const DEFAULT_THRESHOLD: f32 = 0.2;

/// `pixel_values` `[3, size, size]` (row-major) of an RGB image given as `height x width x 3` bytes.
pub fn preprocess_rgb8(rgb: &[u8], height: usize, width: usize, size: usize) -> Result<Vec<f32>> {
    if height == 0 || width == 0 || rgb.len() != height * width * 3 {
        return Err(Error::Input(format!(
            "owlv2 pre-processing: expected {height} x {width} x 3 = {} RGB bytes (non-empty), found {}",
            height * width * 3,
            rgb.len()
        )));
    }
    // `image * rescale_factor` in f32; HWC -> CHW.
    let scale = (1.0f64 / 255.0) as f32;
    let mut chw = vec![0.0f32; 3 * height * width];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * height * width + i] = f32::from(px[c]) * scale;
        }
    }
    preprocess_chw(&chw, height, width, size)
}

/// `pixel_values` `[3, size, size]` of an image already scaled to `[0, 1]`, `[3, height, width]`
/// (the processor with `do_rescale=False`, as the reference pipeline calls it).
pub fn preprocess_chw(chw: &[f32], height: usize, width: usize, size: usize) -> Result<Vec<f32>> {
    if height == 0 || width == 0 || size == 0 || chw.len() != 3 * height * width {
        return Err(Error::Input(format!(
            "owlv2 pre-processing: expected 3 x {height} x {width} = {} values (non-empty) and a positive size, found {} values, size {size}",
            3 * height * width,
            chw.len()
        )));
    }
    let s = height.max(width);
    let mut square = vec![0.0f32; 3 * s * s];
    for c in 0..3 {
        for y in 0..height {
            let src = &chw[(c * height + y) * width..][..width];
            square[(c * s + y) * s..][..width].copy_from_slice(src);
        }
    }
    // factors = tensor(input) / tensor(output) in f32; sigma = clamp((f - 1) / 2, min=0).
    let factor = s as f32 / size as f32;
    let sigma = ((factor - 1.0) / 2.0).max(0.0);
    let filtered = if sigma == 0.0 { square } else { gaussian_blur(&square, s, height, sigma) };
    let mut out = resize(&filtered, 3, (s, s), (size, size), Filter::Bilinear);
    let plane = size * size;
    for c in 0..3 {
        for v in &mut out[c * plane..(c + 1) * plane] {
            *v = (*v - CLIP_MEAN[c]) / CLIP_STD[c];
        }
    }
    Ok(out)
}

/// torchvision's 1-D Gaussian kernel: `softmax(-(linspace(-lim, lim, k) / sigma)^2)`, `lim = (k-1)/(2 sqrt 2)`, in f32.
pub fn gaussian_kernel(k: usize, sigma: f32) -> Vec<f32> {
    let lim = (k as f64 - 1.0) / (2.0 * 2f64.sqrt());
    let (start, end) = (-lim as f32, lim as f32);
    let x: Vec<f32> = if k == 1 {
        vec![start]
    } else {
        // ATen's linspace: start + step*i for the first half, end - step*(k-1-i) for the rest.
        let step = (end - start) / (k - 1) as f32;
        (0..k).map(|i| if i < k / 2 { start + step * i as f32 } else { end - step * (k - 1 - i) as f32 }).collect()
    };
    let v: Vec<f32> = x.iter().map(|&x| -((x / sigma) * (x / sigma))).collect();
    let max = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = v.iter().map(|&v| (v - max).exp()).collect();
    let sum: f32 = e.iter().sum();
    e.iter().map(|&e| e / sum).collect()
}

/// `tvF.gaussian_blur` of a `[3, s, s]` image with kernel `2*ceil(3 sigma)+1` and reflect padding,
/// done separably (the 2-D kernel is the outer product of the 1-D one). Only the first
/// `rows` rows may be non-zero (the image above its zero padding): the others blur to exactly
/// zero and are skipped (beyond the kernel's reach of the image). Rows run in parallel; each
/// output is summed tap by tap in kernel order.
fn gaussian_blur(img: &[f32], s: usize, rows: usize, sigma: f32) -> Vec<f32> {
    use rayon::prelude::*;
    let k = 2 * (3.0 * sigma).ceil() as usize + 1;
    let kernel = gaussian_kernel(k, sigma);
    let r = k / 2;
    // Reflect without repeating the edge ("reflect" in torch.nn.functional.pad); r < s always here,
    // since sigma only grows with s (r <= 3 sigma + 1 < s).
    let reflect = |i: isize| -> usize {
        let n = s as isize;
        let j = if i < 0 { -i } else if i >= n { 2 * (n - 1) - i } else { i };
        j.clamp(0, n - 1) as usize
    };
    // Rows that can differ from zero after each pass (a reflected tap near the bottom edge
    // only reaches padding rows, which are zero, as long as the image leaves r rows of padding).
    let live = |n: usize| if n + r < s { n } else { s };
    let tmp_rows = live(rows);
    let out_rows = live((rows + r).min(s));
    let mut tmp = vec![0.0f32; img.len()];
    tmp.par_chunks_mut(s).enumerate().filter(|(i, _)| i % s < tmp_rows).for_each(|(i, dst)| {
        let row = &img[i * s..][..s];
        for (x, d) in dst.iter_mut().enumerate() {
            if x >= r && x + r < s {
                let src = &row[x - r..][..k];
                *d = kernel.iter().zip(src).map(|(&w, &v)| w * v).sum();
            } else {
                *d = kernel.iter().enumerate().map(|(t, &w)| w * row[reflect(x as isize + t as isize - r as isize)]).sum();
            }
        }
    });
    let mut out = vec![0.0f32; img.len()];
    out.par_chunks_mut(s).enumerate().filter(|(i, _)| i % s < out_rows).for_each(|(i, dst)| {
        let (c, y) = (i / s, i % s);
        for (t, &w) in kernel.iter().enumerate() {
            let src = &tmp[(c * s + reflect(y as isize + t as isize - r as isize)) * s..][..s];
            for (d, &v) in dst.iter_mut().zip(src) {
                *d += w * v;
            }
        }
    });
    out
}

/// One detection in original-image pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// `sigmoid(max logit)`.
    pub score: f32,
    /// Index of the query with the max logit.
    pub label: usize,
    /// `[x1, y1, x2, y2]` in pixels of the original image.
    pub bbox: [f32; 4],
    /// Index of the predicted box (patch) it came from.
    pub index: usize,
}

/// `post_process_object_detection` for one image: `logits` `[P, Q]`, `pred_boxes` `[P, 4]`,
/// original size `(height, width)`; detections in patch order.
pub fn postprocess(logits: &[f32], pred_boxes: &[f32], queries: usize, size: (usize, usize), threshold: f32) -> Result<Vec<Detection>> {
    if queries == 0 || !logits.len().is_multiple_of(queries) || pred_boxes.len() != logits.len() / queries * 4 {
        return Err(Error::Input(format!(
            "owlv2 post-processing: logits [P, {queries}] and pred_boxes [P, 4] do not match ({} and {} values)",
            logits.len(),
            pred_boxes.len()
        )));
    }
    let scale = size.0.max(size.1) as f32;
    let mut out = Vec::new();
    for (p, row) in logits.chunks_exact(queries).enumerate() {
        // torch.max(dim=-1): the first maximum.
        let (label, max) = row.iter().enumerate().fold((0, row[0]), |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) });
        let score = 1.0 / (1.0 + (-max).exp());
        if score > threshold {
            let b = &pred_boxes[p * 4..p * 4 + 4];
            let (cx, cy, w, h) = (b[0], b[1], b[2], b[3]);
            let bbox = [(cx - 0.5 * w) * scale, (cy - 0.5 * h) * scale, (cx + 0.5 * w) * scale, (cy + 0.5 * h) * scale];
            out.push(Detection { score, label, bbox, index: p });
        }
    }
    Ok(out)
}

/// Area `(x2 - x1) * (y2 - y1)`.
pub fn area(b: &[f32; 4]) -> f32 {
    (b[2] - b[0]) * (b[3] - b[1])
}

/// IoU of two `[x1, y1, x2, y2]` boxes, in f32 as the reference computes it (NaN for two empty boxes).
pub fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let inter = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0) * (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    inter / (area(a) + area(b) - inter)
}

/// Indices of the detections kept by the overlap filter: for `i` in order, each later `j`
/// overlapping it (IoU > 0) is dropped if not larger, else `i` is dropped and the scan of
/// `i` stops (the reference's `_merge_overlapping_boxes_keep_largest`).
pub fn filter_overlaps(dets: &[Detection]) -> Vec<usize> {
    let mut keep = vec![true; dets.len()];
    for i in 0..dets.len() {
        if !keep[i] {
            continue;
        }
        for j in i + 1..dets.len() {
            if !keep[j] {
                continue;
            }
            if iou(&dets[i].bbox, &dets[j].bbox) > 0.0 {
                if area(&dets[i].bbox) >= area(&dets[j].bbox) {
                    keep[j] = false;
                } else {
                    keep[i] = false;
                    break;
                }
            }
        }
    }
    (0..dets.len()).filter(|&i| keep[i]).collect()
}

/// The chosen detection among `kept`: the highest score (first on ties), or, given the previous
/// step's box, the highest IoU with it, falling back to the highest score when none overlaps it.
pub fn choose(dets: &[Detection], kept: &[usize], previous: Option<&[f32; 4]>) -> Option<usize> {
    let argmax = |f: &dyn Fn(usize) -> f32| {
        kept.iter().copied().fold(None, |best: Option<(usize, f32)>, i| match best {
            Some((_, v)) if f(i) <= v => best,
            _ => Some((i, f(i))),
        })
    };
    if let Some(prev) = previous {
        let overlap = |i: usize| {
            let v = iou(&dets[i].bbox, prev);
            if v.is_nan() { 0.0 } else { v }
        };
        if let Some((i, v)) = argmax(&overlap)
            && v > 0.0
        {
            return Some(i);
        }
    }
    argmax(&|i| dets[i].score).map(|(i, _)| i)
}

/// The whole of docs/DESIGN.md (One control step) step 2 after the model: post-processing, overlap filter, choice.
pub fn best_box(
    logits: &[f32],
    pred_boxes: &[f32],
    queries: usize,
    size: (usize, usize),
    threshold: f32,
    previous: Option<&[f32; 4]>,
) -> Result<Option<Detection>> {
    let dets = postprocess(logits, pred_boxes, queries, size, threshold)?;
    let kept = filter_overlaps(&dets);
    Ok(choose(&dets, &kept, previous).map(|i| dets[i]))
}
