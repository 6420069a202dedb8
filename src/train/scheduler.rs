//! `torch.optim.lr_scheduler.ReduceLROnPlateau`, step for step (torch 2.15's
//! code, one parameter group), in f64 as Python computes it.

use serde::{Deserialize, Serialize};

use super::exact::f64s;

/// Whether a larger or a smaller metric is better.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Smaller is better (a loss).
    Min,
    /// Larger is better (an accuracy; the reference's choice).
    Max,
}

/// How `threshold` is applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ThresholdMode {
    /// Relative: better means `a > best * (1 + threshold)` (max mode). PyTorch's default.
    Rel,
    /// Absolute: `a > best + threshold`.
    Abs,
}

/// The scheduler's settings and state (what `state_dict()` holds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReduceLrOnPlateau {
    /// Min or max.
    pub mode: Mode,
    /// Multiplier of the learning rate on a plateau.
    #[serde(with = "f64s")]
    pub factor: f64,
    /// Bad epochs tolerated before a reduction.
    pub patience: u32,
    /// Significance threshold.
    #[serde(with = "f64s")]
    pub threshold: f64,
    /// Relative or absolute threshold.
    pub threshold_mode: ThresholdMode,
    /// Epochs to wait after a reduction.
    pub cooldown: u32,
    /// Floor of the learning rate.
    #[serde(with = "f64s")]
    pub min_lr: f64,
    /// Reductions smaller than this are skipped.
    #[serde(with = "f64s")]
    pub eps: f64,
    /// Best metric so far (starts at -inf for max, +inf for min).
    #[serde(with = "f64s")]
    pub best: f64,
    /// Epochs since the last improvement.
    pub num_bad_epochs: u32,
    /// Remaining cooldown epochs.
    pub cooldown_counter: u32,
    /// Steps taken.
    pub last_epoch: u64,
}

impl ReduceLrOnPlateau {
    /// A scheduler with PyTorch's defaults for everything not given.
    pub fn new(mode: Mode, factor: f64, patience: u32, threshold: f64, min_lr: f64) -> Self {
        ReduceLrOnPlateau {
            mode,
            factor,
            patience,
            threshold,
            threshold_mode: ThresholdMode::Rel,
            cooldown: 0,
            min_lr,
            eps: 1e-8,
            best: match mode {
                Mode::Max => f64::NEG_INFINITY,
                Mode::Min => f64::INFINITY,
            },
            num_bad_epochs: 0,
            cooldown_counter: 0,
            last_epoch: 0,
        }
    }

    /// The reference's: mode max on training accuracy, factor 0.5, patience 30,
    /// threshold 1e-2 (relative), min lr 1e-7.
    pub fn reference() -> Self {
        Self::new(Mode::Max, 0.5, 30, 1e-2, 1e-7)
    }

    fn is_better(&self, a: f64) -> bool {
        match (self.mode, self.threshold_mode) {
            (Mode::Min, ThresholdMode::Rel) => a < self.best * (1.0 - self.threshold),
            (Mode::Min, ThresholdMode::Abs) => a < self.best - self.threshold,
            (Mode::Max, ThresholdMode::Rel) => a > self.best * (self.threshold + 1.0),
            (Mode::Max, ThresholdMode::Abs) => a > self.best + self.threshold,
        }
    }

    /// One `scheduler.step(metric)`: returns the learning rate to use from now on.
    pub fn step(&mut self, metric: f64, lr: f64) -> f64 {
        self.last_epoch += 1;
        if self.is_better(metric) {
            self.best = metric;
            self.num_bad_epochs = 0;
        } else {
            self.num_bad_epochs += 1;
        }
        if self.cooldown_counter > 0 {
            self.cooldown_counter -= 1;
            self.num_bad_epochs = 0;
        }
        let mut lr = lr;
        if self.num_bad_epochs > self.patience {
            let new_lr = (lr * self.factor).max(self.min_lr);
            if lr - new_lr > self.eps {
                lr = new_lr;
            }
            self.cooldown_counter = self.cooldown;
            self.num_bad_epochs = 0;
        }
        lr
    }
}
