//! The training step on the flex device, on host f32 slices: the decoder's
//! forward, the cross-entropy, a hand-written backward and Adam.
//!
//! Two ways to hold the parameters, one skeleton ([`run_step`]: forward, loss, backward last
//! layer first):
//! - [`HostStep`] (AVX2 + FMA): every weight and its two moments in the tiled layout of
//!   [`thin`], kept across steps, so that the forward and the fused backward stream them
//!   sequentially; the trainer holds one for a whole run and writes the parameters back
//!   ([`HostStep::write_back`]) where it validates or saves;
//! - row-major in the [`Params`] tensors with the `gemm` crate for every product (its
//!   operands given by strides, so that no transpose is ever copied): the path of CPUs
//!   without AVX2.
//!
//! burn's autodiff (the path every other device takes, [`super::trainer::train_step_burn`])
//! is the reference both are tested against (`tests` below, odd sizes). What makes them
//! faster than the autodiff graph:
//! - no transposed copies: `dX = dY Wᵀ` and `dW = Xᵀ dY` read `W` and `X` in place;
//! - the gradient of a weight is handed to Adam while it is in cache (in registers, tiled):
//!   it never goes to memory, and Adam's moments and the parameter are read and written once
//!   per step, in place;
//! - a layer's weight is updated as soon as its `dX` has been computed (it is not needed
//!   afterwards), which is the same arithmetic as computing every gradient first: no
//!   gradient depends on an updated weight;
//! - only the box-feature half of `dH₀` is computed: the other half is the gradient of the
//!   score matrix, which depends on no weight;
//! - SiLU's derivative `σ(z) (1 + z (1 - σ(z)))` (ATen's `silu_backward`) from the stored
//!   pre-activations, 16 lanes at a time.
//!
//! Adam's per-element arithmetic is [`crate::nn::cpu::adam::adam_apply`]'s (the tiled kernels
//! run its 8-lane form on the gradient in registers), shared with the burn path, so every path
//! computes the same update from the same gradient.

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::tensor::{DType, Tensor};
use rayon::prelude::*;

use super::adam::{Adam, adam_consts};
use super::model::Params;
use crate::checkpoint::{to_device, to_host};
use crate::error::{Error, Result};
use crate::nn::cpu::adam::adam_apply;
use crate::nn::cpu::buf::AlignedBuf;
use crate::nn::cpu::math::{silu_backward, silu_into as silu};
use crate::nn::cpu::strided::{Mat, matmul};
use crate::nn::cpu::thin::{self, Tiled, Update};

/// The layer shapes `(d_in, d_out)`: box MLP, trunk, fused heads.
type Dims = [(usize, usize); 7];

/// One way of holding the seven layers: their forward and their backward (which also
/// updates, or collects, the layer's gradients).
trait Layers {
    /// `out[b, d_out] = x[b, d_in] W_k + b_k`.
    fn forward(&self, k: usize, x: &[f32], b: usize, out: &mut [f32]);
    /// The input gradient `[b, dx_rows]` of layer `k` (from its weight before any update), its
    /// weight and bias gradients handed on.
    fn backward(&mut self, k: usize, x: &[f32], dy: &[f32], b: usize, dx_rows: usize) -> Vec<f32>;
}

/// The forward, the loss and the backward of one batch through `layers`. Returns the loss and
/// the `[b, 9]` logits.
fn run_step(layers: &mut impl Layers, boxes: &[f32], scores: &[f32], labels: &[[u8; 3]], d: Dims) -> (f32, Vec<f32>) {
    let b = labels.len();
    let t2 = d[1].1;
    // Forward. xs[k] is the input of layer k, zs[k] its pre-activation output (k < 6).
    let mut xs: Vec<Vec<f32>> = Vec::with_capacity(7);
    let mut zs: Vec<Vec<f32>> = Vec::with_capacity(6);
    xs.push(boxes.to_vec());
    for (k, &(_, dout)) in d.iter().enumerate() {
        let mut z = vec![0.0f32; b * dout];
        layers.forward(k, &xs[k], b, &mut z);
        if k == 6 {
            zs.push(z);
            break;
        }
        let next = if k == 1 {
            // h₀ = [silu(box features) | scores]
            let mut h = vec![0.0f32; b * 2 * t2];
            h.par_chunks_mut(2 * t2).zip(z.par_chunks(t2)).zip(scores.par_chunks(t2)).for_each(|((row, z), s)| {
                silu(z, &mut row[..t2]);
                row[t2..].copy_from_slice(s);
            });
            h
        } else {
            let mut a = vec![0.0f32; z.len()];
            a.par_chunks_mut(ELEMENTWISE).zip(z.par_chunks(ELEMENTWISE)).for_each(|(a, z)| silu(z, a));
            a
        };
        zs.push(z);
        xs.push(next);
    }
    let logits = zs.pop().expect("logits");
    // Cross-entropy over the b x 3 (sample, head) pairs and its gradient.
    let n = (b * 3) as f32;
    let mut loss = 0.0f32;
    let mut g = vec![0.0f32; b * 9];
    for (i, l) in labels.iter().enumerate() {
        for h in 0..3 {
            let x = &logits[i * 9 + h * 3..i * 9 + h * 3 + 3];
            let m = x[0].max(x[1]).max(x[2]);
            let e = [(x[0] - m).exp(), (x[1] - m).exp(), (x[2] - m).exp()];
            let s = e[0] + e[1] + e[2];
            let c = l[h] as usize;
            loss += (x[c] - m) - s.ln();
            for j in 0..3 {
                g[i * 9 + h * 3 + j] = (e[j] / s - if j == c { 1.0 } else { 0.0 }) / n;
            }
        }
    }
    let loss = -loss / n;
    // Backward, last layer first; a layer's weight is updated once its dX is computed.
    for k in (0..7).rev() {
        // dX only for the box-feature columns of h₀ (layer 2) and none for the boxes (layer 0).
        let dx_rows = match k {
            0 => 0,
            2 => t2,
            _ => d[k].0,
        };
        let mut dx = layers.backward(k, &xs[k], &g, b, dx_rows);
        if k > 0 {
            dx.par_chunks_mut(ELEMENTWISE).zip(zs[k - 1].par_chunks(ELEMENTWISE)).for_each(|(dx, z)| silu_backward(z, dx));
            g = dx;
        }
    }
    (loss, logits)
}

/// Elements per task of the step's element-wise work (SiLU and its derivative, on `[b, 1024]`
/// to `[b, 4096]`): enough to be worth a task, few enough that both threads get some.
const ELEMENTWISE: usize = 8192;

/// The bias gradient `Σ_b dY` of `dy` `[b, d_out]`.
fn column_sums(dy: &[f32], b: usize, d_out: usize) -> Vec<f32> {
    let mut db = vec![0.0f32; d_out];
    for r in 0..b {
        for (acc, v) in db.iter_mut().zip(&dy[r * d_out..(r + 1) * d_out]) {
            *acc += v;
        }
    }
    db
}

/// What happens to a layer's gradients once they are computed (either way of holding the layers).
enum Sink<'a> {
    /// Adam's update of the parameter in place, with these constants.
    Adam([f32; 6]),
    /// Collected (tests), row-major: one vector per parameter tensor, last layer first, bias
    /// before weight.
    Collect(&'a mut Vec<Vec<f32>>),
}

/// One layer held by [`HostStep`]: the weight and its moments tiled, the bias and its moments.
#[derive(Debug, Clone)]
struct TiledLayer {
    layout: Tiled,
    w: AlignedBuf,
    wm: AlignedBuf,
    wv: AlignedBuf,
    b: Vec<f32>,
    bm: Vec<f32>,
    bv: Vec<f32>,
}

/// The decoder's parameters and Adam's moments in the tiled layout of [`thin`] (AVX2 + FMA),
/// for many steps in a row: the weights are tiled once, not on every step.
///
/// Between [`HostStep::new`] and [`HostStep::write_back`] it holds the training state: the
/// [`Params`] tensors and the [`Adam`] moments it was made from are not updated by
/// [`HostStep::step`] (Adam's step count and learning rate are: they are read and counted
/// there).
#[derive(Debug, Clone)]
pub struct HostStep {
    dims: Dims,
    layers: Vec<TiledLayer>,
}

/// [`HostStep`]'s layers with what their gradients are for.
struct TiledLayers<'a> {
    layers: &'a mut [TiledLayer],
    sink: Sink<'a>,
}

impl Layers for TiledLayers<'_> {
    fn forward(&self, k: usize, x: &[f32], b: usize, out: &mut [f32]) {
        let l = &self.layers[k];
        thin::forward(x, b, &l.w, l.layout, &l.b, out);
    }

    fn backward(&mut self, k: usize, x: &[f32], dy: &[f32], b: usize, dx_rows: usize) -> Vec<f32> {
        let l = &mut self.layers[k];
        let mut dx = vec![0.0f32; b * dx_rows];
        let db = column_sums(dy, b, l.layout.n);
        match &mut self.sink {
            Sink::Adam(consts) => {
                thin::backward(x, dy, b, &mut l.w, l.layout, &mut dx, dx_rows, Update::Adam { m: &mut l.wm, v: &mut l.wv, consts: *consts });
                adam_apply(&mut l.b, &db, &mut l.bm, &mut l.bv, *consts);
            }
            Sink::Collect(out) => {
                let mut g = vec![0.0f32; l.layout.len()];
                thin::backward(x, dy, b, &mut l.w, l.layout, &mut dx, dx_rows, Update::Store(&mut g));
                out.push(db);
                out.push(l.layout.untile(&g));
            }
        }
        dx
    }
}

/// A parameter tensor's values on the host, f32.
fn host_f32(t: &Tensor<2>) -> Result<Vec<f32>> {
    to_host(t.clone())?.to_f32().ok_or_else(|| Error::Backend("cpu training step: a parameter is not f32".into()))
}

impl HostStep {
    /// The state of `params` and `adam`'s moments, tiled.
    ///
    /// # Errors
    /// When the CPU lacks AVX2 + FMA ([`thin::available`]), the moments do not match the
    /// parameters, or a tensor cannot be read.
    pub fn new(params: &Params, adam: &Adam) -> Result<Self> {
        if !thin::available() {
            return Err(Error::Backend("cpu training step: the tiled kernels need AVX2 + FMA".into()));
        }
        check_moments(params, adam)?;
        let dims = dims(params);
        let mut layers = Vec::with_capacity(7);
        for (k, &(d_in, d_out)) in dims.iter().enumerate() {
            let layout = Tiled { k: d_in, n: d_out };
            let w = host_f32(&params.tensors[2 * k])?;
            layers.push(TiledLayer {
                layout,
                w: layout.tile(&w),
                wm: layout.tile(&adam.m[2 * k]),
                wv: layout.tile(&adam.v[2 * k]),
                b: host_f32(&params.tensors[2 * k + 1])?,
                bm: adam.m[2 * k + 1].clone(),
                bv: adam.v[2 * k + 1].clone(),
            });
        }
        Ok(HostStep { dims, layers })
    }

    /// One training step (forward, cross-entropy, backward, Adam at `adam.lr`, counted in
    /// `adam.step`) on boxes `[b, 8]`, flattened score matrices `[b, T²]` and labels. Returns
    /// the loss and the predictions of the forward (before the update).
    pub fn step(&mut self, adam: &mut Adam, boxes: &[f32], scores: &[f32], labels: &[[u8; 3]]) -> Result<(f32, Vec<[u8; 3]>)> {
        check_batch(self.dims, boxes, scores, labels)?;
        adam.step += 1;
        let sink = Sink::Adam(adam_consts(adam.lr, adam.step));
        let (loss, logits) = run_step(&mut TiledLayers { layers: &mut self.layers, sink }, boxes, scores, labels, self.dims);
        Ok((loss, super::model::predictions(&logits)))
    }

    /// The loss, `[b, 9]` logits and the gradients (one per parameter tensor, in
    /// [`Params::tensors`] order, row-major) of one batch, without an update (tests).
    fn gradients(&mut self, boxes: &[f32], scores: &[f32], labels: &[[u8; 3]]) -> Result<(f32, Vec<f32>, Vec<Vec<f32>>)> {
        check_batch(self.dims, boxes, scores, labels)?;
        let mut grads = Vec::new();
        let (loss, logits) = run_step(&mut TiledLayers { layers: &mut self.layers, sink: Sink::Collect(&mut grads) }, boxes, scores, labels, self.dims);
        // Collected last layer first, bias before weight: reversed, parameter order.
        grads.reverse();
        Ok((loss, logits, grads))
    }

    /// Writes the current parameters into `params` (new tensors on their device) and the
    /// moments into `adam`.
    ///
    /// # Errors
    /// When `params` or `adam` are not of this state's architecture.
    pub fn write_back(&self, params: &mut Params, adam: &mut Adam) -> Result<()> {
        if dims(params) != self.dims {
            return Err(Error::Backend(format!("cpu training step: parameters of layers {:?} written back into {:?}", self.dims, dims(params))));
        }
        check_moments(params, adam)?;
        for (k, l) in self.layers.iter().enumerate() {
            let device = params.tensors[2 * k].device();
            let (d_in, d_out) = (l.layout.k, l.layout.n);
            params.tensors[2 * k] = to_device(l.layout.untile(&l.w), [d_in, d_out], &device);
            params.tensors[2 * k + 1] = to_device(l.b.clone(), [1, d_out], &device);
            adam.m[2 * k] = l.layout.untile(&l.wm);
            adam.v[2 * k] = l.layout.untile(&l.wv);
            adam.m[2 * k + 1].clone_from(&l.bm);
            adam.v[2 * k + 1].clone_from(&l.bv);
        }
        Ok(())
    }
}

/// Rows of `dW` computed (and updated) per task: about 64 K floats (256 KiB:
/// the block is still in L2 when Adam reads it).
fn block_rows(d_out: usize) -> usize {
    (BLOCK / d_out.max(1)).max(1)
}

/// Target floats of a `dW` block.
const BLOCK: usize = 1 << 16;

thread_local! {
    static SCRATCH: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// The row-major parameters (the [`Params`] tensors as mutable slices) with Adam's moments
/// and what their gradients are for: the `gemm` crate for every product.
struct RowMajor<'a, 'b> {
    w: &'a mut [&'b mut [f32]],
    dims: Dims,
    adam: Option<&'a mut Adam>,
    sink: Sink<'a>,
}

impl Layers for RowMajor<'_, '_> {
    fn forward(&self, k: usize, x: &[f32], b: usize, out: &mut [f32]) {
        let (d_in, d_out) = self.dims[k];
        let bias = &self.w[2 * k + 1][..d_out];
        for r in 0..b {
            out[r * d_out..(r + 1) * d_out].copy_from_slice(bias);
        }
        matmul(b, d_out, d_in, Mat::rows(x, d_in), Mat::rows(&self.w[2 * k][..], d_out), out, d_out, true, true);
    }

    fn backward(&mut self, k: usize, x: &[f32], dy: &[f32], b: usize, dx_rows: usize) -> Vec<f32> {
        let (d_in, d_out) = self.dims[k];
        let (wk, rest) = self.w.split_at_mut(2 * k + 1);
        let (w, bias) = (&mut wk[2 * k], &mut rest[0]);
        let mut dx = vec![0.0f32; b * dx_rows];
        // dX = dY Wᵀ: the first dx_rows rows of W, read through swapped strides.
        matmul(b, dx_rows, d_out, Mat::rows(dy, d_out), Mat::t(&w[..dx_rows * d_out], d_out), &mut dx, dx_rows, false, true);
        let db = column_sums(dy, b, d_out);
        // Rows r0.. of Xᵀ: element (i, r) = x[r * d_in + r0 + i].
        let xt = |r0: usize| Mat { data: &x[r0..], rs: 1, cs: d_in };
        let dy = Mat::rows(dy, d_out);
        match (&mut self.sink, self.adam.as_deref_mut()) {
            (Sink::Adam(consts), Some(adam)) => {
                let consts = *consts;
                let (m0, m1) = adam.m.split_at_mut(2 * k + 1);
                let (v0, v1) = adam.v.split_at_mut(2 * k + 1);
                let (wm, wv, bm, bv) = (&mut m0[2 * k][..], &mut v0[2 * k][..], &mut m1[0][..], &mut v1[0][..]);
                let rows = block_rows(d_out);
                let blk = rows * d_out;
                w.par_chunks_mut(blk).zip(wm.par_chunks_mut(blk)).zip(wv.par_chunks_mut(blk)).enumerate().for_each(|(i, ((w, m), v))| {
                    let n = w.len() / d_out;
                    // Taken out of the thread-local (not borrowed), so a nested use cannot conflict.
                    let mut g = SCRATCH.take();
                    g.resize(w.len(), 0.0);
                    matmul(n, d_out, b, xt(i * rows), dy, &mut g, d_out, false, false);
                    adam_apply(w, &g, m, v, consts);
                    SCRATCH.set(g);
                });
                adam_apply(bias, &db, bm, bv, consts);
            }
            (Sink::Collect(out), _) => {
                let mut g = vec![0.0f32; d_in * d_out];
                matmul(d_in, d_out, b, xt(0), dy, &mut g, d_out, false, true);
                out.push(db);
                out.push(g);
            }
            (Sink::Adam(_), None) => unreachable!("an Adam sink comes with Adam's moments"),
        }
        dx
    }
}

/// The parameters as mutable f32 slices: the flex tensors taken out of `params`
/// (uniquely owned ones are mutated in place, shared ones copied first), put
/// back by [`put_back`].
fn take_params(params: &mut Params) -> Result<Vec<FlexTensor>> {
    let tensors = std::mem::take(&mut params.tensors);
    let mut out = Vec::with_capacity(tensors.len());
    for t in tensors {
        let t = match t.try_into_primitive::<Flex>() {
            Ok(t) => t,
            Err(_) => return Err(Error::Backend("cpu training step: a parameter is not on the flex device".into())),
        };
        let t = if t.dtype() != DType::F32 {
            Tensor::<2>::from_primitive::<Flex>(t).cast(DType::F32).try_into_primitive::<Flex>().map_err(|_| Error::Backend("flex".into()))?
        } else {
            t
        };
        let t = match t.layout().contiguous_offsets() {
            Some((0, _)) => t,
            _ => t.to_contiguous(),
        };
        out.push(t);
    }
    Ok(out)
}

fn put_back(params: &mut Params, tensors: Vec<FlexTensor>) {
    params.tensors = tensors.into_iter().map(Tensor::<2>::from_primitive::<Flex>).collect();
}

fn slice_mut(t: &mut FlexTensor) -> &mut [f32] {
    let n = t.layout().num_elements();
    &mut t.storage_mut::<f32>()[..n]
}

/// Checks the inputs of a step against the architecture.
fn check_batch(d: Dims, boxes: &[f32], scores: &[f32], labels: &[[u8; 3]]) -> Result<usize> {
    let b = labels.len();
    let t2 = d[1].1;
    if b == 0 {
        return Err(Error::Input("training step: empty batch".into()));
    }
    if boxes.len() != b * 8 || scores.len() != b * t2 {
        return Err(Error::Input(format!(
            "training step: {b} labels, {} box values (expected {}), {} score values (expected {})",
            boxes.len(),
            b * 8,
            scores.len(),
            b * t2
        )));
    }
    if let Some(l) = labels.iter().find(|l| l.iter().any(|&c| c > 2)) {
        return Err(Error::Input(format!("training step: label {l:?} outside {{0, 1, 2}}")));
    }
    Ok(b)
}

/// Checks Adam's moments against the parameters.
fn check_moments(params: &Params, adam: &Adam) -> Result<()> {
    if adam.m.len() != params.tensors.len() || adam.v.len() != params.tensors.len() {
        return Err(Error::Backend(format!("Adam: {} moment tensors for {} parameters", adam.m.len(), params.tensors.len())));
    }
    for (k, t) in params.tensors.iter().enumerate() {
        let n: usize = t.dims().iter().product();
        if adam.m[k].len() != n || adam.v[k].len() != n {
            return Err(Error::Backend(format!("Adam: parameter {k} has {n} elements, its moments {} and {}", adam.m[k].len(), adam.v[k].len())));
        }
    }
    Ok(())
}

/// The layer shapes `(d_in, d_out)`: box MLP, trunk, fused heads.
fn dims(params: &Params) -> Dims {
    let c = &params.config;
    let (t2, h, bh) = (c.box_features(), c.hidden, c.box_hidden);
    [(8, bh), (bh, t2), (2 * t2, h), (h, h), (h, h), (h, h), (h, 9)]
}

/// One training step (forward, cross-entropy, backward, Adam) on host inputs:
/// boxes `[b, 8]`, flattened score matrices `[b, T²]`, labels. Returns the loss
/// and the predictions of the forward (before the update).
///
/// With AVX2 + FMA this tiles the parameters, steps and writes them back: for many steps in a
/// row, keep a [`HostStep`] instead (the trainer does).
pub fn train_step(params: &mut Params, adam: &mut Adam, boxes: &[f32], scores: &[f32], labels: &[[u8; 3]]) -> Result<(f32, Vec<[u8; 3]>)> {
    train_step_via(params, adam, boxes, scores, labels, thin::available())
}

/// [`train_step`] tiled (`tiled`, through a [`HostStep`]) or row-major with the `gemm` crate.
fn train_step_via(params: &mut Params, adam: &mut Adam, boxes: &[f32], scores: &[f32], labels: &[[u8; 3]], tiled: bool) -> Result<(f32, Vec<[u8; 3]>)> {
    check_batch(dims(params), boxes, scores, labels)?;
    check_moments(params, adam)?;
    if tiled {
        let mut host = HostStep::new(params, adam)?;
        let out = host.step(adam, boxes, scores, labels)?;
        host.write_back(params, adam)?;
        return Ok(out);
    }
    let d = dims(params);
    let mut tensors = take_params(params)?;
    adam.step += 1;
    let sink = Sink::Adam(adam_consts(adam.lr, adam.step));
    let (loss, logits) = {
        let mut w: Vec<&mut [f32]> = tensors.iter_mut().map(slice_mut).collect();
        run_step(&mut RowMajor { w: &mut w, dims: d, adam: Some(adam), sink }, boxes, scores, labels, d)
    };
    put_back(params, tensors);
    Ok((loss, super::model::predictions(&logits)))
}

/// The loss, `[b, 9]` logits and the gradients (one per parameter tensor, in
/// [`Params::tensors`] order) of one batch, without an update (tests).
pub fn gradients(params: &mut Params, boxes: &[f32], scores: &[f32], labels: &[[u8; 3]]) -> Result<(f32, Vec<f32>, Vec<Vec<f32>>)> {
    gradients_on(params, boxes, scores, labels, thin::available())
}

/// [`gradients`] through the tiled kernels of [`thin`] or (`tiled` false) row-major with the
/// `gemm` crate.
fn gradients_on(params: &mut Params, boxes: &[f32], scores: &[f32], labels: &[[u8; 3]], tiled: bool) -> Result<(f32, Vec<f32>, Vec<Vec<f32>>)> {
    let d = dims(params);
    check_batch(d, boxes, scores, labels)?;
    if tiled {
        let zeros = |t: &Tensor<2>| vec![0.0f32; t.dims().iter().product()];
        let adam = Adam { lr: 0.0, step: 0, m: params.tensors.iter().map(zeros).collect(), v: params.tensors.iter().map(zeros).collect() };
        return HostStep::new(params, &adam)?.gradients(boxes, scores, labels);
    }
    let mut tensors = take_params(params)?;
    let mut grads = Vec::new();
    let (loss, logits) = {
        let mut w: Vec<&mut [f32]> = tensors.iter_mut().map(slice_mut).collect();
        run_step(&mut RowMajor { w: &mut w, dims: d, adam: None, sink: Sink::Collect(&mut grads) }, boxes, scores, labels, d)
    };
    put_back(params, tensors);
    // Collected last layer first, bias before weight: reversed, parameter order.
    grads.reverse();
    Ok((loss, logits, grads))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::{random_file, to_device, to_host};
    use crate::train::tokens::{scores, tokens};
    use crate::models::decoder::DecoderConfig;
    use crate::train::model;
    use crate::train::trainer::train_step_burn;

    fn device() -> burn::tensor::Device {
        crate::device::parse("cpu").unwrap()
    }

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        to_host(t).unwrap().to_f32().unwrap()
    }

    /// Worst |a - b| relative to max |b|.
    fn rel(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0.0f32, |m, x| m.max(x.abs())).max(f32::MIN_POSITIVE);
        a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    struct Case {
        config: DecoderConfig,
        b: usize,
        boxes: Vec<f32>,
        cur: Vec<f32>,
        goal: Vec<f32>,
        labels: Vec<[u8; 3]>,
    }

    /// A batch of `b` samples with 16x16 embeddings of `config.embed_dim` channels
    /// (one all-zero, as a step where nothing was detected), boxes in panorama pixels.
    fn case(config: DecoderConfig, b: usize, seed: u64) -> Case {
        let shape = vec![b, config.embed_dim, 16, 16];
        let mut f = random_file(&[("c".into(), shape.clone()), ("g".into(), shape.clone())], seed, 1.0);
        let mut cur = f.take_f32("c", &shape).unwrap();
        let goal = f.take_f32("g", &shape).unwrap();
        let per = config.embed_dim * 256;
        cur[per..2 * per].iter_mut().for_each(|x| *x = 0.0);
        let boxes = (0..b * 8).map(|i| ((i * 37 + seed as usize * 11) % 1900) as f32).collect();
        let labels = (0..b).map(|i| [(i % 3) as u8, ((i / 3 + seed as usize) % 3) as u8, ((i / 2) % 3) as u8]).collect();
        Case { config, b, boxes, cur, goal, labels }
    }

    fn configs() -> Vec<(DecoderConfig, usize)> {
        vec![
            // Odd sizes everywhere: tails of every GEMM tile and vector.
            (DecoderConfig { embed_dim: 13, pool_size: 3, box_hidden: 7, hidden: 37 }, 5),
            // Large enough for the GEMMs to split across threads and for several dW blocks per layer.
            (DecoderConfig { embed_dim: 40, pool_size: 4, box_hidden: 45, hidden: 301 }, 33),
        ]
    }

    /// Tokens and score matrices vs burn's ops.
    fn inputs(c: &Case) -> (Vec<f32>, Vec<f32>) {
        let d = device();
        let (e, p) = (c.config.embed_dim, c.config.pool_size);
        let t = p * p;
        let shape = [c.b, e, 16, 16];
        let tc = tokens(&c.cur, c.b, e, 16, 16, p);
        let tg = tokens(&c.goal, c.b, e, 16, 16, p);
        let want_c = host(model::tokens_burn(to_device(c.cur.clone(), shape, &d), p));
        let want_g = host(model::tokens_burn(to_device(c.goal.clone(), shape, &d), p));
        assert!(rel(&tc, &want_c) <= 1e-6 && rel(&tg, &want_g) <= 1e-6, "tokens: {:e} {:e}", rel(&tc, &want_c), rel(&tg, &want_g));
        let s = scores(&tc, &tg, c.b, t, e);
        let want_s = host(model::scores_burn(to_device(want_c, [c.b, t, e], &d), to_device(want_g, [c.b, t, e], &d)));
        assert!(rel(&s, &want_s) <= 1e-5, "scores: {:e}", rel(&s, &want_s));
        (c.boxes.clone(), s)
    }

    #[test]
    fn gradients_match_burn_autodiff() {
        let d = device();
        for (k, (config, b)) in configs().into_iter().enumerate() {
            let c = case(config, b, k as u64 + 1);
            let (boxes, s) = inputs(&c);
            let mut params = Params::init(config, 3, &d).unwrap();
            // burn's autodiff on the same inputs.
            let leaves = params.leaves();
            let t2 = config.box_features();
            let logits = model::logits(&leaves, to_device(boxes.clone(), [b, 8], &d).autodiff(), to_device(s.clone(), [b, t2], &d).autodiff());
            let loss = model::cross_entropy(logits.clone(), &c.labels);
            let want_loss = host(loss.clone().without_autodiff())[0];
            let want_logits = host(logits.without_autodiff());
            let grads = loss.backward();
            let want: Vec<Vec<f32>> = leaves.iter().map(|l| host(l.grad(&grads).unwrap())).collect();

            // Both paths: tiled with the thin kernels where the CPU has them, and row-major with the gemm crate.
            for tiled in [thin::available(), false] {
                let (got_loss, got_logits, got) = gradients_on(&mut params, &boxes, &s, &c.labels, tiled).unwrap();
                assert!(((got_loss - want_loss) / want_loss).abs() <= 1e-6, "config {k}: loss {got_loss} vs {want_loss}");
                assert!(rel(&got_logits, &want_logits) <= 1e-5, "config {k}: logits {:e}", rel(&got_logits, &want_logits));
                assert_eq!(got.len(), want.len());
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    let e = rel(g, w);
                    eprintln!("config {k} (tiled: {tiled}): gradient {i} ({} values): {e:.2e}", w.len());
                    assert!(w.iter().any(|x| *x != 0.0), "config {k}: gradient {i} is zero: the case tests nothing");
                    assert!(e <= 1e-4, "config {k} (tiled: {tiled}): gradient of parameter {i}: worst difference {e:e} of its largest value");
                }
            }
        }
    }

    #[test]
    fn training_steps_match_burn_autodiff() {
        let d = device();
        for ((k, (config, b)), tiled) in configs().into_iter().enumerate().flat_map(|c| [(c, thin::available()), (c, false)]) {
            let mut fast = Params::init(config, 5, &d).unwrap();
            let mut reference = fast.clone();
            // The reference's lr. Adam divides by sqrt(v̂) + eps (1e-8): where a gradient is
            // zero up to rounding while sqrt(v̂) is still near eps (the first step of a weight
            // whose gradient cancels by chance), the rounding picks how far that weight moves
            // (up to lr a step). So every weight must agree to 0.2 lr, except one whose
            // sqrt(v̂) was below 100 eps at some step, which must agree to lr (the moments,
            // below, carry the gradients' agreement without that normalisation).
            let lr = 1e-4;
            let (mut adam_f, mut adam_r) = (Adam::new(&fast, lr), Adam::new(&reference, lr));
            let t2 = config.box_features();
            let mut near_eps: Vec<Vec<bool>> = adam_r.m.iter().map(|m| vec![false; m.len()]).collect();
            for step in 0..6u64 {
                let c = case(config, b, 10 + step);
                let (boxes, s) = inputs(&c);
                let (lf, pf) = train_step_via(&mut fast, &mut adam_f, &boxes, &s, &c.labels, tiled).unwrap();
                let (lb, pb) = train_step_burn(&mut reference, &mut adam_r, to_device(boxes, [b, 8], &d), to_device(s, [b, t2], &d), &c.labels).unwrap();
                assert!(((lf - lb) / lb).abs() <= 1e-5, "config {k} step {step}: loss {lf} vs {lb}");
                assert_eq!(pf, pb, "config {k} step {step}: predictions");
                let bc2 = 1.0 - 0.999f64.powi(step as i32 + 1);
                for (u, v) in near_eps.iter_mut().zip(&adam_r.v) {
                    u.iter_mut().zip(v).for_each(|(u, v)| *u |= ((*v as f64 / bc2).sqrt()) < 100.0 * crate::train::adam::EPS);
                }
            }
            assert_eq!(adam_f.step, adam_r.step);
            let (mut worst, mut worst_m, mut exceptions) = (0.0f32, 0.0f32, 0usize);
            for (i, (a, r)) in fast.tensors.iter().zip(&reference.tensors).enumerate() {
                let dm = rel(&adam_f.m[i], &adam_r.m[i]).max(rel(&adam_f.v[i], &adam_r.v[i]));
                worst_m = worst_m.max(dm);
                assert!(dm <= 1e-5, "config {k}: moments of parameter {i}: {dm:e}");
                let (a, r) = (host(a.clone()), host(r.clone()));
                for (e, ((x, y), sensitive)) in a.iter().zip(&r).zip(&near_eps[i]).enumerate() {
                    let dw = (x - y).abs();
                    worst = worst.max(dw);
                    if dw > 0.2 * lr as f32 {
                        assert!(*sensitive && dw <= lr as f32, "config {k}: parameter {i}[{e}] differs by {dw:e} after 6 steps (sqrt(v̂) near eps: {sensitive})");
                        exceptions += 1;
                    }
                }
            }
            eprintln!("config {k} (tiled: {tiled}): Adam's moments within {worst_m:.2e} (relative), weights within {worst:.2e} ({exceptions} beyond 0.2 lr, each with sqrt(v̂) near eps)");
        }
    }

    #[test]
    fn a_held_state_steps_as_the_round_trips_do() {
        if !thin::available() {
            return;
        }
        let d = device();
        let (config, b) = configs()[1];
        let mut once = Params::init(config, 7, &d).unwrap();
        let mut held = once.clone();
        let (mut adam_once, mut adam_held) = (Adam::new(&once, 1e-3), Adam::new(&held, 1e-3));
        let mut state = HostStep::new(&held, &adam_held).unwrap();
        for step in 0..4u64 {
            let c = case(config, b, 20 + step);
            let (boxes, s) = inputs(&c);
            let a = train_step(&mut once, &mut adam_once, &boxes, &s, &c.labels).unwrap();
            let h = state.step(&mut adam_held, &boxes, &s, &c.labels).unwrap();
            assert_eq!(a, h, "step {step}: loss and predictions");
            if step == 1 {
                // A write-back in the middle (as at a validation) changes nothing that follows.
                state.write_back(&mut held, &mut adam_held).unwrap();
            }
        }
        state.write_back(&mut held, &mut adam_held).unwrap();
        assert_eq!(adam_once.step, adam_held.step);
        for (i, (x, y)) in once.tensors.iter().zip(&held.tensors).enumerate() {
            assert_eq!(host(x.clone()), host(y.clone()), "parameter {i}");
            assert_eq!(adam_once.m[i], adam_held.m[i], "first moment {i}");
            assert_eq!(adam_once.v[i], adam_held.v[i], "second moment {i}");
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let d = device();
        let config = DecoderConfig { embed_dim: 4, pool_size: 2, box_hidden: 3, hidden: 5 };
        let mut p = Params::init(config, 0, &d).unwrap();
        let mut adam = Adam::new(&p, 1e-3);
        let err = train_step(&mut p, &mut adam, &[0.0; 8], &[0.0; 15], &[[0, 1, 2]]).unwrap_err().to_string();
        assert!(err.contains("score values (expected 16)"), "{err}");
        let err = train_step(&mut p, &mut adam, &[0.0; 8], &[0.0; 16], &[[0, 3, 2]]).unwrap_err().to_string();
        assert!(err.contains("outside"), "{err}");
        let err = train_step(&mut p, &mut adam, &[], &[], &[]).unwrap_err().to_string();
        assert!(err.contains("empty"), "{err}");
        // Nothing was changed by the refused steps; the parameters are still usable.
        assert_eq!(adam.step, 0);
        assert_eq!(p.tensors.len(), 14);
        train_step(&mut p, &mut adam, &[1.0; 8], &[0.5; 16], &[[0, 1, 2]]).unwrap();
        assert_eq!(adam.step, 1);
    }
}
