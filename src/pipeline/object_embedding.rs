//! Object-centric embedding (docs/DESIGN.md (One control step) step 5), as the released code computes it:
//!
//! 1. the panorama mask `[H, W]` is resized to the feature grid `[h, w]` with
//!    `F.interpolate(mode="nearest")` (ATen's index rule);
//! 2. the inclusive tight box of its set cells is taken;
//! 3. features and resized mask are cropped to that box and multiplied;
//! 4. `AdaptiveAvgPool2d((16, 16))` pools the crop (PyTorch's window rule, so
//!    crops smaller than 16 are upsampled by repeating cells).
//!
//! An empty resized mask gives an all-zero embedding: the reference's box is
//! then (0, 0, 0, 0) and it pools a 1 x 1 crop of a zero mask cell. A mask can
//! be non-empty at panorama resolution yet empty on the grid (a few pixels the
//! nearest resize skips): the embedding is zero, the panorama box is not.

use burn::tensor::Tensor;

use super::{Mask, PixelBox};
use crate::checkpoint::to_device;
use crate::error::{Error, Result};
use crate::models::decoder::adaptive_avg_pool2d;

/// Side of the pooled embedding (the reference's `AdaptiveAvgPool2d((16, 16))`).
pub const POOL: usize = 16;

/// The object-centric embedding of one panorama and what it was cropped from.
#[derive(Debug, Clone)]
pub struct ObjectEmbedding {
    /// `[D, 16, 16]`; zeros when the mask is empty on the feature grid.
    pub embedding: Tensor<3>,
    /// Tight box of the full-resolution mask in panorama pixels (the decoder's
    /// box input and the auxiliary stop's); `None` for an empty mask.
    pub panorama_box: Option<PixelBox>,
    /// Tight box of the mask resized to the feature grid, in grid cells (the crop); `None` if empty there.
    pub feature_box: Option<PixelBox>,
}

impl ObjectEmbedding {
    /// The decoder's box input: `[x1, y1, x2, y2]`, zeros when the mask is empty.
    pub fn box_input(&self) -> [f32; 4] {
        PixelBox::or_zeros(self.panorama_box)
    }
}

/// Per-view patch features `[N, D, h, w]` (views in panorama order) side by
/// side as one `[D, h, N*w]` map, the layout the panorama mask is resized onto.
pub fn panorama_features(views: Tensor<4>) -> Tensor<3> {
    let [n, d, h, w] = views.dims();
    views.permute([1, 2, 0, 3]).reshape([d, h, n * w])
}

/// Step 5 with the reference's 16 x 16 output: see [`object_embedding_pooled`].
pub fn object_embedding(features: Tensor<3>, mask: &Mask) -> Result<ObjectEmbedding> {
    object_embedding_pooled(features, mask, (POOL, POOL))
}

/// Step 5 for features `[D, h, w]` (e.g. `[1024, 34, 136]`) and a panorama
/// mask of any size (e.g. `640 x 1920`), pooled to `out_hw`.
pub fn object_embedding_pooled(features: Tensor<3>, mask: &Mask, out_hw: (usize, usize)) -> Result<ObjectEmbedding> {
    let [d, h, w] = features.dims();
    if d == 0 || h == 0 || w == 0 || mask.height() == 0 || mask.width() == 0 || out_hw.0 == 0 || out_hw.1 == 0 {
        return Err(Error::Input(format!(
            "object embedding: features [{d}, {h}, {w}], mask {}x{} and output {}x{} must all be non-empty",
            mask.height(),
            mask.width(),
            out_hw.0,
            out_hw.1
        )));
    }
    let device = features.device();
    let panorama_box = mask.tight_box();
    let grid = mask.resize_nearest(h, w);
    let Some(fb) = grid.tight_box() else {
        let embedding = Tensor::zeros([d, out_hw.0, out_hw.1], &device);
        return Ok(ObjectEmbedding { embedding, panorama_box, feature_box: None });
    };
    let (y1, x1, ch, cw) = (fb.y1 as usize, fb.x1 as usize, fb.height(), fb.width());
    let crop_mask: Vec<f32> = (y1..y1 + ch)
        .flat_map(|y| (x1..x1 + cw).map(move |x| (y, x)))
        .map(|(y, x)| if grid.get(y, x) { 1.0 } else { 0.0 })
        .collect();
    let crop = features.slice([0..d, y1..y1 + ch, x1..x1 + cw]) * to_device(crop_mask, [1, ch, cw], &device);
    let embedding = adaptive_avg_pool2d(crop.reshape([1, d, ch, cw]), out_hw).reshape([d, out_hw.0, out_hw.1]);
    Ok(ObjectEmbedding { embedding, panorama_box, feature_box: Some(fb) })
}
