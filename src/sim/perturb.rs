//! The paper's failure causes as rollout perturbations: `--perturb mask-drop=P,box-jitter=PX,light=F`.
//!
//! - `mask-drop=P`: on a fraction P of steps the target's mask is lost (an empty mask: the
//!   policy sees what a missed detection gives it, a zero box and a zero embedding);
//! - `box-jitter=PX`: on every other step the mask (and so its tight box) is shifted by a
//!   uniform offset in `[-PX, PX]` panorama pixels in x and in y: a mask that moves or changes
//!   between frames, the flicker the paper names as its main failure cause;
//! - `light=F`: the current views are rendered with the light's ambient and diffuse shares
//!   times F (F < 1: dimmer); the goal observation keeps the scene's light, as a goal image
//!   taken earlier would.
//!
//! The draws are a function of (seed, start, step), so a rollout is repeatable and two drivers
//! from the same start see the same perturbations.

use serde::Serialize;

use super::scene::Scene;
use crate::error::{Error, Result};
use crate::pipeline::Mask;
use crate::rng::SplitMix64;

/// A set of perturbations; the default perturbs nothing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Perturbation {
    /// Probability that a step's mask is lost.
    pub mask_drop: f64,
    /// Largest shift of the mask, panorama pixels, per axis.
    pub box_jitter_px: f64,
    /// Factor on the light's ambient and diffuse shares for the current views.
    pub light: f64,
}

impl Default for Perturbation {
    fn default() -> Self {
        Perturbation { mask_drop: 0.0, box_jitter_px: 0.0, light: 1.0 }
    }
}

impl Perturbation {
    /// Parses `mask-drop=P,box-jitter=PX,light=F` (any subset, any order; `none` for nothing).
    pub fn parse(s: &str) -> Result<Self> {
        let mut p = Perturbation::default();
        if s.trim() == "none" {
            return Ok(p);
        }
        for item in s.split(',').map(str::trim).filter(|i| !i.is_empty()) {
            let bad = |m: &str| Error::Input(format!("--perturb {s:?}: {item:?}: {m} (mask-drop=P in [0, 1], box-jitter=PX >= 0, light=F > 0)"));
            let (key, value) = item.split_once('=').ok_or_else(|| bad("expected KEY=VALUE"))?;
            let v: f64 = value.trim().parse().map_err(|_| bad("not a number"))?;
            if !v.is_finite() {
                return Err(bad("not a finite number"));
            }
            match key.trim() {
                "mask-drop" if (0.0..=1.0).contains(&v) => p.mask_drop = v,
                "box-jitter" if v >= 0.0 => p.box_jitter_px = v,
                "light" if v > 0.0 => p.light = v,
                "mask-drop" | "box-jitter" | "light" => return Err(bad("out of range")),
                _ => return Err(bad("unknown perturbation")),
            }
        }
        Ok(p)
    }

    /// Whether nothing is perturbed.
    pub fn is_none(&self) -> bool {
        *self == Perturbation::default()
    }

    /// Whether the mask is perturbed (only ground-truth perception has a mask to perturb).
    pub fn touches_mask(&self) -> bool {
        self.mask_drop > 0.0 || self.box_jitter_px > 0.0
    }

    /// `mask-drop=0.1,light=0.5`, or `none`: the form [`Perturbation::parse`] reads.
    pub fn label(&self) -> String {
        let mut v = Vec::new();
        if self.mask_drop > 0.0 {
            v.push(format!("mask-drop={}", self.mask_drop));
        }
        if self.box_jitter_px > 0.0 {
            v.push(format!("box-jitter={}", self.box_jitter_px));
        }
        if self.light != 1.0 {
            v.push(format!("light={}", self.light));
        }
        if v.is_empty() { "none".into() } else { v.join(",") }
    }

    /// The scene the current views are rendered in (the light scaled), when the light changes.
    pub fn observed_scene(&self, scene: &Scene) -> Option<Scene> {
        (self.light != 1.0).then(|| {
            let mut s = scene.clone();
            s.spec.light.ambient *= self.light;
            s.spec.light.diffuse *= self.light;
            s
        })
    }

    /// The mask the policy sees at step `step` of the episode from start `start`.
    pub fn mask(&self, mask: &Mask, seed: u64, start: usize, step: usize) -> Mask {
        if !self.touches_mask() {
            return mask.clone();
        }
        let mut rng = SplitMix64(crate::rng::mix(seed ^ ((start as u64) << 32) ^ step as u64));
        if rng.unit() < self.mask_drop {
            return Mask::empty(mask.height(), mask.width());
        }
        if self.box_jitter_px <= 0.0 {
            return mask.clone();
        }
        let j = self.box_jitter_px;
        let (dx, dy) = (((rng.unit() * 2.0 - 1.0) * j).round() as i64, ((rng.unit() * 2.0 - 1.0) * j).round() as i64);
        shifted(mask, dx, dy)
    }
}

/// `mask` moved by `(dx, dy)` pixels; what leaves the image is lost.
pub fn shifted(mask: &Mask, dx: i64, dy: i64) -> Mask {
    let (h, w) = (mask.height() as i64, mask.width() as i64);
    Mask::from_fn(mask.height(), mask.width(), |y, x| {
        let (sy, sx) = (y as i64 - dy, x as i64 - dx);
        (0..h).contains(&sy) && (0..w).contains(&sx) && mask.get(sy as usize, sx as usize)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_and_label_round_trip() {
        let p = Perturbation::parse("mask-drop=0.2, box-jitter=12,light=0.4").unwrap();
        assert_eq!(p, Perturbation { mask_drop: 0.2, box_jitter_px: 12.0, light: 0.4 });
        assert_eq!(Perturbation::parse(&p.label()).unwrap(), p);
        assert!(Perturbation::parse("none").unwrap().is_none());
        for bad in ["mask-drop=1.5", "light=0", "light=nan", "box-jitter=-1", "fog=1", "mask-drop"] {
            assert!(Perturbation::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn masks_drop_and_shift_repeatably() {
        let m = Mask::from_fn(20, 30, |y, x| (5..10).contains(&y) && (10..20).contains(&x));
        let drop = Perturbation { mask_drop: 1.0, ..Default::default() };
        assert!(drop.mask(&m, 0, 3, 4).is_empty());
        let jit = Perturbation { box_jitter_px: 3.0, ..Default::default() };
        let a = jit.mask(&m, 9, 1, 2);
        assert_eq!(a, jit.mask(&m, 9, 1, 2), "same (seed, start, step), same mask");
        assert_eq!(a.count(), m.count(), "a small shift inside the image keeps every cell");
        let (b0, b1) = (m.tight_box().unwrap(), a.tight_box().unwrap());
        assert!((b0.x1 as i64 - b1.x1 as i64).abs() <= 3 && (b0.y1 as i64 - b1.y1 as i64).abs() <= 3);
        assert_eq!(shifted(&m, 25, 0).count(), 0);
    }
}
