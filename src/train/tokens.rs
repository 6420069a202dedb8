//! The decoder's weight-free side on host data (the flex device's fast path): object
//! embeddings to pooled tokens, and the score matrix of two token sets. [`super::model`] calls
//! these where [`serves`] says so and burn's ops elsewhere; the host step takes their output.

use rayon::prelude::*;

use crate::nn::cpu::strided::{Mat, matmul};

/// Whether the fast path serves tensors on `device`: the flex device (without
/// autodiff), unless `LASTMETER_CPU_KERNELS=0` (to compare against burn, as
/// for the models' kernels). Unlike those kernels it runs on any x86-64 (and
/// elsewhere): the GEMM picks its own instruction set.
pub fn serves(device: &burn::tensor::Device) -> bool {
    crate::nn::cpu::allowed() && matches!(device.as_dispatch(), burn::backend::DispatchDevice::Flex(_))
}

/// Flattened score matrices `[b, T²]` of current and goal tokens `[b, T, C]`:
/// `S = cur · goalᵀ` per sample.
pub fn scores(current: &[f32], goal: &[f32], b: usize, t: usize, c: usize) -> Vec<f32> {
    assert!(current.len() == b * t * c && goal.len() == b * t * c, "scores: {} and {} values for [{b}, {t}, {c}]", current.len(), goal.len());
    let mut out = vec![0.0f32; b * t * t];
    out.par_chunks_mut(t * t).enumerate().for_each(|(i, s)| score_into(&current[i * t * c..(i + 1) * t * c], &goal[i * t * c..(i + 1) * t * c], t, c, s));
    out
}

/// One sample's score matrix `out` `[T, T]` = `current · goalᵀ` of tokens `[T, C]` (what
/// [`scores`] computes for each sample of a batch).
pub fn score_into(current: &[f32], goal: &[f32], t: usize, c: usize, out: &mut [f32]) {
    matmul(t, t, c, Mat::rows(current, c), Mat::t(goal, c), out, t, false, false);
}

/// The embedding side of the decoder on host embeddings `[n, C, H, W]`:
/// `F.normalize(dim=1)` (x / max(‖x‖₂, 1e-12)) and adaptive average pooling to
/// `pool x pool` (PyTorch's windows, [`crate::models::decoder::adaptive_pool_matrix`]),
/// as `[n, pool², C]` tokens in row-major (y, x) order.
pub fn tokens(x: &[f32], n: usize, c: usize, h: usize, w: usize, pool: usize) -> Vec<f32> {
    assert_eq!(x.len(), n * c * h * w, "tokens: {} values for [{n}, {c}, {h}, {w}]", x.len());
    let t = pool * pool;
    // PyTorch's windows [floor(i L / p), ceil((i + 1) L / p)) and their weights, once.
    let windows = |len: usize| -> Vec<(usize, usize, f32)> {
        (0..pool)
            .map(|i| {
                let (a, b) = (i * len / pool, ((i + 1) * len).div_ceil(pool));
                (a, b, 1.0 / (b - a) as f32)
            })
            .collect()
    };
    let (wy, wx) = (windows(h), windows(w));
    let hw = h * w;
    let mut out = vec![0.0f32; n * t * c];
    out.par_chunks_mut(t * c).enumerate().for_each(|(s, o)| {
        let e = &x[s * c * hw..(s + 1) * c * hw];
        let mut sq = vec![0.0f32; hw];
        for ch in 0..c {
            for (a, v) in sq.iter_mut().zip(&e[ch * hw..(ch + 1) * hw]) {
                *a += v * v;
            }
        }
        let norm: Vec<f32> = sq.iter().map(|s| s.sqrt().max(1e-12)).collect();
        let mut xn = vec![0.0f32; hw];
        let mut rows = vec![0.0f32; h * pool];
        for ch in 0..c {
            for ((d, v), nv) in xn.iter_mut().zip(&e[ch * hw..(ch + 1) * hw]).zip(&norm) {
                *d = v / nv;
            }
            // Width first, then height (the order of `adaptive_avg_pool2d`'s two matmuls).
            for y in 0..h {
                let row = &xn[y * w..(y + 1) * w];
                for (ox, &(x0, x1, f)) in wx.iter().enumerate() {
                    let mut r = 0.0f32;
                    for v in &row[x0..x1] {
                        r += v * f;
                    }
                    rows[y * pool + ox] = r;
                }
            }
            for (oy, &(y0, y1, f)) in wy.iter().enumerate() {
                for ox in 0..pool {
                    let mut acc = 0.0f32;
                    for y in y0..y1 {
                        acc += rows[y * pool + ox] * f;
                    }
                    o[(oy * pool + ox) * c + ch] = acc;
                }
            }
        }
    });
    out
}
