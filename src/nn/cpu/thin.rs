//! Products with a thin batch, for training's host step (`crate::train::step`): a linear
//! layer's forward `y = x W + b` and its whole backward (`dX`, `dW` and the update of `W`)
//! in one pass over the weight, for `x` of a few dozen rows against weights of millions of
//! elements, the weight held in the [`Tiled`] layout.
//!
//! Why a layout of their own: with 32 rows each weight element meets only 32 products, so
//! what costs is bringing the weight (and, in the backward, Adam's two moments) from memory,
//! not multiplying it. Row-major, the 16 columns a tile needs are one 64-byte line in each of
//! 64 rows 4 KiB apart: 64 pages, lines the hardware prefetcher does not see coming, each row a
//! separate DRAM page, so a kernel waits on memory between its FMAs. Tiled, every tile is 4 KiB
//! contiguous and a pass over the weight is one sequential stream: on a 2-core Zen 3 the
//! backward of the widest layer (`[32, 8192] x [8192, 1024]`, with Adam) runs in about 60 % of
//! the time it takes row-major with the same arithmetic.
//! - the forward walks each thread's columns block of rows by block: a tile (`KC x 16`) is
//!   used by every row of `x` (6 at a time: 12 accumulators) while the tiles a few steps on
//!   are prefetched;
//! - the backward walks the weight once, a block of rows per task: for each tile it computes
//!   the tile's share of `dX` (6 rows x 16 batch rows of accumulators, from the weight as it
//!   was), then `dW` of 6 rows x 16 columns in registers, and hands those 96 gradients straight
//!   to the update (Adam in place, or a copy): the weight and its moments cross the memory bus
//!   once a step, the gradient never. Its three streams come in through the hardware
//!   prefetcher alone: software prefetches of the next tile made it 1.03-1.09x as long on a
//!   2-core Zen 3 (every layer shape of the released decoder, in-process A/B).
//!
//! Weights and moments are held in [`AlignedBuf`]s ([`Tiled::tile`]): lines never straddled,
//! and huge pages, across whose 4 KiB boundaries the hardware prefetcher keeps streaming.
//!
//! Every task runs with denormals flushed to zero ([`super::isa::denormals_flushed`]): the
//! gradients of saturated SiLU units fall below `f32::MIN_POSITIVE` by the thousand in a
//! batch, and the products and Adam updates whose results underflow take the core's slow
//! path (on a 2-core Zen 3, real training batches: a step 1.2-1.4x as long unflushed).
//!
//! Every routine is AVX2 + FMA; [`available`] says whether it may run (elsewhere the caller
//! keeps the `gemm` crate path, row-major).

use rayon::prelude::*;
use std::arch::x86_64::*;

use super::adam::{AdamLanes, adam_lanes};
use super::buf::AlignedBuf;
use super::isa::denormals_flushed;

/// Whether this CPU runs these kernels (AVX2 + FMA).
pub fn available() -> bool {
    super::isa::avx2()
}

/// Rows of a block: a tile (`KC x 16` floats, 4 KiB) and the block's share of `x` and of the
/// input gradient stay in L1 while the block's tiles go by.
pub const KC: usize = 64;

/// Columns of a tile (two 8-lane vectors).
const TW: usize = 16;

/// Rows of `W` a register tile covers (6 x 2 vectors: 12 accumulators, 3 registers to spare).
const RG: usize = 6;

/// A `[k, n]` weight stored tile by tile: blocks of [`KC`] rows (the last may be shorter), each
/// block's columns in tiles of 16 (the last padded with zeros), each tile's rows contiguous
/// (`[KC][16]`), the tiles of a block one after the other and the blocks one after the other.
///
/// The padding columns stay zero through training: their gradient is zero, and Adam moves a
/// weight with a zero gradient and zero moments by `0 / eps`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tiled {
    /// Rows (the layer's inputs).
    pub k: usize,
    /// Columns (the layer's outputs).
    pub n: usize,
}

impl Tiled {
    /// Tiles per block of rows.
    pub fn tiles(&self) -> usize {
        self.n.div_ceil(TW)
    }

    /// Floats of the tiled weight (padding included).
    pub fn len(&self) -> usize {
        self.k * self.tiles() * TW
    }

    /// Whether the weight has no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Where row `i`, column `j` is stored.
    pub fn offset(&self, i: usize, j: usize) -> usize {
        let kb = i / KC * KC;
        let rb = KC.min(self.k - kb);
        kb * self.tiles() * TW + j / TW * rb * TW + (i - kb) * TW + j % TW
    }

    /// A row-major `[k, n]` weight, tiled, in a buffer aligned to cache lines (so that no
    /// tile row straddles two) and, from 2 MiB, on huge pages where the system grants them:
    /// a pass streams tens of megabytes, and by all signs the 4 KiB page boundaries (a TLB
    /// miss each, and where the hardware prefetcher stops) are what held it back. On a
    /// 2-core Zen 3 the widest layer's backward with Adam runs in 0.68-0.83 of its time from
    /// `Vec`s (in-process A/B).
    ///
    /// # Panics
    /// When `w` is not `k x n`.
    pub fn tile(&self, w: &[f32]) -> AlignedBuf {
        assert_eq!(w.len(), self.k * self.n, "Tiled::tile: {} values for [{}, {}]", w.len(), self.k, self.n);
        let mut out = AlignedBuf::zeros(self.len());
        self.runs(|row_major, tiled, len| out[tiled..tiled + len].copy_from_slice(&w[row_major..row_major + len]));
        out
    }

    /// A tiled weight, row-major `[k, n]` (the padding dropped).
    ///
    /// # Panics
    /// When `t` is not [`Tiled::len`] long.
    pub fn untile(&self, t: &[f32]) -> Vec<f32> {
        assert_eq!(t.len(), self.len(), "Tiled::untile: {} values for [{}, {}] tiled", t.len(), self.k, self.n);
        let mut out = vec![0.0f32; self.k * self.n];
        self.runs(|row_major, tiled, len| out[row_major..row_major + len].copy_from_slice(&t[tiled..tiled + len]));
        out
    }

    /// `f(row-major offset, tiled offset, length)` for every run of one row's columns within
    /// one tile (16 columns, fewer in the last tile): the pieces both layouts hold contiguous.
    fn runs(&self, mut f: impl FnMut(usize, usize, usize)) {
        for i in 0..self.k {
            for j in (0..self.n).step_by(TW) {
                f(i * self.n + j, self.offset(i, j), TW.min(self.n - j));
            }
        }
    }

    /// The blocks of rows: `(first row, rows)`.
    fn blocks(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.k).step_by(KC).map(|kb| (kb, KC.min(self.k - kb)))
    }
}

/// A pointer the tasks of one call share; each writes only its own disjoint part.
#[derive(Clone, Copy)]
struct Shared(*mut f32);
// SAFETY: used only to hand disjoint ranges of one buffer to the tasks of one call.
unsafe impl Send for Shared {}
// SAFETY: as above.
unsafe impl Sync for Shared {}

/// Whether a product is worth splitting across the pool (below this, rayon costs more than it saves).
fn parallel(m: usize, k: usize, n: usize) -> bool {
    m * n * k >= 1 << 20
}

/// `y[m, n] = x[m, k] · w + bias[n]`, `x` and `y` row-major, `w` tiled as `layout`; the
/// columns are split over the rayon pool.
///
/// # Panics
/// When a slice is shorter than its shape, or the CPU lacks AVX2 + FMA ([`available`]).
pub fn forward(x: &[f32], m: usize, w: &[f32], layout: Tiled, bias: &[f32], y: &mut [f32]) {
    let Tiled { k, n } = layout;
    assert!(x.len() >= m * k && w.len() == layout.len() && bias.len() >= n && y.len() >= m * n, "thin::forward: operands do not match [{m}, {k}] x [{k}, {n}]");
    assert!(available(), "thin::forward needs AVX2 + FMA");
    if m == 0 || n == 0 {
        return;
    }
    let tiles = layout.tiles();
    let par = parallel(m, k, n);
    // x transposed once for every task (each column task needs all of it; transposed by each,
    // the forward took 1.01-1.05x as long): xt[i * m + r] = x[r, i], built block by block.
    let mut xt = vec![0.0f32; k * m];
    let transpose = |(b, xt): (usize, &mut [f32])| transpose_block(x, m, k, b * KC, xt);
    if par {
        xt.par_chunks_mut(KC * m).enumerate().for_each(transpose);
    } else {
        xt.chunks_mut(KC * m).enumerate().for_each(transpose);
    }
    let tasks = if par { rayon::current_num_threads().min(tiles) } else { 1 };
    let per = tiles.div_ceil(tasks);
    let yp = Shared(y.as_mut_ptr());
    let xt = &xt;
    (0..tiles.div_ceil(per)).into_par_iter().for_each(|t| {
        let (p0, p1) = (t * per, ((t + 1) * per).min(tiles));
        // SAFETY: AVX2 + FMA checked above; task t writes only columns 16 p0..min(16 p1, n) of
        // y (m x n, checked above) and reads xt, w and bias within their checked lengths.
        denormals_flushed(|| unsafe { forward_tiles(xt, m, w, layout, bias, { yp }.0, p0, p1) })
    });
}

/// Columns `kb..kb + xt.len() / m` of `x` (`[m, k]`, row-major), transposed into `xt`:
/// `xt[i * m + r] = x[r, kb + i]` (a block's rows of the weight meet the batch rows one
/// broadcast at a time).
fn transpose_block(x: &[f32], m: usize, k: usize, kb: usize, xt: &mut [f32]) {
    let rb = xt.len() / m;
    for r in 0..m {
        for (i, v) in x[r * k + kb..r * k + kb + rb].iter().enumerate() {
            xt[i * m + r] = *v;
        }
    }
}

/// Tiles `p0..p1` (columns `16 p0..16 p1`) of [`forward`], from `x` transposed (`xt` `[k][m]`).
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn forward_tiles(xt: &[f32], m: usize, w: &[f32], layout: Tiled, bias: &[f32], y: *mut f32, p0: usize, p1: usize) {
    let Tiled { k, n } = layout;
    let tiles = layout.tiles();
    // The task's columns accumulate here, 16 per tile: [p1 - p0][m][16], in L2 (y itself has
    // rows a power of two of floats apart, which would share L1 sets).
    let width = (p1 - p0) * TW;
    let mut acc = vec![0.0f32; m * width];
    for (t, a) in acc.chunks_exact_mut(m * TW).enumerate() {
        for row in a.chunks_exact_mut(TW) {
            for (c, v) in row.iter_mut().enumerate() {
                let j = (p0 + t) * TW + c;
                *v = if j < n { bias[j] } else { 0.0 };
            }
        }
    }
    let wp = w.as_ptr();
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        for (kb, rb) in layout.blocks() {
            let block = kb * tiles * TW;
            for p in p0..p1 {
                let tile = wp.add(block + p * rb * TW);
                // Two tiles on, in the order this task goes: the rest of the block, then the next one.
                let ahead = if p + 2 < p1 {
                    Some(tile.add(2 * rb * TW))
                } else if kb + rb < k {
                    let (nb, nrb) = (kb + rb, KC.min(k - kb - rb));
                    Some(wp.add(nb * tiles * TW + (p0 + (p + 2 - p1).min(p1 - p0 - 1)) * nrb * TW))
                } else {
                    None
                };
                let out = acc.as_mut_ptr().add((p - p0) * m * TW);
                forward_tile_rows(xt.as_ptr().add(kb * m), m, tile, rb, out, ahead);
            }
        }
        for (t, a) in acc.chunks_exact(m * TW).enumerate() {
            let j0 = (p0 + t) * TW;
            let cols = TW.min(n - j0);
            for r in 0..m {
                std::ptr::copy_nonoverlapping(a.as_ptr().add(r * TW), y.add(r * n + j0), cols);
            }
        }
    }
}

/// One tile (`rb` rows of 16 columns) against every row of `x` (`xt` `[rb][m]`), added to
/// `out` `[m][16]`; `ahead`'s `rb` lines are prefetched meanwhile, spread over the row groups.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn forward_tile_rows(xt: *const f32, m: usize, tile: *const f32, rb: usize, out: *mut f32, ahead: Option<*const f32>) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let groups = row_groups(m).count();
        for (g, (r, rows)) in row_groups(m).enumerate() {
            if let Some(a) = ahead {
                for l in rb * g / groups..rb * (g + 1) / groups {
                    _mm_prefetch::<_MM_HINT_T0>(a.add(l * TW).cast());
                }
            }
            match rows {
                1 => forward_tile::<1>(xt, m, tile, rb, out, r),
                2 => forward_tile::<2>(xt, m, tile, rb, out, r),
                3 => forward_tile::<3>(xt, m, tile, rb, out, r),
                4 => forward_tile::<4>(xt, m, tile, rb, out, r),
                5 => forward_tile::<5>(xt, m, tile, rb, out, r),
                _ => forward_tile::<RG>(xt, m, tile, rb, out, r),
            }
        }
    }
}

/// The forward's groups of batch rows `(first, rows)`: [`RG`] at a time, but the last 7 or 8 as
/// 4 + 3 or 4 + 4: a group of `R` rows has `2 R` independent accumulators, and below 8 the
/// FMA latency (4 cycles, 2 a cycle) leaves the core waiting, so a last group of 2 takes as
/// long as one of 4 (32 rows: 6 x 4 + 4 x 2 instead of 6 x 5 + 2, the forward 0-2 % faster).
fn row_groups(m: usize) -> impl Iterator<Item = (usize, usize)> {
    let mut r = 0;
    std::iter::from_fn(move || {
        let left = m - r;
        let rows = if left == 7 || left == 8 { 4 } else { left.min(RG) };
        (left > 0).then(|| {
            r += rows;
            (r - rows, rows)
        })
    })
}

/// `out[r..r + R, 0..16] += x[r..r + R, block] · tile`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn forward_tile<const R: usize>(xt: *const f32, m: usize, tile: *const f32, rb: usize, out: *mut f32, r: usize) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        for (i, row) in acc.iter_mut().enumerate() {
            row[0] = _mm256_loadu_ps(out.add((r + i) * TW));
            row[1] = _mm256_loadu_ps(out.add((r + i) * TW + 8));
        }
        for kk in 0..rb {
            let w0 = _mm256_loadu_ps(tile.add(kk * TW));
            let w1 = _mm256_loadu_ps(tile.add(kk * TW + 8));
            for (i, row) in acc.iter_mut().enumerate() {
                let b = _mm256_broadcast_ss(&*xt.add(kk * m + r + i));
                row[0] = _mm256_fmadd_ps(b, w0, row[0]);
                row[1] = _mm256_fmadd_ps(b, w1, row[1]);
            }
        }
        for (i, row) in acc.iter().enumerate() {
            _mm256_storeu_ps(out.add((r + i) * TW), row[0]);
            _mm256_storeu_ps(out.add((r + i) * TW + 8), row[1]);
        }
    }
}

/// What the backward does with each weight's gradient as soon as it is computed.
pub enum Update<'a> {
    /// Adam's update of the weight in place ([`super::adam::adam_apply`]'s arithmetic), with
    /// its moments `m` and `v` (tiled like the weight) and constants.
    Adam { m: &'a mut [f32], v: &'a mut [f32], consts: [f32; 6] },
    /// The gradient written to the slice (tiled like the weight); the weight is left as it is.
    Store(&'a mut [f32]),
}

/// The backward of `y = x w + b` for the upstream gradient `dy` (`x` `[m, k]`, `dy` `[m, n]`,
/// row-major; `w` tiled as `layout`), a block of rows per task on the rayon pool:
/// - `dx[r, i] = Σ_j w[i, j] dy[r, j]` for the first `dx_rows` rows of `w` (the input
///   gradient `[m, dx_rows]`, row-major), from `w` before the update;
/// - the gradient `g[i, j] = Σ_r x[r, i] dy[r, j]` of every weight, handed to `update`.
///
/// # Panics
/// When a slice is shorter than its shape, `w` or an update slice is not [`Tiled::len`] long,
/// or the CPU lacks AVX2 + FMA.
#[allow(clippy::too_many_arguments)]
pub fn backward(x: &[f32], dy: &[f32], m: usize, w: &mut [f32], layout: Tiled, dx: &mut [f32], dx_rows: usize, update: Update) {
    let Tiled { k, n } = layout;
    assert!(x.len() >= m * k && dy.len() >= m * n && w.len() == layout.len() && dx_rows <= k && dx.len() >= m * dx_rows, "thin::backward: operands do not match [{m}, {k}] x [{k}, {n}]");
    let fits = match &update {
        Update::Adam { m: first, v: second, .. } => first.len() == w.len() && second.len() == w.len(),
        Update::Store(g) => g.len() == w.len(),
    };
    assert!(fits, "thin::backward: an update slice is not as long as the weight");
    assert!(available(), "thin::backward needs AVX2 + FMA");
    if k == 0 || n == 0 || m == 0 {
        return;
    }
    let tiles = layout.tiles();
    // The batch rows in vectors for dX (zero rows pad to a multiple of 8).
    let mp = m.div_ceil(8) * 8;
    // dy by tiles, twice: [tile][r][16] for dW (a row of dy per FMA step) and [tile][c][mp]
    // for dX (the batch rows of one column as vectors); zero in the padding.
    let mut dyp = vec![0.0f32; tiles * m * TW];
    let mut dyt = vec![0.0f32; tiles * TW * mp];
    // Tile by tile: each tile's two copies (2 KiB each at 32 rows) are written while in L1.
    let pack = |(p, (tp, tt)): (usize, (&mut [f32], &mut [f32]))| {
        let (j0, cols) = (p * TW, TW.min(n - p * TW));
        for r in 0..m {
            let src = &dy[r * n + j0..r * n + j0 + cols];
            tp[r * TW..r * TW + cols].copy_from_slice(src);
            for (c, v) in src.iter().enumerate() {
                tt[c * mp + r] = *v;
            }
        }
    };
    if parallel(m, k, n) {
        dyp.par_chunks_mut(m * TW).zip(dyt.par_chunks_mut(TW * mp)).enumerate().for_each(pack);
    } else {
        dyp.chunks_mut(m * TW).zip(dyt.chunks_mut(TW * mp)).enumerate().for_each(pack);
    }
    let ctx = Ctx { x, m, mp, layout, dyp: &dyp, dyt: &dyt, dx_rows };
    let (wp, dp) = (Shared(w.as_mut_ptr()), Shared(dx.as_mut_ptr()));
    let lanes;
    let target = match update {
        Update::Adam { m: first, v: second, consts } => {
            // SAFETY: AVX2 checked above.
            lanes = unsafe { AdamLanes::new(consts) };
            Target::Adam { first: first.as_mut_ptr(), second: second.as_mut_ptr(), lanes: &lanes }
        }
        Update::Store(g) => Target::Store(g.as_mut_ptr()),
    };
    let blocks: Vec<(usize, usize)> = layout.blocks().collect();
    // SAFETY: block (kb, rb) owns rows kb..kb + rb of w and of each update slice (all
    // layout.len() long, checked above: the block's tiles are one contiguous range) and columns
    // kb..min(kb + rb, dx_rows) of dx; no other block touches them. AVX2 + FMA was checked
    // above; x and dy are read within their checked lengths.
    let run = |&(kb, rb): &(usize, usize)| denormals_flushed(|| unsafe { backward_block(&ctx, kb, rb, { wp }.0, { dp }.0, target) });
    if parallel(m, k, n) {
        blocks.par_iter().for_each(run);
    } else {
        blocks.iter().for_each(run);
    }
}

/// What every block of one [`backward`] call reads.
struct Ctx<'a> {
    x: &'a [f32],
    m: usize,
    mp: usize,
    layout: Tiled,
    dyp: &'a [f32],
    dyt: &'a [f32],
    dx_rows: usize,
}

/// Where a block's gradients go (raw pointers into the caller's tiled slices): Adam with the
/// first and second moments, or a copy.
#[derive(Clone, Copy)]
enum Target<'a> {
    Adam { first: *mut f32, second: *mut f32, lanes: &'a AdamLanes },
    Store(*mut f32),
}
// SAFETY: the pointers reach only the disjoint blocks of rows that one call hands its tasks.
unsafe impl Send for Target<'_> {}
// SAFETY: as above.
unsafe impl Sync for Target<'_> {}

/// Rows `kb..kb + rb` of [`backward`]: every tile of the block in turn.
#[target_feature(enable = "avx2,fma")]
unsafe fn backward_block(c: &Ctx, kb: usize, rb: usize, w: *mut f32, dx: *mut f32, target: Target) {
    let Ctx { x, m, mp, layout, dyp, dyt, dx_rows } = *c;
    let k = layout.k;
    let tiles = layout.tiles();
    let mut xt = vec![0.0f32; rb * m];
    transpose_block(x, m, k, kb, &mut xt);
    let dx_here = dx_rows.saturating_sub(kb).min(rb);
    // The block's input gradient, transposed: [rb][mp], summed over the tiles.
    let mut dxt = vec![0.0f32; dx_here * mp];
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let block = kb * tiles * TW;
        for p in 0..tiles {
            let off = block + p * rb * TW;
            let (dyp, dyt) = (dyp.as_ptr().add(p * m * TW), dyt.as_ptr().add(p * TW * mp));
            let mut i = 0;
            while i < rb {
                let ri = RG.min(rb - i);
                let at = off + i * TW;
                let wt = w.add(at);
                if i < dx_here {
                    let rows = ri.min(dx_here - i);
                    dx_group(wt, rows, dyt, mp, dxt.as_mut_ptr().add(i * mp));
                }
                let xg = xt.as_ptr().add(i * m);
                match ri {
                    6 => grad_group::<6>(xg, m, dyp, wt, at, target),
                    5 => grad_group::<5>(xg, m, dyp, wt, at, target),
                    4 => grad_group::<4>(xg, m, dyp, wt, at, target),
                    3 => grad_group::<3>(xg, m, dyp, wt, at, target),
                    2 => grad_group::<2>(xg, m, dyp, wt, at, target),
                    _ => grad_group::<1>(xg, m, dyp, wt, at, target),
                }
                i += ri;
            }
        }
        for i in 0..dx_here {
            for r in 0..m {
                *dx.add(r * dx_rows + kb + i) = dxt[i * mp + r];
            }
        }
    }
}

/// `dxt[a, r] += Σ_c w[a, c] dyt[c, r]` for the group's `rows` rows (`w` rows 16 apart, `dxt`
/// rows `mp` apart): two vectors of batch rows at a time, then the last one alone.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dx_group(w: *const f32, rows: usize, dyt: *const f32, mp: usize, dxt: *mut f32) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let mut q = 0;
        while q < mp {
            let two = q + 16 <= mp;
            match (rows, two) {
                (6, true) => dx_tile::<6, 2>(w, dyt, mp, dxt, q),
                (6, false) => dx_tile::<6, 1>(w, dyt, mp, dxt, q),
                (_, true) => (0..rows).for_each(|a| dx_tile::<1, 2>(w.add(a * TW), dyt, mp, dxt.add(a * mp), q)),
                (_, false) => (0..rows).for_each(|a| dx_tile::<1, 1>(w.add(a * TW), dyt, mp, dxt.add(a * mp), q)),
            }
            q += if two { 16 } else { 8 };
        }
    }
}

/// Batch rows `q..q + 8V` of [`dx_group`] for `R` rows.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dx_tile<const R: usize, const V: usize>(w: *const f32, dyt: *const f32, mp: usize, dxt: *mut f32, q: usize) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        for (a, row) in acc.iter_mut().enumerate() {
            for (h, s) in row.iter_mut().enumerate() {
                *s = _mm256_loadu_ps(dxt.add(a * mp + q + 8 * h));
            }
        }
        for c in 0..TW {
            let mut t = [_mm256_setzero_ps(); V];
            for (h, v) in t.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(dyt.add(c * mp + q + 8 * h));
            }
            for (a, row) in acc.iter_mut().enumerate() {
                let b = _mm256_broadcast_ss(&*w.add(a * TW + c));
                for (s, v) in row.iter_mut().zip(&t) {
                    *s = _mm256_fmadd_ps(b, *v, *s);
                }
            }
        }
        for (a, row) in acc.iter().enumerate() {
            for (h, s) in row.iter().enumerate() {
                _mm256_storeu_ps(dxt.add(a * mp + q + 8 * h), *s);
            }
        }
    }
}

/// The gradient of `R` rows of one tile, `g[a, 0..16] = Σ_r x[r, a] dy[r, 0..16]` (`xt` rows
/// `m` apart, `dyp` `[m][16]`), in registers, then handed to `target` at tiled offset `at`
/// (the group's `R x 16` weights are contiguous there).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn grad_group<const R: usize>(xt: *const f32, m: usize, dyp: *const f32, w: *mut f32, at: usize, target: Target) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        for r in 0..m {
            let d0 = _mm256_loadu_ps(dyp.add(r * TW));
            let d1 = _mm256_loadu_ps(dyp.add(r * TW + 8));
            for (a, row) in acc.iter_mut().enumerate() {
                let b = _mm256_broadcast_ss(&*xt.add(a * m + r));
                row[0] = _mm256_fmadd_ps(b, d0, row[0]);
                row[1] = _mm256_fmadd_ps(b, d1, row[1]);
            }
        }
        for (a, row) in acc.iter().enumerate() {
            for (h, g) in row.iter().enumerate() {
                let o = a * TW + 8 * h;
                match target {
                    Target::Adam { first, second, lanes } => adam_lanes(w.add(o), *g, first.add(at + o), second.add(at + o), lanes),
                    Target::Store(out) => _mm256_storeu_ps(out.add(at + o), *g),
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(len: usize, seed: usize) -> Vec<f32> {
        (0..len).map(|i| (((i * 7919 + seed * 104_729) % 2001) as f32 - 1000.0) * 1e-3).collect()
    }

    fn close(a: &[f32], b: &[f32], what: &str) {
        let scale = b.iter().fold(1e-6f32, |s, v| s.max(v.abs()));
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-5 * scale, "{what}[{i}]: {x} vs {y}");
        }
    }

    /// Shapes with every tail: batch rows not a multiple of 6 or 8, columns not of 16, several
    /// blocks with a short last one, fewer rows than a group.
    const SHAPES: [(usize, usize, usize); 7] = [(1, 1, 1), (5, 3, 9), (7, 300, 37), (32, 520, 1031), (33, 64, 4100), (2, 9, 16), (13, 130, 24)];

    #[test]
    fn tiling_round_trips_and_pads_with_zeros() {
        for &(_, k, n) in &SHAPES {
            let layout = Tiled { k, n };
            let w = data(k * n, 9);
            let t = layout.tile(&w);
            assert_eq!(t.len(), layout.len());
            assert_eq!(layout.untile(&t), w);
            let nonzero = t.iter().filter(|v| **v != 0.0).count();
            assert_eq!(nonzero, w.iter().filter(|v| **v != 0.0).count(), "[{k}, {n}]: the padding is zero");
        }
    }

    #[test]
    fn forward_matches_the_definition() {
        if !available() {
            return;
        }
        for &(m, k, n) in &SHAPES {
            let layout = Tiled { k, n };
            let (x, w, b) = (data(m * k, 1), data(k * n, 2), data(n, 3));
            let mut y = vec![f32::NAN; m * n];
            forward(&x, m, &layout.tile(&w), layout, &b, &mut y);
            let want: Vec<f32> = (0..m * n).map(|e| b[e % n] + (0..k).map(|kk| x[e / n * k + kk] * w[kk * n + e % n]).sum::<f32>()).collect();
            close(&y, &want, &format!("forward {m}x{k}x{n}"));
        }
    }

    #[test]
    fn backward_gives_dx_of_the_old_weight_and_dw() {
        if !available() {
            return;
        }
        for &(m, k, n) in &SHAPES {
            let layout = Tiled { k, n };
            let (x, dy, w0) = (data(m * k, 4), data(m * n, 5), data(k * n, 6));
            let dx_rows = k - k / 3;
            let mut w = layout.tile(&w0);
            let mut dx = vec![f32::NAN; m * dx_rows];
            let mut grad = vec![f32::NAN; layout.len()];
            backward(&x, &dy, m, &mut w, layout, &mut dx, dx_rows, Update::Store(&mut grad));
            assert_eq!(layout.untile(&w), w0, "a stored gradient leaves the weight alone");
            let grad = layout.untile(&grad);
            let want_g: Vec<f32> = (0..k * n).map(|e| (0..m).map(|r| x[r * k + e / n] * dy[r * n + e % n]).sum()).collect();
            close(&grad, &want_g, &format!("dW {m}x{k}x{n}"));
            let want_dx: Vec<f32> = (0..m * dx_rows).map(|e| (0..n).map(|j| w0[e % dx_rows * n + j] * dy[e / dx_rows * n + j]).sum()).collect();
            close(&dx, &want_dx, &format!("dX {m}x{k}x{n}"));
        }
    }

    #[test]
    fn backward_with_adam_is_adam_of_the_gradient() {
        if !available() {
            return;
        }
        let consts = crate::train::adam::adam_consts(1e-3, 3);
        for &(m, k, n) in &SHAPES {
            let layout = Tiled { k, n };
            let (x, dy, w0) = (data(m * k, 7), data(m * n, 8), data(k * n, 10));
            let (m0, v0) = (data(k * n, 11), data(k * n, 12).iter().map(|v| v * v).collect::<Vec<_>>());
            // The reference: the stored gradient, then adam_apply row-major.
            let mut g = vec![0.0f32; layout.len()];
            let mut dx = vec![0.0f32; 0];
            backward(&x, &dy, m, &mut layout.tile(&w0), layout, &mut dx, 0, Update::Store(&mut g));
            let g = layout.untile(&g);
            let (mut w_ref, mut m_ref, mut v_ref) = (w0.clone(), m0.clone(), v0.clone());
            super::super::adam::adam_apply(&mut w_ref, &g, &mut m_ref, &mut v_ref, consts);
            let (mut w, mut mm, mut vv) = (layout.tile(&w0), layout.tile(&m0), layout.tile(&v0));
            backward(&x, &dy, m, &mut w, layout, &mut dx, 0, Update::Adam { m: &mut mm, v: &mut vv, consts });
            // The same gradient (same sums) and the same element-wise arithmetic: the same bits.
            assert_eq!(layout.untile(&w), w_ref, "weights {m}x{k}x{n}");
            assert_eq!(layout.untile(&mm), m_ref, "first moments {m}x{k}x{n}");
            assert_eq!(layout.untile(&vv), v_ref, "second moments {m}x{k}x{n}");
            let used: std::collections::HashSet<usize> = (0..k * n).map(|e| layout.offset(e / n, e % n)).collect();
            assert!((0..w.len()).all(|o| used.contains(&o) || w[o] == 0.0), "{m}x{k}x{n}: the padding stays zero");
        }
    }
}
