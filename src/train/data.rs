//! Training data in memory: the embedding side of the decoder computed once
//! per step ([`model::tokens`]: `[T, C]` = 256 KiB per step at the released
//! size, a quarter of the embedding), and batches assembled from the sample list.
//!
//! The embeddings themselves stay in their (memory-mapped) files: they are
//! read once, a chunk of steps at a time, to compute the tokens.

use burn::tensor::{Device, Tensor};
use rayon::prelude::*;

use super::emb::{EmbDir, GoalRef, Rows, Sample};
use super::model;
use crate::checkpoint::{to_device, to_host};
use crate::error::{Error, Result};

/// Steps converted per forward when computing tokens (bounds the memory of one chunk).
const CHUNK: usize = 32;

/// Tokens of one dataset: the goal's and each trajectory's steps'.
#[derive(Debug, Clone)]
pub struct DatasetTokens {
    /// `[T * C]`.
    pub goal: Vec<f32>,
    /// Per trajectory `[S * T * C]`.
    pub trajectories: Vec<Vec<f32>>,
}

/// Datasets with their tokens.
#[derive(Debug)]
pub struct Prepared {
    /// The datasets (boxes, labels; embeddings mapped).
    pub datasets: Vec<EmbDir>,
    /// Their tokens.
    pub tokens: Vec<DatasetTokens>,
    /// Tokens per step (pool²).
    pub t: usize,
    /// Channels.
    pub c: usize,
}

fn host(t: Tensor<3>) -> Result<Vec<f32>> {
    Ok(to_host(t)?.to_f32().expect("f32"))
}

/// Tokens of `n` embeddings `[n, C, H, W]` given row by row.
fn tokens_of(rows: impl Iterator<Item = Result<Vec<f32>>>, shape: [usize; 3], pool: usize, device: &Device) -> Result<Vec<f32>> {
    let [c, h, w] = shape;
    let mut out = Vec::new();
    let mut chunk: Vec<f32> = Vec::with_capacity(CHUNK * c * h * w);
    let mut n = 0;
    let flush = |chunk: &mut Vec<f32>, n: &mut usize, out: &mut Vec<f32>| -> Result<()> {
        if *n > 0 {
            let x = to_device(std::mem::take(chunk), [*n, c, h, w], device);
            out.extend(host(model::tokens(x, pool))?);
            *n = 0;
        }
        Ok(())
    };
    for r in rows {
        chunk.extend(r?);
        n += 1;
        if n == CHUNK {
            flush(&mut chunk, &mut n, &mut out)?;
        }
    }
    flush(&mut chunk, &mut n, &mut out)?;
    Ok(out)
}

impl Prepared {
    /// Computes the tokens of every step of `datasets` (all with the same embedding shape);
    /// `progress` is called with the number of steps done after each trajectory.
    pub fn new(datasets: Vec<EmbDir>, pool: usize, device: &Device, progress: impl FnMut(usize)) -> Result<Self> {
        Self::build(datasets, pool, device, progress, None)
    }

    /// The score matrix `[T²]` of every sample of [`super::emb::samples`]`(datasets)`, in that
    /// order, for the training step on the flex device, which reads its batches from them: they
    /// depend on no weight, so they are computed once, not once an epoch. Each trajectory's are
    /// computed as soon as its tokens are, and those tokens are then dropped (the goal's stay):
    /// the run holds 16 KiB a sample at the released size instead of 256 KiB a step of tokens.
    /// The bits are those [`super::tokens::scores`] gives per batch. The returned preparation
    /// has boxes and labels for [`Self::scored_batch`], but no tokens for [`Self::batch`].
    pub fn scored(datasets: Vec<EmbDir>, pool: usize, device: &Device, progress: impl FnMut(usize)) -> Result<(Self, Vec<f32>)> {
        let mut scores = Vec::new();
        let prep = Self::build(datasets, pool, device, progress, Some(&mut scores))?;
        Ok((prep, scores))
    }

    fn build(datasets: Vec<EmbDir>, pool: usize, device: &Device, mut progress: impl FnMut(usize), mut scores: Option<&mut Vec<f32>>) -> Result<Self> {
        let shape = datasets.first().ok_or_else(|| Error::Input("no datasets".into()))?.embedding_shape;
        for d in &datasets {
            if d.embedding_shape != shape {
                return Err(Error::Input(format!(
                    "{}: embeddings {:?}, but {} has {:?}: all datasets must have one [C, H, W]",
                    d.root.display(),
                    d.embedding_shape,
                    datasets[0].root.display(),
                    shape
                )));
            }
        }
        let (t, c) = (pool * pool, shape[0]);
        let mut tokens = Vec::with_capacity(datasets.len());
        let mut datasets = datasets;
        for d in &mut datasets {
            let goal = tokens_of(std::iter::once(Ok(d.goal_embedding.clone())), shape, pool, device)?;
            let mut trajectories = Vec::with_capacity(d.trajectories.len());
            for traj in &mut d.trajectories {
                let rows = (0..traj.steps()).map(|i| {
                    let mut row = vec![0.0; shape.iter().product()];
                    traj.read_checked(i, &mut row).map(|()| row)
                });
                let steps = tokens_of(rows, shape, pool, device)?;
                // The raw embeddings are not needed any more: unmap them at once, so that the
                // pages read stop counting in this process's memory (one trajectory mapped at a time).
                traj.embeddings = Rows::from_f32(Vec::new(), 0, traj.embeddings.len());
                progress(traj.steps());
                match scores.as_deref_mut() {
                    Some(out) => {
                        trajectory_scores(&steps, &goal, traj.steps(), t, c, out);
                        trajectories.push(Vec::new());
                    }
                    None => trajectories.push(steps),
                }
            }
            tokens.push(DatasetTokens { goal, trajectories });
        }
        Ok(Prepared { datasets, tokens, t, c })
    }

    /// The tokens of sample `s`'s current step and of its goal, `[T, C]` each.
    fn sample_tokens(&self, s: Sample) -> (&[f32], &[f32]) {
        let tc = self.t * self.c;
        let tok = &self.tokens[s.dataset as usize];
        let ttok = &tok.trajectories[s.trajectory as usize];
        assert!(!ttok.is_empty(), "Prepared::batch on a preparation whose step tokens were dropped (Prepared::scored)");
        let t = s.step as usize;
        let goal = match s.goal {
            GoalRef::Step(g) => &ttok[g as usize * tc..(g as usize + 1) * tc],
            GoalRef::Real => &tok.goal[..],
        };
        (&ttok[t * tc..(t + 1) * tc], goal)
    }

    /// Appends sample `s`'s current and goal boxes to `boxes`; returns its label.
    fn push_boxes(&self, s: Sample, boxes: &mut Vec<f32>) -> [u8; 3] {
        let ds = &self.datasets[s.dataset as usize];
        let traj = &ds.trajectories[s.trajectory as usize];
        boxes.extend_from_slice(&traj.boxes[s.step as usize]);
        match s.goal {
            GoalRef::Step(g) => boxes.extend_from_slice(&traj.boxes[g as usize]),
            GoalRef::Real => boxes.extend_from_slice(&ds.goal_box),
        }
        traj.actions[s.step as usize]
    }

    /// Host data of the samples `idx` of `samples`.
    pub fn batch(&self, samples: &[Sample], idx: &[u32]) -> Batch {
        let tc = self.t * self.c;
        let n = idx.len();
        let mut b = Batch { n, boxes: Vec::with_capacity(n * 8), current: Vec::with_capacity(n * tc), goal: Vec::with_capacity(n * tc), labels: Vec::with_capacity(n) };
        for &i in idx {
            let s = samples[i as usize];
            b.labels.push(self.push_boxes(s, &mut b.boxes));
            let (cur, goal) = self.sample_tokens(s);
            b.current.extend_from_slice(cur);
            b.goal.extend_from_slice(goal);
        }
        b
    }

    /// Boxes `[n, 8]`, score matrices `[n, T²]` (rows of `scores`, [`Self::scored`]'s for
    /// `samples`) and labels of the samples `idx`.
    pub fn scored_batch(&self, samples: &[Sample], scores: &[f32], idx: &[u32]) -> (Vec<f32>, Vec<f32>, Vec<[u8; 3]>) {
        let tt = self.t * self.t;
        let (mut boxes, mut s, mut labels) = (Vec::with_capacity(idx.len() * 8), Vec::with_capacity(idx.len() * tt), Vec::with_capacity(idx.len()));
        for &i in idx {
            labels.push(self.push_boxes(samples[i as usize], &mut boxes));
            s.extend_from_slice(&scores[i as usize * tt..][..tt]);
        }
        (boxes, s, labels)
    }
}

/// Appends the score matrices of one trajectory's samples, in [`super::emb::samples`]'s order
/// (for each step, every later step as the goal, then the real goal), from its step tokens
/// `[steps, T, C]` and the goal's `[T, C]`.
fn trajectory_scores(steps: &[f32], goal: &[f32], n: usize, t: usize, c: usize, out: &mut Vec<f32>) {
    let (tc, tt) = (t * c, t * t);
    let pairs: Vec<(usize, Option<usize>)> = (0..n).flat_map(|s| (s + 1..n).map(move |g| (s, Some(g))).chain(std::iter::once((s, None)))).collect();
    let start = out.len();
    out.resize(start + pairs.len() * tt, 0.0);
    out[start..].par_chunks_mut(tt).zip(pairs.par_iter()).for_each(|(o, &(s, g))| {
        let goal = g.map_or(goal, |g| &steps[g * tc..(g + 1) * tc]);
        super::tokens::score_into(&steps[s * tc..(s + 1) * tc], goal, t, c, o);
    });
}

/// One batch on the host.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Samples.
    pub n: usize,
    /// `[n, 8]`: current box, goal box.
    pub boxes: Vec<f32>,
    /// `[n, T, C]` current tokens.
    pub current: Vec<f32>,
    /// `[n, T, C]` goal tokens.
    pub goal: Vec<f32>,
    /// `[n]` labels.
    pub labels: Vec<[u8; 3]>,
}

impl Batch {
    /// The decoder's inputs on `device`: boxes `[n, 8]` and flattened score matrices `[n, T²]`
    /// (the score matrix depends on no weight, so it is computed outside autodiff).
    pub fn inputs(&self, t: usize, c: usize, device: &Device) -> (Tensor<2>, Tensor<2>) {
        let boxes = to_device(self.boxes.clone(), [self.n, 8], device);
        let cur = to_device(self.current.clone(), [self.n, t, c], device);
        let goal = to_device(self.goal.clone(), [self.n, t, c], device);
        (boxes, model::scores(cur, goal))
    }
}
