//! One control step (docs/DESIGN.md (One control step)): views in ([`views`]), the models and rules
//! around them ([`policy`]), object-centric embeddings, the auxiliary stop and
//! the action semantics ([`object_embedding`](mod@object_embedding), [`stop`]), and debug images.
//!
//! This module holds the two geometric types they share: a binary [`Mask`] in
//! panorama (or feature-grid) pixels and an inclusive [`PixelBox`].

pub mod debug;
pub mod object_embedding;
pub mod policy;
pub mod stitch;
pub mod stop;
pub mod track_state;
pub mod views;

pub use object_embedding::{ObjectEmbedding, object_embedding, panorama_features};
pub use policy::{BoxChoice, Goal, Models, Observation, OnLost, Policy, PolicyConfig, Segment, SegmentMode, StepOutcome, Timings, TrackState};
pub use stop::{Action, AuxStop, AuxStopSignal, Direction, Displacement, Episode, EpisodeStatus, IouKind, box_iou, center_of_mass, com_dx, mask_iou};
pub use views::ViewSet;

use crate::error::{Error, Result};

/// An axis-aligned box of pixel indices, inclusive on both ends: `x1..=x2`, `y1..=y2`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PixelBox {
    /// First column.
    pub x1: u32,
    /// First row.
    pub y1: u32,
    /// Last column (inclusive).
    pub x2: u32,
    /// Last row (inclusive).
    pub y2: u32,
}

impl PixelBox {
    /// `[x1, y1, x2, y2]` as floats, the decoder's and IoU's box form.
    pub fn to_f32(self) -> [f32; 4] {
        [self.x1 as f32, self.y1 as f32, self.x2 as f32, self.y2 as f32]
    }

    /// The box as the reference passes it on: `[0, 0, 0, 0]` when there is none
    /// (no detection, empty mask). A one-pixel mask at (0, 0) gives the same
    /// value, as in the reference.
    pub fn or_zeros(b: Option<PixelBox>) -> [f32; 4] {
        b.map_or([0.0; 4], PixelBox::to_f32)
    }

    /// Columns covered (`x2 - x1 + 1`).
    pub fn width(self) -> usize {
        (self.x2 - self.x1) as usize + 1
    }

    /// Rows covered (`y2 - y1 + 1`).
    pub fn height(self) -> usize {
        (self.y2 - self.y1) as usize + 1
    }
}

/// A binary mask, row-major `[height, width]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    height: usize,
    width: usize,
    data: Vec<bool>,
}

impl Mask {
    /// A mask from row-major data; errors when `data` does not have `height * width` cells.
    pub fn new(height: usize, width: usize, data: Vec<bool>) -> Result<Self> {
        if data.len() != height * width {
            return Err(Error::Input(format!("mask: {} cells for a {height}x{width} mask, expected {}", data.len(), height * width)));
        }
        Ok(Mask { height, width, data })
    }

    /// An all-false mask (nothing detected).
    pub fn empty(height: usize, width: usize) -> Self {
        Mask { height, width, data: vec![false; height * width] }
    }

    /// A mask with `f(y, x)` at each cell.
    pub fn from_fn(height: usize, width: usize, mut f: impl FnMut(usize, usize) -> bool) -> Self {
        let mut data = Vec::with_capacity(height * width);
        for y in 0..height {
            for x in 0..width {
                data.push(f(y, x));
            }
        }
        Mask { height, width, data }
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Row-major cells.
    pub fn data(&self) -> &[bool] {
        &self.data
    }

    /// The cell at row `y`, column `x`.
    pub fn get(&self, y: usize, x: usize) -> bool {
        self.data[y * self.width + x]
    }

    /// Sets the cell at row `y`, column `x`.
    pub fn set(&mut self, y: usize, x: usize, v: bool) {
        self.data[y * self.width + x] = v;
    }

    /// Number of set cells.
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&v| v).count()
    }

    /// Whether no cell is set.
    pub fn is_empty(&self) -> bool {
        !self.data.iter().any(|&v| v)
    }

    /// Inclusive tight box of the set cells (`min x, min y, max x, max y`), `None` when empty.
    pub fn tight_box(&self) -> Option<PixelBox> {
        let (mut x1, mut y1, mut x2, mut y2) = (usize::MAX, usize::MAX, 0, 0);
        for (y, row) in self.data.chunks_exact(self.width.max(1)).enumerate() {
            if let (Some(first), Some(last)) = (row.iter().position(|&v| v), row.iter().rposition(|&v| v)) {
                x1 = x1.min(first);
                x2 = x2.max(last);
                y1 = y1.min(y);
                y2 = y;
            }
        }
        (x1 != usize::MAX).then_some(PixelBox { x1: x1 as u32, y1: y1 as u32, x2: x2 as u32, y2: y2 as u32 })
    }

    /// `F.interpolate(mode="nearest")` to `height x width` (ATen's legacy nearest index rule).
    pub fn resize_nearest(&self, height: usize, width: usize) -> Mask {
        if (height, width) == (self.height, self.width) {
            return self.clone();
        }
        let data = crate::nn::interpolate::resize_nearest(&self.data, (self.height, self.width), (height, width));
        Mask { height, width, data }
    }
}
