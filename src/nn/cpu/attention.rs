//! Multi-head scaled dot-product attention that reads q, k and v where they
//! lie (e.g. side by side in one qkv projection) and writes `[B, Nq, H * hd]`,
//! the layout the output projection takes.
//!
//! Per (batch, head) the keys are packed as GEMM A-panels and the values,
//! transposed, as A-panels too; per tile of `NR` queries the scores are
//! computed transposed, `S^T = K Q^T` (`[Nk][NR]`, keys down, queries across),
//! so that the softmax over keys is a column-wise reduction in whole vectors
//! and `S^T` itself is already the packed B operand of `O^T = V^T P^T`. Keys
//! go by chunks of `KEYS` (16 micro-tile rows, `16 * MR`) with an online softmax (a running max per query;
//! the sums and `O^T` rescale when it grows), so that a chunk's scores never
//! leave L1; the micro-kernel is the GEMM's. Query tiles take each chunk in groups
//! (`tile_group`), so that one read of a chunk's panels serves several tiles; values may be
//! narrower than queries and keys ([`Shape::value_dim`]).

use std::cell::RefCell;
use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::gemm::{AlignedBuf, Kernel, MR, NR, SendPtr, pack_a, tile};
use super::math;

/// Keys per chunk of the online softmax (a multiple of `MR`: whole key panels). A chunk's
/// scores for one query tile (`KEYS x NR`, 28 KiB) stay in L1 from the product that writes
/// them through the max, the exp and the product that reads them; its key and value panels
/// (56 KiB each at head width 64) in L2. A tile's scores over every key at once, as an exact
/// two-pass softmax holds them, are 460 KB for OWLv2's 3601 tokens: they went to L3 and back
/// three times (Zen 3's L2 is 512 KiB).
const KEYS: usize = 16 * MR;

/// Where the heads of one operand lie: element `(b, h, t, d)` is
/// `data[offset + b * batch_stride + t * token_stride + h * head_stride + d]`.
#[derive(Clone, Copy, Debug)]
pub struct Heads<'a> {
    /// Backing storage.
    pub data: &'a [f32],
    /// Index of `(0, 0, 0, 0)`.
    pub offset: usize,
    /// Between batch entries.
    pub batch_stride: usize,
    /// Between tokens.
    pub token_stride: usize,
    /// Between heads.
    pub head_stride: usize,
}

impl<'a> Heads<'a> {
    /// Heads side by side in a `[B, N, width]` tensor, starting at column `col`
    /// (`col = 0, D, 2D` for q, k, v of a fused `[B, N, 3D]` projection).
    pub fn packed(data: &'a [f32], tokens: usize, width: usize, col: usize, head_dim: usize) -> Self {
        Heads { data, offset: col, batch_stride: tokens * width, token_stride: width, head_stride: head_dim }
    }

    #[inline]
    fn at(&self, b: usize, h: usize, t: usize) -> usize {
        self.offset + b * self.batch_stride + t * self.token_stride + h * self.head_stride
    }

    fn check(&self, name: &str, batch: usize, heads: usize, tokens: usize, hd: usize) {
        if batch * heads * tokens * hd > 0 {
            let last = self.at(batch - 1, heads - 1, tokens - 1) + hd;
            assert!(last <= self.data.len(), "attention: {name} needs {last} values, has {}", self.data.len());
        }
    }
}

/// A boolean mask, `true` where query `i` may not see key `j`: element
/// `(b, h, i, j)` at `b * batch_stride + h * head_stride + i * query_stride + j`
/// (a stride of 0 broadcasts).
#[derive(Clone, Copy, Debug)]
pub struct Mask<'a> {
    /// The flags.
    pub hidden: &'a [bool],
    /// Between batch entries.
    pub batch_stride: usize,
    /// Between heads (0: one mask for all heads).
    pub head_stride: usize,
    /// Between queries.
    pub query_stride: usize,
}

/// One attention call's shape.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    /// Batch entries (e.g. windows).
    pub batch: usize,
    /// Heads.
    pub heads: usize,
    /// Queries per batch entry.
    pub nq: usize,
    /// Keys (and values) per batch entry.
    pub nk: usize,
    /// Width of a query and key head (the scores' reduction).
    pub head_dim: usize,
    /// Width of a value head, and so of an output head (`head_dim` but where the values
    /// are narrower than the keys, as when a value projection is folded past the softmax).
    pub value_dim: usize,
}

impl Shape {
    /// Values as wide as queries and keys.
    pub fn new(batch: usize, heads: usize, nq: usize, nk: usize, head_dim: usize) -> Self {
        Shape { batch, heads, nq, nk, head_dim, value_dim: head_dim }
    }
}

/// `out[b, i, h * vd + d] = softmax_j(scale * q_i . k_j, masked) v_j[d]`;
/// `out` is `[batch, nq, heads * value_dim]`. A query that sees no key gets
/// zeros (as PyTorch's SDPA gives for a fully masked row). Every element of
/// `out` is written.
pub fn attention(s: Shape, q: Heads, k: Heads, v: Heads, mask: Option<Mask>, scale: f32, out: &mut [MaybeUninit<f32>]) {
    attention_with(Kernel::best(), s, q, k, v, mask, scale, out)
}

/// [`attention`] with a given micro-kernel (tests compare them).
#[allow(clippy::too_many_arguments)]
pub fn attention_with(kernel: Kernel, s: Shape, q: Heads, k: Heads, v: Heads, mask: Option<Mask>, scale: f32, out: &mut [MaybeUninit<f32>]) {
    attention_as(kernel, Schedule::best(s), s, q, k, v, mask, scale, out)
}

/// How the work is laid out; every schedule computes the same bits (a test checks it).
#[derive(Clone, Copy, Debug)]
struct Schedule {
    /// Query tiles that go through the keys together ([`tile_group`]).
    group: usize,
    /// Whether the work is worth the thread pool (else it runs on the calling thread).
    parallel: bool,
    /// Whether each head's keys and values are packed once by every thread, its query tiles
    /// then split between them (few heads), rather than one task per head packing its own.
    shared: bool,
}

impl Schedule {
    fn best(s: Shape) -> Self {
        let threads = rayon::current_num_threads();
        let flops = (s.nq * s.nk * (s.head_dim + s.value_dim) * s.batch * s.heads) as u64 * 2;
        let parallel = threads > 1 && flops >= 1 << 20;
        Schedule { group: tile_group(s.head_dim, s.value_dim), parallel, shared: parallel && s.batch * s.heads < 2 * threads }
    }
}

#[allow(clippy::too_many_arguments)]
fn attention_as(kernel: Kernel, schedule: Schedule, s: Shape, q: Heads, k: Heads, v: Heads, mask: Option<Mask>, scale: f32, out: &mut [MaybeUninit<f32>]) {
    let Shape { batch, heads, nq, nk, head_dim: hd, value_dim: vd } = s;
    let width = heads * vd;
    assert_eq!(out.len(), batch * nq * width, "attention: out has {} values for [{batch}, {nq}, {width}]", out.len());
    q.check("q", batch, heads, nq, hd);
    k.check("k", batch, heads, nk, hd);
    v.check("v", batch, heads, nk, vd);
    if let Some(m) = mask
        && batch * heads * nq * nk > 0
    {
        let last = (batch - 1) * m.batch_stride + (heads - 1) * m.head_stride + (nq - 1) * m.query_stride + nk;
        assert!(last <= m.hidden.len(), "attention: mask needs {last} flags, has {}", m.hidden.len());
    }
    if out.is_empty() {
        return;
    }
    if nk == 0 {
        out.fill(MaybeUninit::new(0.0));
        return;
    }
    let tiles = nq.div_ceil(NR);
    let units = batch * heads;
    let threads = rayon::current_num_threads();
    let op = SendPtr(out.as_mut_ptr().cast());
    let (kp, vp) = (nk.div_ceil(MR), vd.div_ceil(MR));
    let (k_len, v_len) = (kp * hd * MR, vp * nk * MR);
    let group = schedule.group;
    if !schedule.shared {
        // Enough heads for every thread: one task per head, packing its keys and values into
        // the thread's own buffers (which stay in its L2 for small windows).
        let work = |u: usize| {
            SCRATCH.with(|sc| {
                let sc = &mut *sc.borrow_mut();
                let (b, h) = (u / heads, u % heads);
                sc.k_panels.resize(k_len);
                sc.v_panels.resize(v_len);
                pack_keys(&k, b, h, nk, hd, 0, sc.k_panels.as_mut_slice());
                pack_values(&v, b, h, nk, vd, sc.v_panels.as_mut_slice());
                let panels = Panels { keys: sc.k_panels.as_slice(), values: sc.v_panels.as_slice() };
                head(kernel, s, b, h, 0..tiles, group, &q, panels, mask.as_ref(), scale, op, &mut sc.tiles);
            })
        };
        if schedule.parallel && units > 1 {
            (0..units).into_par_iter().for_each(work);
        } else {
            (0..units).for_each(work);
        }
        return;
    }
    // Few heads (one memory attention, tests, small batches): each head's keys and values
    // packed once, by every thread, then its query tiles cut into chunks, one task each
    // (packing them per chunk read and wrote the keys and values once per chunk: 29 MB
    // each for SAM2's memory bank).
    let mut packed = AlignedBuf::zeros(units * (k_len + v_len));
    let (kpan, vpan) = packed.as_mut_slice().split_at_mut(units * k_len);
    let key_task = KEY_PANELS_PER_TASK * hd * MR;
    kpan.par_chunks_mut(k_len).enumerate().for_each(|(u, dst)| {
        dst.par_chunks_mut(key_task).enumerate().for_each(|(i, d)| pack_keys(&k, u / heads, u % heads, nk, hd, i * KEY_PANELS_PER_TASK, d))
    });
    vpan.par_chunks_mut(nk * MR).enumerate().for_each(|(i, dst)| {
        let (u, p) = (i / vp, i % vp);
        pack_value_panel(&v, u / heads, u % heads, nk, vd, p, dst)
    });
    let (kpan, vpan) = (&*kpan, &*vpan);
    let chunks = tiles.min((2 * threads).div_ceil(units));
    let per = tiles.div_ceil(chunks);
    (0..units * chunks).into_par_iter().for_each(|i| {
        let (u, c) = (i / chunks, i % chunks);
        let t0 = c * per;
        if t0 >= tiles {
            return;
        }
        let panels = Panels { keys: &kpan[u * k_len..][..k_len], values: &vpan[u * v_len..][..v_len] };
        let tiles = t0..(t0 + per).min(tiles);
        SCRATCH.with(|sc| head(kernel, s, u / heads, u % heads, tiles, group, &q, panels, mask.as_ref(), scale, op, &mut sc.borrow_mut().tiles));
    });
}

/// Key panels per packing task where one head's keys are packed by every thread.
const KEY_PANELS_PER_TASK: usize = 64;

/// Query tiles that go through the keys together: each chunk of key and value panels is
/// read from L2 by that many tiles in turn (for the memory bank's 28,736 keys at head width
/// 256, 29 MB of key panels stream from memory once per group instead of once per tile).
/// As many as fit, with the chunk's panels, in `L2_BUDGET`; at most `MAX_GROUP`. Each tile's
/// arithmetic is the same whatever the group.
fn tile_group(hd: usize, vd: usize) -> usize {
    let f = std::mem::size_of::<f32>();
    let vp = vd.div_ceil(MR);
    let chunk = KEYS * hd * f + vp * KEYS * MR * f;
    let tile = hd * NR * f + vp * MR * NR * f;
    (L2_BUDGET.saturating_sub(chunk) / tile).clamp(1, MAX_GROUP)
}

/// Bytes of L2 a group's tiles and the current key chunk may take (Zen 3's is 512 KiB).
const L2_BUDGET: usize = 384 << 10;
/// The largest tile group.
const MAX_GROUP: usize = 8;

#[derive(Default)]
struct Scratch {
    k_panels: AlignedBuf,
    v_panels: AlignedBuf,
    tiles: TileScratch,
}

/// A tile group's buffers.
#[derive(Default)]
struct TileScratch {
    q_t: AlignedBuf,
    s_t: AlignedBuf,
    o_t: AlignedBuf,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// One head's packed operands: keys as A panels `[hd][MR]` (S^T = K . Q^T reduces over the
/// head dimension), values transposed as A panels `[nk][MR]` (O^T = V^T . P^T reduces over keys).
#[derive(Clone, Copy)]
struct Panels<'a> {
    keys: &'a [f32],
    values: &'a [f32],
}

/// Key panels `p0..` of head `(b, h)` into `out` (as many as it holds, up to the last key).
fn pack_keys(k: &Heads, b: usize, h: usize, nk: usize, hd: usize, p0: usize, out: &mut [f32]) {
    let r0 = p0 * MR;
    let rows = (out.len() / (hd * MR) * MR).min(nk - r0);
    pack_a(&k.data[k.at(b, h, 0)..], k.token_stride, r0, rows, 0, hd, out);
}

/// Every value panel of head `(b, h)`, `[vp][nk][MR]`.
fn pack_values(v: &Heads, b: usize, h: usize, nk: usize, vd: usize, out: &mut [f32]) {
    for (p, dst) in out.chunks_exact_mut(nk * MR).enumerate() {
        pack_value_panel(v, b, h, nk, vd, p, dst);
    }
}

/// Value panel `p` (value dimensions `p MR..`) of head `(b, h)`: `[nk][MR]`, zero-padded past `vd`.
fn pack_value_panel(v: &Heads, b: usize, h: usize, nk: usize, vd: usize, p: usize, out: &mut [f32]) {
    let d0 = p * MR;
    let w = MR.min(vd - d0);
    for (key, dst) in out[..nk * MR].chunks_exact_mut(MR).enumerate() {
        let src = &v.data[v.at(b, h, key) + d0..][..w];
        let dst: &mut [f32; MR] = dst.try_into().unwrap();
        match src.try_into() {
            // A fixed-size copy (inline moves; one of a run-time length calls memmove,
            // 12 % of the time of SAM2's 64-token windows).
            Ok(whole) => *dst = whole,
            // The last, partial panel element by element (also no memmove), zero-padded.
            Err(_) => {
                for (i, d) in dst.iter_mut().enumerate() {
                    *d = src.get(i).copied().unwrap_or(0.0);
                }
            }
        }
    }
}

/// Query tiles `tiles` of head `h` of batch entry `b`, `group` at a time.
#[allow(clippy::too_many_arguments)]
fn head(
    kernel: Kernel,
    s: Shape,
    b: usize,
    h: usize,
    tiles: std::ops::Range<usize>,
    group: usize,
    q: &Heads,
    panels: Panels,
    mask: Option<&Mask>,
    scale: f32,
    out: SendPtr,
    sc: &mut TileScratch,
) {
    let Shape { nq, nk, head_dim: hd, value_dim: vd, heads, .. } = s;
    let width = heads * vd;
    let vp = vd.div_ceil(MR);
    let nk_pad = nk.div_ceil(MR) * MR;
    let (kpan, vpan) = (panels.keys, panels.values);
    assert!((1..=MAX_GROUP).contains(&group), "attention: a group of {group} tiles");
    let (qt_len, ot_len) = (hd * NR, vp * MR * NR);
    sc.q_t.resize(group * qt_len);
    sc.s_t.resize(KEYS.min(nk_pad) * NR);
    sc.o_t.resize(group * ot_len);
    for g0 in tiles.clone().step_by(group) {
        let g1 = (g0 + group).min(tiles.end);
        for t in g0..g1 {
            let q0 = t * NR;
            // Q^T tile [hd][NR], scaled, zero columns past the last query.
            pack_qt(&q.data[q.at(b, h, q0)..], q.token_stride, NR.min(nq - q0), hd, scale, &mut sc.q_t.as_mut_slice()[(t - g0) * qt_len..][..qt_len]);
        }
        // The online softmax, chunk by chunk of keys: `max` is each query's largest score
        // so far (-inf while every key it saw was hidden), `sums` its sum of exp(score - max),
        // O^T its sum of exp(score - max) v; a larger max rescales both.
        let mut max = [[f32::NEG_INFINITY; NR]; MAX_GROUP];
        let mut sums = [[0.0f32; NR]; MAX_GROUP];
        for k0 in (0..nk).step_by(KEYS) {
            let kc = KEYS.min(nk - k0);
            for t in g0..g1 {
                let (q0, i) = (t * NR, t - g0);
                let nt = NR.min(nq - q0);
                let qt = &sc.q_t.as_slice()[i * qt_len..][..qt_len];
                let ot = &mut sc.o_t.as_mut_slice()[i * ot_len..][..ot_len];
                let st = &mut sc.s_t.as_mut_slice()[..kc * NR];
                let (max, sums) = (&mut max[i], &mut sums[i]);
                for (r, p) in (k0 / MR..(k0 + kc).div_ceil(MR)).enumerate() {
                    let rows = MR.min(k0 + kc - p * MR);
                    // SAFETY: panel p holds hd * MR floats, the Q^T tile hd * NR; rows r*MR.. of the chunk's S^T
                    // (`rows` of them, the chunk's last key at most) are in the buffer.
                    unsafe { tile(kernel, hd, kpan[p * hd * MR..].as_ptr(), qt.as_ptr(), st[r * MR * NR..].as_mut_ptr(), NR, rows, NR, false) };
                }
                if let Some(m) = mask {
                    for j in 0..nt {
                        let base = b * m.batch_stride + h * m.head_stride + (q0 + j) * m.query_stride + k0;
                        for (key, &hidden) in m.hidden[base..][..kc].iter().enumerate() {
                            if hidden {
                                st[key * NR + j] = f32::NEG_INFINITY;
                            }
                        }
                    }
                }
                let before = *max;
                column_max(st, max);
                // A query that has seen no visible key subtracts 0: its exps are exactly 0.
                let shift = max.map(|m| if m == f32::NEG_INFINITY { 0.0 } else { m });
                // Each chunk's sums apart, then added to the rescaled total (as PyTorch's flash
                // attention does): blocked summation, and measurably nearer PyTorch than adding
                // every exp into the running total (full-size OWLv2 logits 2.0e-6 vs 2.3e-6).
                let mut chunk_sums = [0.0f32; NR];
                exp_columns(st, &shift, &mut chunk_sums);
                let first = k0 == 0;
                if first {
                    *sums = chunk_sums;
                } else {
                    // exp(-inf - max) = 0: the keys before were all hidden (their O^T and sum are 0).
                    let alpha: [f32; NR] = std::array::from_fn(|j| if before[j] == max[j] { 1.0 } else { math::exp(before[j] - shift[j]) });
                    for j in 0..NR {
                        sums[j] = sums[j].mul_add(alpha[j], chunk_sums[j]);
                    }
                    if alpha.iter().any(|&a| a != 1.0) {
                        for row in ot[..vd * NR].chunks_exact_mut(NR) {
                            for (o, a) in row.iter_mut().zip(&alpha) {
                                *o *= a;
                            }
                        }
                    }
                }
                for p in 0..vp {
                    // SAFETY: panel p has nk * MR floats (kc from k0), the chunk's S^T kc * NR; O^T has vp * MR rows,
                    // of which this panel's min(MR, vd - p MR) hold value dimensions.
                    unsafe {
                        tile(kernel, kc, vpan[(p * nk + k0) * MR..].as_ptr(), st.as_ptr(), ot[p * MR * NR..].as_mut_ptr(), NR, MR.min(vd - p * MR), NR, !first)
                    };
                }
            }
        }
        for t in g0..g1 {
            let (q0, i) = (t * NR, t - g0);
            let inv = sums[i].map(|s| if s > 0.0 { 1.0 / s } else { 0.0 });
            let ot = &sc.o_t.as_slice()[i * ot_len..][..ot_len];
            // SAFETY: rows (b, q0..q0 + nt) of out, columns h*vd..(h+1)*vd: inside out, and only this task writes them.
            unsafe { unpack_ot(ot, vd, NR.min(nq - q0), &inv, out.0.add((b * nq + q0) * width + h * vd), width) };
        }
    }
}

/// The Q^T tile `[hd][NR]`: `nt <= NR` query rows of `hd` values (row stride
/// `ld`) times `scale`, transposed; columns past `nt` zero.
fn pack_qt(q: &[f32], ld: usize, nt: usize, hd: usize, scale: f32, qt: &mut [f32]) {
    assert!(qt.len() >= hd * NR && (nt == 0 || q.len() >= (nt - 1) * ld + hd), "pack_qt: buffers too small");
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx512() {
        for half in 0..NR / 16 {
            let rows = nt.saturating_sub(16 * half).min(16);
            // SAFETY: the CPU has AVX-512F; `rows` query rows of hd values exist from row 16*half
            // (checked above; no read when rows == 0); qt holds hd rows of NR.
            unsafe {
                super::gemm::avx512::transpose_rows(q.as_ptr().add(16 * half * ld), ld, rows, hd, qt.as_mut_ptr().add(16 * half), NR, 16, scale)
            };
        }
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx2() {
        for g in 0..NR / 8 {
            let rows = nt.saturating_sub(8 * g).min(8);
            // SAFETY: the CPU has AVX2; `rows` query rows of hd values exist from row 8 g (checked
            // above; none read when rows == 0, the pointer only formed); qt holds hd rows of NR.
            unsafe {
                super::gemm::avx2::transpose_rows(q.as_ptr().wrapping_add(8 * g * ld), ld, rows, hd, qt.as_mut_ptr().add(8 * g), NR, 8, scale, None)
            };
        }
        return;
    }
    for j in 0..NR {
        for d in 0..hd {
            qt[d * NR + j] = if j < nt { q[j * ld + d] * scale } else { 0.0 };
        }
    }
}

/// Writes the O^T tile (`[>= hd][NR]`) to `nt` output rows at `out` (row stride `ld`):
/// `out[j][d] = ot[d][j] * inv[j]`.
///
/// # Safety
/// `out + j * ld` has `hd` writable floats for every `j < nt`.
unsafe fn unpack_ot(ot: &[f32], hd: usize, nt: usize, inv: &[f32; NR], out: *mut f32, ld: usize) {
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx512() {
        // SAFETY: the CPU has AVX-512F; forwarded.
        unsafe { avx512::unpack_ot(ot, hd, nt, inv, out, ld) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx2() {
        // O^T's rows d0..d0 + 8 transposed: column j (output row j, times inv[j]) to out + j ld + d0.
        for d0 in (0..hd).step_by(8) {
            // SAFETY: the CPU has AVX2; ot holds >= hd rows of NR (nt <= NR columns read); out + j ld + d0
            // has min(8, hd - d0) writable floats for every j < nt (forwarded).
            unsafe {
                super::gemm::avx2::transpose_rows(ot.as_ptr().add(d0 * NR), NR, 8.min(hd - d0), nt, out.add(d0), ld, 8.min(hd - d0), 1.0, Some(&inv[..]))
            };
        }
        return;
    }
    for j in 0..nt {
        for d in 0..hd {
            // SAFETY: forwarded.
            unsafe { *out.add(j * ld + d) = ot[d * NR + j] * inv[j] };
        }
    }
}

/// `max[j] = max(max[j], st[r][j])` over the rows of `NR` of a chunk of scores.
fn column_max(st: &[f32], max: &mut [f32; NR]) {
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx512() {
        // SAFETY: the CPU has AVX-512F.
        unsafe { avx512::column_max(st, max) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx2() {
        // SAFETY: the CPU has AVX2.
        unsafe { avx2::column_max(st, max) };
        return;
    }
    for row in st.chunks_exact(NR) {
        for (m, &x) in max.iter_mut().zip(row) {
            *m = m.max(x);
        }
    }
}

/// `st[r][j] = exp(st[r][j] - shift[j])` in place over the rows of `NR` (every score is at
/// most its column's shift, or -inf), with the column sums added to `sums`.
fn exp_columns(st: &mut [f32], shift: &[f32; NR], sums: &mut [f32; NR]) {
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx512() {
        // SAFETY: the CPU has AVX-512F.
        unsafe { avx512::exp_columns(st, shift, sums) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx2() {
        // SAFETY: the CPU has AVX2 and FMA.
        unsafe { avx2::exp_columns(st, shift, sums) };
        return;
    }
    for row in st.chunks_exact_mut(NR) {
        for ((x, m), s) in row.iter_mut().zip(shift).zip(sums.iter_mut()) {
            *x = math::exp(*x - m);
            *s += *x;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::super::gemm::avx512::transpose16;
    use super::super::math::avx512 as vm;
    use super::NR;

    /// [`super::unpack_ot`] in 16 x 16 register transposes.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; as [`super::unpack_ot`], and `ot` holds `hd.next_multiple_of(16)` rows
    /// of NR (it holds `vp * MR >= hd` rows; the rows between are read but not stored).
    #[target_feature(enable = "avx512f")]
    pub unsafe fn unpack_ot(ot: &[f32], hd: usize, nt: usize, inv: &[f32; NR], out: *mut f32, ld: usize) {
        let rows_avail = ot.len() / NR;
        for j0 in (0..nt).step_by(16) {
            for d0 in (0..hd).step_by(16) {
                let dw = 16.min(hd - d0);
                let mut r = [_mm512_setzero_ps(); 16];
                for (i, row) in r.iter_mut().enumerate().take(dw.min(rows_avail - d0)) {
                    // SAFETY: row d0 + i < rows_avail of ot, columns j0..j0 + 16 <= NR.
                    *row = unsafe { _mm512_loadu_ps(ot.as_ptr().add((d0 + i) * NR + j0)) };
                }
                let c = transpose16(r);
                let m = vm::tail_mask(dw % 16) | if dw == 16 { 0xFFFF } else { 0 };
                for (j, col) in c.iter().enumerate().take(16.min(nt - j0)) {
                    let v = _mm512_mul_ps(*col, _mm512_set1_ps(inv[j0 + j]));
                    // SAFETY: output row j0 + j < nt, columns d0..d0 + dw <= hd.
                    unsafe { _mm512_mask_storeu_ps(out.add((j0 + j) * ld + d0), m, v) };
                }
            }
        }
    }

    /// [`super::column_max`] on 16 lanes: the 32 columns as 2 vectors.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn column_max(st: &[f32], max: &mut [f32; NR]) {
        const { assert!(NR == 32) };
        let rows = st.len() / NR;
        let p = st.as_ptr();
        // SAFETY: rows * NR floats from p; max holds NR.
        unsafe {
            let mut m0 = _mm512_loadu_ps(max.as_ptr());
            let mut m1 = _mm512_loadu_ps(max.as_ptr().add(16));
            for r in 0..rows {
                m0 = _mm512_max_ps(m0, _mm512_loadu_ps(p.add(r * NR)));
                m1 = _mm512_max_ps(m1, _mm512_loadu_ps(p.add(r * NR + 16)));
            }
            _mm512_storeu_ps(max.as_mut_ptr(), m0);
            _mm512_storeu_ps(max.as_mut_ptr().add(16), m1);
        }
    }

    /// [`super::exp_columns`] on 16 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn exp_columns(st: &mut [f32], shift: &[f32; NR], sums: &mut [f32; NR]) {
        const { assert!(NR == 32) };
        let rows = st.len() / NR;
        let p = st.as_mut_ptr();
        // SAFETY: rows * NR floats from p; shift and sums hold NR.
        unsafe {
            let m0 = _mm512_loadu_ps(shift.as_ptr());
            let m1 = _mm512_loadu_ps(shift.as_ptr().add(16));
            let mut s0 = _mm512_loadu_ps(sums.as_ptr());
            let mut s1 = _mm512_loadu_ps(sums.as_ptr().add(16));
            for r in 0..rows {
                let e0 = vm::exp(_mm512_sub_ps(_mm512_loadu_ps(p.add(r * NR)), m0));
                let e1 = vm::exp(_mm512_sub_ps(_mm512_loadu_ps(p.add(r * NR + 16)), m1));
                _mm512_storeu_ps(p.add(r * NR), e0);
                _mm512_storeu_ps(p.add(r * NR + 16), e1);
                s0 = _mm512_add_ps(s0, e0);
                s1 = _mm512_add_ps(s1, e1);
            }
            _mm512_storeu_ps(sums.as_mut_ptr(), s0);
            _mm512_storeu_ps(sums.as_mut_ptr().add(16), s1);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::super::math::avx2 as vm;
    use super::NR;

    /// [`super::column_max`] on 8 lanes: the 32 columns as 4 vectors.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn column_max(st: &[f32], max: &mut [f32; NR]) {
        const { assert!(NR == 32) };
        let rows = st.len() / NR;
        let p = st.as_ptr();
        // SAFETY: rows * NR floats from p; max holds NR.
        unsafe {
            let mut m = [_mm256_setzero_ps(); 4];
            for (v, mv) in m.iter_mut().enumerate() {
                *mv = _mm256_loadu_ps(max.as_ptr().add(8 * v));
            }
            for r in 0..rows {
                for (v, mv) in m.iter_mut().enumerate() {
                    *mv = _mm256_max_ps(*mv, _mm256_loadu_ps(p.add(r * NR + 8 * v)));
                }
            }
            for (v, mv) in m.iter().enumerate() {
                _mm256_storeu_ps(max.as_mut_ptr().add(8 * v), *mv);
            }
        }
    }

    /// [`super::exp_columns`] on 8 lanes, with the exp of non-positive arguments.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn exp_columns(st: &mut [f32], shift: &[f32; NR], sums: &mut [f32; NR]) {
        const { assert!(NR == 32) };
        let rows = st.len() / NR;
        let p = st.as_mut_ptr();
        // SAFETY: rows * NR floats from p; shift and sums hold NR.
        unsafe {
            let (mut m, mut s) = ([_mm256_setzero_ps(); 4], [_mm256_setzero_ps(); 4]);
            for v in 0..4 {
                m[v] = _mm256_loadu_ps(shift.as_ptr().add(8 * v));
                s[v] = _mm256_loadu_ps(sums.as_ptr().add(8 * v));
            }
            // Two rows (8 vectors) per step, their exps in lock step.
            let mut x = [_mm256_setzero_ps(); 8];
            let mut r = 0;
            while r < rows {
                let q = p.add(r * NR);
                let n = if r + 2 <= rows { 8 } else { 4 };
                for i in 0..n {
                    x[i] = _mm256_sub_ps(_mm256_loadu_ps(q.add(8 * i)), m[i % 4]);
                }
                let e = vm::exp_nonpos_n(x);
                for i in 0..n {
                    _mm256_storeu_ps(q.add(8 * i), e[i]);
                    s[i % 4] = _mm256_add_ps(s[i % 4], e[i]);
                }
                r += n / 4;
            }
            for (v, sv) in s.iter().enumerate() {
                _mm256_storeu_ps(sums.as_mut_ptr().add(8 * v), *sv);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use super::super::gemm::tests::rand;

    /// f64 softmax attention on separate [B, H, N, hd] tensors (values [B, H, N, vd]).
    fn reference(s: Shape, q: &[f32], k: &[f32], v: &[f32], mask: Option<&dyn Fn(usize, usize, usize, usize) -> bool>, scale: f32) -> Vec<f32> {
        let Shape { batch, heads, nq, nk, head_dim: hd, value_dim: vd } = s;
        let mut out = vec![0.0f32; batch * nq * heads * vd];
        for b in 0..batch {
            for h in 0..heads {
                for i in 0..nq {
                    let qi = &q[((b * heads + h) * nq + i) * hd..][..hd];
                    let scores: Vec<Option<f64>> = (0..nk)
                        .map(|j| {
                            if mask.is_some_and(|m| m(b, h, i, j)) {
                                return None;
                            }
                            let kj = &k[((b * heads + h) * nk + j) * hd..][..hd];
                            Some(qi.iter().zip(kj).map(|(&a, &c)| a as f64 * c as f64).sum::<f64>() * scale as f64)
                        })
                        .collect();
                    let max = scores.iter().flatten().cloned().fold(f64::NEG_INFINITY, f64::max);
                    if max == f64::NEG_INFINITY {
                        continue;
                    }
                    let e: Vec<f64> = scores.iter().map(|s| s.map_or(0.0, |s| (s - max).exp())).collect();
                    let sum: f64 = e.iter().sum();
                    for d in 0..vd {
                        let o: f64 = (0..nk).map(|j| e[j] * v[((b * heads + h) * nk + j) * vd + d] as f64).sum();
                        out[(b * nq + i) * heads * vd + h * vd + d] = (o / sum) as f32;
                    }
                }
            }
        }
        out
    }

    /// One head-independent mask `[batch, nq, nk]` from `hidden(b, 0, i, j)`.
    fn flags(batch: usize, nq: usize, nk: usize, hidden: &dyn Fn(usize, usize, usize, usize) -> bool) -> Vec<bool> {
        (0..batch * nq * nk).map(|x| hidden(x / (nq * nk), 0, x / nk % nq, x % nk)).collect()
    }

    fn bhnd(t: &[f32], s: Shape, n: usize) -> Heads<'_> {
        bhnd_width(t, s.heads, n, s.head_dim)
    }

    fn bhnd_width(t: &[f32], heads: usize, n: usize, width: usize) -> Heads<'_> {
        Heads { data: t, offset: 0, batch_stride: heads * n * width, token_stride: width, head_stride: n * width }
    }

    fn init(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
        // SAFETY: the tests fill the buffers with NaN before the kernel writes them.
        v.into_iter().map(|x| unsafe { x.assume_init() }).collect()
    }

    fn kernels() -> Vec<Kernel> {
        let k = Kernel::available();
        eprintln!("kernels on this CPU: {k:?}");
        k
    }

    fn close(got: &[f32], want: &[f32], what: &str) {
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() <= 2e-5 * w.abs().max(1.0), "{what}: out[{i}] = {g}, want {w}");
        }
    }

    #[test]
    fn odd_shapes_match_a_reference() {
        for kernel in kernels() {
            for &(batch, heads, nq, nk, hd) in &[(1, 1, 1, 1, 1), (1, 1, 33, 17, 5), (2, 3, 31, 300, 16), (1, 2, 65, 64, 72), (3, 1, 7, 15, 64), (1, 1, 40, 600, 33)] {
                let s = Shape::new(batch, heads, nq, nk, hd);
                let q = rand(batch * heads * nq * hd, 1);
                let k = rand(batch * heads * nk * hd, 2).iter().map(|x| x * 3.0).collect::<Vec<_>>();
                let v = rand(batch * heads * nk * hd, 3);
                let scale = 1.0 / (hd as f32).sqrt();
                let mut out = vec![MaybeUninit::new(f32::NAN); batch * nq * heads * hd];
                attention_with(kernel, s, bhnd(&q, s, nq), bhnd(&k, s, nk), bhnd(&v, s, nk), None, scale, &mut out);
                let out = init(out);
                close(&out, &reference(s, &q, &k, &v, None, scale), &format!("{kernel:?} {s:?}"));
            }
        }
    }

    /// Values narrower (and wider) than the keys, over several key chunks, and values that
    /// every head shares (a head stride of 0), as a value projection folded past the softmax
    /// reads them.
    #[test]
    fn values_of_another_width_and_shared_by_heads() {
        for kernel in kernels() {
            for &(batch, heads, nq, nk, hd, vd) in &[(1, 1, 37, 2 * KEYS + 5, 256, 64), (2, 2, 33, 300, 128, 70), (1, 3, 5, 40, 16, 33)] {
                let s = Shape { batch, heads, nq, nk, head_dim: hd, value_dim: vd };
                let q = rand(batch * heads * nq * hd, 21);
                let k = rand(batch * heads * nk * hd, 22);
                let shared = rand(batch * nk * vd, 23);
                // The reference's per-head copy of the shared values.
                let v: Vec<f32> = (0..batch * heads * nk * vd).map(|i| shared[(i / (heads * nk * vd)) * nk * vd + i % (nk * vd)]).collect();
                let scale = 1.0 / (hd as f32).sqrt();
                let want = reference(s, &q, &k, &v, None, scale);
                let values = [bhnd_width(&v, heads, nk, vd), Heads { data: &shared, offset: 0, batch_stride: nk * vd, token_stride: vd, head_stride: 0 }];
                for values in values {
                    let mut out = vec![MaybeUninit::new(f32::NAN); batch * nq * heads * vd];
                    attention_with(kernel, s, bhnd(&q, s, nq), bhnd(&k, s, nk), values, None, scale, &mut out);
                    close(&init(out), &want, &format!("{kernel:?} {s:?} value head stride {}", values.head_stride));
                }
            }
        }
    }

    /// Tile groups and shared packing only reorder work: every schedule gives the bits of
    /// one tile at a time with per-head packing (the order before either existed).
    #[test]
    fn every_schedule_gives_the_same_bits() {
        let kernel = Kernel::best();
        for &(batch, heads, nq, nk, hd, vd) in &[(1, 1, 200, 3 * KEYS + 29, 64, 64), (2, 2, 97, KEYS + 3, 256, 64), (3, 1, 65, 40, 72, 72)] {
            let s = Shape { batch, heads, nq, nk, head_dim: hd, value_dim: vd };
            let q = rand(batch * heads * nq * hd, 31);
            let k: Vec<f32> = rand(batch * heads * nk * hd, 32).iter().map(|x| x * 4.0).collect();
            let v = rand(batch * heads * nk * vd, 33);
            let hidden = |_b: usize, _h: usize, i: usize, j: usize| (i + 2 * j).is_multiple_of(7) || (i % 5 == 1 && j < KEYS + 3);
            let flags = flags(batch, nq, nk, &hidden);
            let mask = Mask { hidden: &flags, batch_stride: nq * nk, head_stride: 0, query_stride: nk };
            let run = |schedule: Schedule, mask: Option<Mask>| {
                let mut out = vec![MaybeUninit::new(f32::NAN); batch * nq * heads * vd];
                attention_as(kernel, schedule, s, bhnd(&q, s, nq), bhnd(&k, s, nk), bhnd_width(&v, heads, nk, vd), mask, 0.125, &mut out);
                init(out).iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            };
            for mask in [None, Some(mask)] {
                let want = run(Schedule { group: 1, parallel: false, shared: false }, mask);
                for group in [2, 3, MAX_GROUP] {
                    for shared in [false, true] {
                        assert!(run(Schedule { group, parallel: true, shared }, mask) == want, "{s:?}: group {group}, shared {shared}, mask {}", mask.is_some());
                    }
                }
                assert!(run(Schedule { group: 1, parallel: true, shared: true }, mask) == want, "{s:?}: shared packing");
            }
        }
    }

    /// Keys over several chunks of the online softmax: scores that grow from chunk to chunk
    /// (every chunk rescales), queries whose first chunks are wholly hidden (their running
    /// max starts at -inf), queries that see only the first chunk, one that sees nothing.
    #[test]
    fn keys_over_several_chunks_with_masks() {
        let (batch, heads, nq, nk, hd) = (2, 3, 45, 3 * KEYS + 29, 64);
        let s = Shape::new(batch, heads, nq, nk, hd);
        let q = rand(batch * heads * nq * hd, 11);
        // Key j's scale grows with j: the largest scores sit in the last chunks.
        let k: Vec<f32> = rand(batch * heads * nk * hd, 12).iter().enumerate().map(|(i, x)| x * (1.0 + 6.0 * ((i / hd) % nk) as f32 / nk as f32)).collect();
        let v = rand(batch * heads * nk * hd, 13);
        let hidden = |b: usize, _h: usize, i: usize, j: usize| match i % 4 {
            0 => j < KEYS + 7 + b,    // the first chunk (and a bit) hidden
            1 => j >= KEYS - 3,       // only the first chunk visible
            2 => i == 6 || j % 5 == b, // a fully hidden row; scattered keys
            _ => false,
        };
        let flags = flags(batch, nq, nk, &hidden);
        let mask = Mask { hidden: &flags, batch_stride: nq * nk, head_stride: 0, query_stride: nk };
        let scale = 1.0 / (hd as f32).sqrt();
        let want = reference(s, &q, &k, &v, Some(&hidden), scale);
        for kernel in kernels() {
            let mut out = vec![MaybeUninit::new(f32::NAN); batch * nq * heads * hd];
            attention_with(kernel, s, bhnd(&q, s, nq), bhnd(&k, s, nk), bhnd(&v, s, nk), Some(mask), scale, &mut out);
            let out = init(out);
            close(&out, &want, &format!("{kernel:?} chunks"));
            assert!(out[6 * heads * hd..7 * heads * hd].iter().all(|&x| x == 0.0), "the hidden row is zeros");
        }
    }

    #[test]
    fn fused_qkv_layout_and_masks() {
        // q, k, v side by side in [B, N, 3D], a causal mask plus hidden padding keys, one row fully hidden.
        let (batch, heads, n, hd) = (2, 4, 37, 16);
        let s = Shape::new(batch, heads, n, n, hd);
        let d = heads * hd;
        let qkv = rand(batch * n * 3 * d, 7);
        let split = |c: usize| {
            let mut t = vec![0.0; batch * heads * n * hd];
            for b in 0..batch {
                for i in 0..n {
                    for h in 0..heads {
                        for e in 0..hd {
                            t[((b * heads + h) * n + i) * hd + e] = qkv[(b * n + i) * 3 * d + c * d + h * hd + e];
                        }
                    }
                }
            }
            t
        };
        let (q, k, v) = (split(0), split(1), split(2));
        let hidden = |b: usize, _h: usize, i: usize, j: usize| j > i || (b == 1 && j >= 30) || (b == 0 && i == 5);
        let flags = flags(batch, n, n, &hidden);
        let mask = Mask { hidden: &flags, batch_stride: n * n, head_stride: 0, query_stride: n };
        let scale = 0.25;
        let want = reference(s, &q, &k, &v, Some(&hidden), scale);
        for kernel in kernels() {
            let mut out = vec![MaybeUninit::new(f32::NAN); batch * n * d];
            let h = |c| Heads::packed(&qkv, n, 3 * d, c * d, hd);
            attention_with(kernel, s, h(0), h(1), h(2), Some(mask), scale, &mut out);
            let out = init(out);
            close(&out, &want, &format!("{kernel:?} masked"));
            // The fully hidden query row is zeros.
            assert!(out[5 * d..6 * d].iter().all(|&x| x == 0.0));
        }
    }
}
