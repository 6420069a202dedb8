//! Multi-head scaled dot-product attention on token-major tensors, the one
//! attention entry point of every model.
//!
//! Operands are `[B, N, width]` tensors with their heads side by side from a
//! column on (so q, k and v can be three column ranges of one fused qkv
//! projection); the result is `[B, Nq, heads * head_dim]`, what the output
//! projection takes. On the CPU path ([`cpu::serves`]) the kernel reads the
//! operands in place; elsewhere they are narrowed, split into heads and given
//! to burn's `attention`, as before.

use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Bool, Device, Tensor, TensorData};

use crate::nn::cpu;

/// One operand: `tensor` `[B, N, width]` holds its heads at columns `col..col + heads * head_dim`.
#[derive(Debug, Clone)]
pub struct Operand {
    /// The tensor.
    pub tensor: Tensor<3>,
    /// First column of head 0.
    pub col: usize,
}

impl Operand {
    /// The heads start at column 0.
    pub fn whole(tensor: Tensor<3>) -> Self {
        Operand { tensor, col: 0 }
    }

    /// The heads start at column `col` (e.g. `D` for k in a `[B, N, 3D]` qkv).
    pub fn at(tensor: &Tensor<3>, col: usize) -> Self {
        Operand { tensor: tensor.clone(), col }
    }
}

/// A boolean mask `[B, H, Nq, Nk]` with `H` 1 (shared by every head) or the head
/// count, `true` where a query may not see a key; kept on the host.
#[derive(Debug, Clone)]
pub struct AttnMask {
    hidden: Vec<bool>,
    dims: [usize; 4],
}

impl AttnMask {
    /// From row-major flags.
    pub fn new(hidden: Vec<bool>, dims: [usize; 4]) -> Self {
        assert_eq!(hidden.len(), dims.iter().product::<usize>(), "AttnMask: {} flags for {dims:?}", hidden.len());
        AttnMask { hidden, dims }
    }

    fn tensor(&self, heads: usize, device: &Device) -> Tensor<4, Bool> {
        let [b, _, nq, nk] = self.dims;
        Tensor::<4, Bool>::from_data(TensorData::new(self.hidden.clone(), self.dims), device).expand([b, heads, nq, nk])
    }
}

/// `softmax(q k^T / sqrt(head_dim)) v` per head; `[B, Nq, heads * head_dim]`.
/// A query that sees no key gets zeros (PyTorch's SDPA on a fully masked row).
pub fn multi_head(q: Operand, k: Operand, v: Operand, heads: usize, head_dim: usize, mask: Option<&AttnMask>) -> Tensor<3> {
    let [b, nq, qw] = q.tensor.dims();
    let [kb, nk, kw] = k.tensor.dims();
    let [vb, nv, vw] = v.tensor.dims();
    let width = heads * head_dim;
    assert!(kb == b && vb == b && nv == nk, "attention: q [{b}, {nq}], k [{kb}, {nk}], v [{vb}, {nv}] do not match");
    assert!(q.col + width <= qw && k.col + width <= kw && v.col + width <= vw, "attention: {heads} heads of {head_dim} past the operand widths");
    if let Some(m) = mask {
        let [mb, mh, mq, mk] = m.dims;
        assert!(mb == b && (mh == 1 || mh == heads) && mq == nq && mk == nk, "attention: mask {:?} for [{b}, {heads}, {nq}, {nk}]", m.dims);
    }
    let device = q.tensor.device();
    if cpu::serves(&device) {
        let views = [&q, &k, &v].map(|o| cpu::View::of(o.tensor.clone()));
        fn heads_of<'a>(view: &'a cpu::View, col: usize, n: usize, w: usize, head_dim: usize) -> cpu::attention::Heads<'a> {
            cpu::attention::Heads { data: view.data(), offset: col, batch_stride: n * w, token_stride: w, head_stride: head_dim }
        }
        let cm = mask.map(|m| cpu::attention::Mask {
            hidden: &m.hidden,
            batch_stride: m.dims[1] * m.dims[2] * m.dims[3],
            head_stride: if m.dims[1] == 1 { 0 } else { m.dims[2] * m.dims[3] },
            query_stride: m.dims[3],
        });
        let shape = cpu::attention::Shape::new(b, heads, nq, nk, head_dim);
        let mut out = cpu::output(b * nq * width);
        cpu::attention::attention(
            shape,
            heads_of(&views[0], q.col, nq, qw, head_dim),
            heads_of(&views[1], k.col, nk, kw, head_dim),
            heads_of(&views[2], v.col, nk, vw, head_dim),
            cm,
            1.0 / (head_dim as f32).sqrt(),
            &mut out,
        );
        // SAFETY: attention writes every output.
        return cpu::tensor(unsafe { cpu::written(out) }, [b, nq, width]);
    }
    let split = |o: Operand, n: usize| o.tensor.narrow(2, o.col, width).reshape([b, n, heads, head_dim]).swap_dims(1, 2);
    let mask = mask.map(|m| m.tensor(heads, &device));
    let a = attention(split(q, nq), split(k, nk), split(v, nk), mask, None, AttentionModuleOptions::default());
    a.swap_dims(1, 2).reshape([b, nq, width])
}

/// `softmax(q k^T / sqrt(head_dim)) values` per head where every head weighs the same
/// `values` `[B, Nk, Dv]`: `[B, Nq, heads * Dv]`, head `h` in columns `h Dv..(h + 1) Dv`.
///
/// This is attention with the value projection moved past the softmax: the rows of the
/// softmax sum to 1, so `P (M Wᵀ + b) = (P M) Wᵀ + b`, and where the values' input `M` is
/// narrower than a head (SAM2's 64-wide memory under 256-wide heads) the product with the
/// keys' weights is the only one at full width.
pub fn multi_head_shared_values(q: Operand, k: Operand, values: &Tensor<3>, heads: usize, head_dim: usize) -> Tensor<3> {
    let [b, nq, qw] = q.tensor.dims();
    let [kb, nk, kw] = k.tensor.dims();
    let [vb, nv, dv] = values.dims();
    let width = heads * head_dim;
    assert!(kb == b && vb == b && nv == nk, "attention: q [{b}, {nq}], k [{kb}, {nk}], values [{vb}, {nv}] do not match");
    assert!(q.col + width <= qw && k.col + width <= kw, "attention: {heads} heads of {head_dim} past the operand widths");
    let scale = 1.0 / (head_dim as f32).sqrt();
    let device = q.tensor.device();
    if cpu::serves(&device) {
        let views = [&q.tensor, &k.tensor, values].map(|t| cpu::View::of(t.clone()));
        fn at(view: &cpu::View, col: usize, n: usize, w: usize, head_stride: usize) -> cpu::attention::Heads<'_> {
            cpu::attention::Heads { data: view.data(), offset: col, batch_stride: n * w, token_stride: w, head_stride }
        }
        let shape = cpu::attention::Shape { batch: b, heads, nq, nk, head_dim, value_dim: dv };
        let mut out = cpu::output(b * nq * heads * dv);
        cpu::attention::attention(
            shape,
            at(&views[0], q.col, nq, qw, head_dim),
            at(&views[1], k.col, nk, kw, head_dim),
            at(&views[2], 0, nk, dv, 0),
            None,
            scale,
            &mut out,
        );
        // SAFETY: attention writes every output.
        return cpu::tensor(unsafe { cpu::written(out) }, [b, nq, heads * dv]);
    }
    let split = |o: Operand, n: usize| o.tensor.narrow(2, o.col, width).reshape([b, n, heads, head_dim]).swap_dims(1, 2);
    let scores = split(q, nq).matmul(split(k, nk).swap_dims(2, 3)).mul_scalar(scale);
    let p = burn::tensor::activation::softmax(scores, 3);
    let v = values.clone().reshape([b, 1, nk, dv]).expand([b, heads, nk, dv]);
    p.matmul(v).swap_dims(1, 2).reshape([b, nq, heads * dv])
}
