//! Pre- and post-processing as `Sam2Processor` / `Sam2ImageProcessor` do it.
//!
//! * Image, 8-bit ([`preprocess`]): resized to `S x S` (aspect ratio not kept)
//!   by torchvision's `resize(antialias=True, BILINEAR)` on the uint8 image,
//!   which on CPUs with AVX2 runs ATen's fixed-point kernel
//!   ([`crate::nn::resample_u8`], bit for bit); then `(x - 255 mean) / (255 std)`
//!   with the ImageNet mean and std.
//! * Image in `[0, 1]` ([`preprocess_chw`], the pipeline's path: the reference
//!   hands its float panorama to SAM2): antialiased bilinear in f32, then
//!   `(x - mean) / std`.
//! * Boxes: x scaled by `S / width`, y by `S / height` (in f32).
//! * Masks: low-resolution logits resized bilinearly (align_corners=False, no
//!   antialias) straight to the original size, then `> 0`.

use burn::tensor::Tensor;

use crate::checkpoint::to_host;
use crate::error::{Error, Result};
use crate::nn::interpolate::{Filter, resize};
use crate::nn::resample_u8::{U8Kernel, resize_u8};

use super::Sam2Model;

/// `IMAGENET_DEFAULT_MEAN`.
pub const IMAGE_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// `IMAGENET_DEFAULT_STD`.
pub const IMAGE_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// `F.interpolate(uint8, size, mode="bilinear", align_corners=False, antialias=True)`
/// on CPU with AVX2, on `[H, W, C]` interleaved data (each channel independent).
pub fn resize_u8_bilinear_aa(data: &[u8], channels: usize, in_hw: (usize, usize), out_hw: (usize, usize)) -> Vec<u8> {
    resize_u8(data, channels, in_hw, out_hw, U8Kernel::Aten)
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

/// `pixel_values` `[3, size, size]` of an image already in `[0, 1]`, `[3, height, width]`
/// row-major: what the reference's SAM2 predictor does to its float panorama
/// (`Resize((size, size))` = bilinear with antialias, then ImageNet normalisation), and what
/// `Sam2Processor(images=float_tensor, do_rescale=False)` does.
pub fn preprocess_chw(chw: &[f32], height: usize, width: usize, size: usize) -> Result<Vec<f32>> {
    if height == 0 || width == 0 || size == 0 || chw.len() != 3 * height * width {
        return Err(Error::Input(format!(
            "sam2 pre-processing: expected 3 x {height} x {width} = {} values (non-empty) and a positive size, found {} values, size {size}",
            3 * height * width,
            chw.len()
        )));
    }
    let mut out = resize(chw, 3, (height, width), (size, size), Filter::BilinearAntialias);
    let plane = size * size;
    for c in 0..3 {
        for v in &mut out[c * plane..(c + 1) * plane] {
            *v = (*v - IMAGE_MEAN[c]) / IMAGE_STD[c];
        }
    }
    Ok(out)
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
    /// The whole processor + model + post-processing for one RGB image and `[N, 4]`
    /// boxes in its own pixel coordinates (x1, y1, x2, y2), as `Sam2Processor` does it.
    pub fn segment(&self, image: &image::RgbImage, boxes: &[f32]) -> Result<ImageMasks> {
        let (w, h) = image.dimensions();
        let s = self.input_size();
        self.segment_pixels(preprocess(image, s), (h as usize, w as usize), boxes)
    }

    /// [`Self::segment`] for an image in `[0, 1]`, `[3, height, width]` (see [`preprocess_chw`]).
    pub fn segment_chw(&self, chw: &[f32], hw: (usize, usize), boxes: &[f32]) -> Result<ImageMasks> {
        let s = self.input_size();
        self.segment_pixels(preprocess_chw(chw, hw.0, hw.1, s)?, hw, boxes)
    }

    /// Model + post-processing on pre-processed `pixel_values` `[3, S, S]` of an image of `(h, w)`.
    fn segment_pixels(&self, pixel_values: Vec<f32>, (h, w): (usize, usize), boxes: &[f32]) -> Result<ImageMasks> {
        if boxes.is_empty() || !boxes.len().is_multiple_of(4) {
            return Err(Error::Input(format!("sam2: {} box coordinates; expected a positive multiple of 4", boxes.len())));
        }
        if h == 0 || w == 0 {
            return Err(Error::Input("sam2: empty image".into()));
        }
        let s = self.input_size();
        let n = boxes.len() / 4;
        let px = crate::checkpoint::to_device(pixel_values, [1, 3, s, s], self.device());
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
