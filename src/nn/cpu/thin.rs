//! Products with a thin batch, for training's host step (`crate::train::step`): a linear
//! layer's forward `y = x W + b` and its whole backward in one pass over the weight,
//! for `x` of a few dozen rows against weights of millions of elements.
//!
//! Why not the general GEMMs: with 32 rows the products are short on reuse, so what costs
//! is moving the weight, not multiplying it. The `gemm` crate (the [`super::strided`] path,
//! the fallback here) packs both operands into panels on every call, including the
//! `dY` of a layer once per block of `dW` rows, and reads `W` twice in the backward (for
//! `dX`, then for Adam). Here:
//! - the forward copies `W` 16 columns by 256 rows at a time into an L1 panel, used by every
//!   row of `x` before the next (the models' rows are a power of two of floats apart: read
//!   in place, a panel's rows would share one L1 set); the next panel's lines are prefetched;
//! - the backward walks `W` once, 4 rows at a time: for those rows it computes their
//!   columns of `dX` (dot products of each row with every row of `dY`, with the weight
//!   as it was), then their rows of `dW = Xᵀ dY` into an L1-sized buffer, then hands
//!   both the rows and their gradient to the caller (Adam updates them in place), so
//!   the weight and its moments cross the memory bus once a step and the gradient never;
//!   the next rows are prefetched while these are computed.
//!
//! Every routine is AVX2 + FMA with scalar tails; [`available`] says whether it may run
//! (elsewhere the caller keeps the `gemm` crate path).

use rayon::prelude::*;

/// Whether this CPU runs these kernels (AVX2 + FMA).
pub fn available() -> bool {
    super::isa::avx2()
}

/// Rows of `W` per forward panel: 256 x 16 floats (16 KiB) stay in L1 while every row of `x`
/// uses them.
const KB: usize = 256;

/// Floats of a backward block's `dW` rows: 16 KiB, in L1 when Adam reads them.
const BLOCK: usize = 4096;

/// A pointer the tasks of one call share; each writes only its own disjoint part.
#[derive(Clone, Copy)]
struct Shared(*mut f32);
// SAFETY: used only to hand disjoint ranges of one buffer to the tasks of one call.
unsafe impl Send for Shared {}
// SAFETY: as above.
unsafe impl Sync for Shared {}

/// `y[m, n] = x[m, k] · w[k, n] + bias[n]`, all row-major; columns split over the rayon pool.
///
/// # Panics
/// When a slice is shorter than its shape, or the CPU lacks AVX2 + FMA ([`available`]).
pub fn forward(x: &[f32], m: usize, w: &[f32], k: usize, n: usize, bias: &[f32], y: &mut [f32]) {
    assert!(x.len() >= m * k && w.len() >= k * n && bias.len() >= n && y.len() >= m * n, "thin::forward: operands shorter than [{m}, {k}] x [{k}, {n}]");
    assert!(available(), "thin::forward needs AVX2 + FMA");
    if m == 0 || n == 0 {
        return;
    }
    let tasks = if m * n * k >= 1 << 20 { rayon::current_num_threads().min(n.div_ceil(16)) } else { 1 };
    let cols = n.div_ceil(tasks).div_ceil(16) * 16;
    let yp = Shared(y.as_mut_ptr());
    (0..n.div_ceil(cols)).into_par_iter().for_each(|t| {
        let (j0, j1) = (t * cols, ((t + 1) * cols).min(n));
        // SAFETY: AVX2 + FMA checked above; task t writes only columns j0..j1 of y, which
        // is m x n (checked above), and reads x, w, bias within their checked lengths.
        unsafe { forward_cols(x, m, w, k, n, bias, { yp }.0, j0, j1) }
    });
}

/// Columns `j0..j1` of [`forward`]. Both operands are copied into small contiguous buffers
/// first: rows of `x` and of `w` are a power of two of floats apart in the models (4 KiB for
/// 1024 columns), so read in place every row of a panel would fall in one L1 set and evict
/// the others.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn forward_cols(x: &[f32], m: usize, w: &[f32], k: usize, n: usize, bias: &[f32], y: *mut f32, j0: usize, j1: usize) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let (x, w, bias) = (x.as_ptr(), w.as_ptr(), bias.as_ptr());
        if k == 0 {
            for r in 0..m {
                for j in j0..j1 {
                    *y.add(r * n + j) = *bias.add(j);
                }
            }
            return;
        }
        // x's columns kb..ke, transposed: xt[kk * m + r].
        let mut xt = vec![0.0f32; KB.min(k) * m];
        // One panel of w: rows kb..ke, 16 columns, contiguous.
        let mut panel = vec![0.0f32; KB.min(k) * 16];
        for kb in (0..k).step_by(KB) {
            let ke = (kb + KB).min(k);
            for r in 0..m {
                for kk in kb..ke {
                    xt[(kk - kb) * m + r] = *x.add(r * k + kk);
                }
            }
            let mut j = j0;
            while j + 16 <= j1 {
                pack_panel::<2>(w, n, j, kb, ke, panel.as_mut_ptr());
                forward_panel::<2>(xt.as_ptr(), m, panel.as_ptr(), n, bias, y, j, kb, ke);
                j += 16;
            }
            if j + 8 <= j1 {
                pack_panel::<1>(w, n, j, kb, ke, panel.as_mut_ptr());
                forward_panel::<1>(xt.as_ptr(), m, panel.as_ptr(), n, bias, y, j, kb, ke);
                j += 8;
            }
            for jj in j..j1 {
                for r in 0..m {
                    let mut acc = if kb == 0 { *bias.add(jj) } else { *y.add(r * n + jj) };
                    for kk in kb..ke {
                        acc += xt[(kk - kb) * m + r] * *w.add(kk * n + jj);
                    }
                    *y.add(r * n + jj) = acc;
                }
            }
        }
    }
}

/// `out[(kk - kb) * 8C + c] = w[kk, j + c]` for rows `kb..ke`; the next panel's lines are
/// prefetched into L2 meanwhile (the same rows, 8C columns on).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn pack_panel<const C: usize>(w: *const f32, n: usize, j: usize, kb: usize, ke: usize, out: *mut f32) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        for kk in kb..ke {
            let wp = w.add(kk * n + j);
            _mm_prefetch::<_MM_HINT_T1>(wp.add(8 * C).cast());
            for c in 0..C {
                _mm256_storeu_ps(out.add((kk - kb) * 8 * C + 8 * c), _mm256_loadu_ps(wp.add(8 * c)));
            }
        }
    }
}

/// A packed panel (rows `kb..ke`, `8C` columns from `j`) against every row of `x`, four at a time.
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn forward_panel<const C: usize>(xt: *const f32, m: usize, panel: *const f32, n: usize, bias: *const f32, y: *mut f32, j: usize, kb: usize, ke: usize) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let mut r = 0;
        while r + 4 <= m {
            forward_tile::<4, C>(xt, m, panel, n, bias, y, r, j, kb, ke);
            r += 4;
        }
        match m - r {
            3 => forward_tile::<3, C>(xt, m, panel, n, bias, y, r, j, kb, ke),
            2 => forward_tile::<2, C>(xt, m, panel, n, bias, y, r, j, kb, ke),
            1 => forward_tile::<1, C>(xt, m, panel, n, bias, y, r, j, kb, ke),
            _ => {}
        }
    }
}

/// `y[r..r + R, j..j + 8C] (+)= x[r..r + R, kb..ke] · w[kb..ke, j..j + 8C]` from the packed
/// operands, starting from the bias on the first block of rows.
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn forward_tile<const R: usize, const C: usize>(xt: *const f32, m: usize, panel: *const f32, n: usize, bias: *const f32, y: *mut f32, r: usize, j: usize, kb: usize, ke: usize) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); C]; R];
        for (i, row) in acc.iter_mut().enumerate() {
            for (c, a) in row.iter_mut().enumerate() {
                *a = if kb == 0 { _mm256_loadu_ps(bias.add(j + 8 * c)) } else { _mm256_loadu_ps(y.add((r + i) * n + j + 8 * c)) };
            }
        }
        for kk in 0..ke - kb {
            let wp = panel.add(kk * 8 * C);
            let mut wv = [_mm256_setzero_ps(); C];
            for (c, v) in wv.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(wp.add(8 * c));
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let b = _mm256_broadcast_ss(&*xt.add(kk * m + r + i));
                for (a, v) in row.iter_mut().zip(&wv) {
                    *a = _mm256_fmadd_ps(b, *v, *a);
                }
            }
        }
        for (i, row) in acc.iter().enumerate() {
            for (c, a) in row.iter().enumerate() {
                _mm256_storeu_ps(y.add((r + i) * n + j + 8 * c), *a);
            }
        }
    }
}

/// The backward of `y = x w + b` for the upstream gradient `dy` (`x` `[m, k]`, `w` `[k, n]`,
/// `dy` `[m, n]`), block of rows of `w` by block, on the rayon pool:
/// - `dxt[i, r] = Σ_j w[i, j] dy[r, j]` for the first `dx_rows` rows (the input gradient,
///   transposed: `[dx_rows, m]`), from `w` before `update` sees it;
/// - `update(w_rows, g_rows, aux_rows)` for consecutive rows of `w`, with their gradient
///   `g[i, j] = Σ_r x[r, i] dy[r, j]` and the same rows of each `aux` slice (Adam's moments, or
///   a buffer that collects the gradient); it may change `w_rows` and `aux_rows`.
///
/// # Panics
/// When a slice is shorter than its shape, an `aux` slice is not as long as `w`, or the CPU
/// lacks AVX2 + FMA.
#[allow(clippy::too_many_arguments)]
pub fn backward<const A: usize>(
    x: &[f32],
    dy: &[f32],
    m: usize,
    k: usize,
    n: usize,
    w: &mut [f32],
    aux: [&mut [f32]; A],
    dxt: &mut [f32],
    dx_rows: usize,
    update: impl Fn(&mut [f32], &[f32], [&mut [f32]; A]) + Sync,
) {
    assert!(x.len() >= m * k && dy.len() >= m * n && w.len() == k * n && dx_rows <= k && dxt.len() >= dx_rows * m, "thin::backward: operands do not match [{m}, {k}] x [{k}, {n}]");
    assert!(aux.iter().all(|a| a.len() == w.len()), "thin::backward: an aux slice is not as long as the weight");
    assert!(available(), "thin::backward needs AVX2 + FMA");
    if k == 0 || n == 0 {
        return;
    }
    // A multiple of the gradient's 4-row tiles.
    let rows = (BLOCK / n).max(4) / 4 * 4;
    let blocks = k.div_ceil(rows);
    // Several blocks per task: a task of one block would cost rayon more than the block.
    let tasks = if m * n * k >= 1 << 20 { (rayon::current_num_threads() * 4).min(blocks) } else { 1 };
    let per_task = blocks.div_ceil(tasks);
    let dyp = pack_columns(dy, m, n);
    let (wp, dp) = (Shared(w.as_mut_ptr()), Shared(dxt.as_mut_ptr()));
    // The tasks reach aux through these pointers only; `aux` itself is not used again.
    let ap: [Shared; A] = std::array::from_fn(|i| Shared(aux[i].as_mut_ptr()));
    (0..blocks.div_ceil(per_task)).into_par_iter().for_each(|t| {
        let mut g = vec![0.0f32; rows * n];
        let mut xb = vec![0.0f32; 4 * m];
        for b in t * per_task..((t + 1) * per_task).min(blocks) {
            let (i0, i1) = (b * rows, ((b + 1) * rows).min(k));
            let len = (i1 - i0) * n;
            // SAFETY: block b owns rows i0..i1 of w and of every aux slice (all k x n, checked
            // above) and rows i0..min(i1, dx_rows) of dxt; no other block touches them. AVX2 +
            // FMA was checked above; x and dy are read within their checked lengths.
            unsafe {
                let w_rows = std::slice::from_raw_parts_mut({ wp }.0.add(i0 * n), len);
                if i0 < dx_rows {
                    dx_rows_avx2(w_rows, dy, m, n, { dp }.0.add(i0 * m), dx_rows.min(i1) - i0);
                }
                // The next block's rows of w and aux come from memory meanwhile (Adam is bound by
                // their traffic, the gradient by the FMAs: prefetched, the two overlap).
                let next = (i1 < k).then(|| {
                    let len = (((b + 2) * rows).min(k) - i1) * n;
                    let mut p = vec![(wp.0.add(i1 * n).cast_const(), len)];
                    p.extend(ap.iter().map(|a| (a.0.add(i1 * n).cast_const(), len)));
                    p
                });
                grad_rows_avx2(x, &dyp, dy, m, k, n, i0, i1, &mut g[..len], &mut xb, next.as_deref().unwrap_or(&[]));
                let aux_rows: [&mut [f32]; A] = std::array::from_fn(|a| std::slice::from_raw_parts_mut({ ap[a] }.0.add(i0 * n), len));
                update(w_rows, &g[..len], aux_rows);
            }
        }
    });
}

/// `out[i, r] = Σ_j w[i, j] dy[r, j]` for the `rows` first rows of `w` (row stride `n`) and
/// every row `r` of `dy` (`out`'s row stride `m`).
#[target_feature(enable = "avx2,fma")]
unsafe fn dx_rows_avx2(w: &[f32], dy: &[f32], m: usize, n: usize, out: *mut f32, rows: usize) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let (w, dy) = (w.as_ptr(), dy.as_ptr());
        let mut i = 0;
        while i + 4 <= rows {
            dx_rows_r::<4>(w, dy, m, n, out, i);
            i += 4;
        }
        match rows - i {
            3 => dx_rows_r::<3>(w, dy, m, n, out, i),
            2 => dx_rows_r::<2>(w, dy, m, n, out, i),
            1 => dx_rows_r::<1>(w, dy, m, n, out, i),
            _ => {}
        }
    }
}

/// Rows `i..i + RW` of [`dx_rows_avx2`], three rows of `dy` at a time.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dx_rows_r<const RW: usize>(w: *const f32, dy: *const f32, m: usize, n: usize, out: *mut f32, i: usize) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let mut r = 0;
        while r + 3 <= m {
            dx_tile::<RW, 3>(w, dy, m, n, out, i, r);
            r += 3;
        }
        match m - r {
            2 => dx_tile::<RW, 2>(w, dy, m, n, out, i, r),
            1 => dx_tile::<RW, 1>(w, dy, m, n, out, i, r),
            _ => {}
        }
    }
}

/// The `RW x RD` dot products of rows `i..` of `w` with rows `r..` of `dy`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dx_tile<const RW: usize, const RD: usize>(w: *const f32, dy: *const f32, m: usize, n: usize, out: *mut f32, i: usize, r: usize) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        use std::arch::x86_64::*;
        let mut acc = [[_mm256_setzero_ps(); RD]; RW];
        let mut j = 0;
        while j + 8 <= n {
            let mut d = [_mm256_setzero_ps(); RD];
            for (q, v) in d.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(dy.add((r + q) * n + j));
            }
            for (a, row) in acc.iter_mut().enumerate() {
                let wv = _mm256_loadu_ps(w.add((i + a) * n + j));
                for (s, v) in row.iter_mut().zip(&d) {
                    *s = _mm256_fmadd_ps(wv, *v, *s);
                }
            }
            j += 8;
        }
        for (a, row) in acc.iter().enumerate() {
            for (q, s) in row.iter().enumerate() {
                let mut t = hsum(*s);
                for jj in j..n {
                    t += *w.add((i + a) * n + jj) * *dy.add((r + q) * n + jj);
                }
                *out.add((i + a) * m + r + q) = t;
            }
        }
    }
}

/// The sum of a vector's 8 lanes.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn hsum(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_shuffle_ps::<0b01>(s, s));
    _mm_cvtss_f32(s)
}

/// Columns of the gradient tiles: three vectors.
const TW: usize = 24;

/// `dy` `[m, n]` in column tiles of [`TW`], each `[m, TW]` contiguous, then the last whole
/// 8-column tiles the same way (the columns after those are read from `dy` itself). Rows of
/// `dy` are a power of two apart in the models: in place, the `m` rows of one tile would share
/// an L1 set.
fn pack_columns(dy: &[f32], m: usize, n: usize) -> Vec<f32> {
    let (wide, narrow) = (n / TW, (n % TW) / 8);
    let mut out = Vec::with_capacity(m * (wide * TW + narrow * 8));
    for t in 0..wide {
        for r in 0..m {
            out.extend_from_slice(&dy[r * n + t * TW..r * n + (t + 1) * TW]);
        }
    }
    for t in 0..narrow {
        let j = wide * TW + t * 8;
        for r in 0..m {
            out.extend_from_slice(&dy[r * n + j..r * n + j + 8]);
        }
    }
    out
}

/// `g[i - i0, j] = Σ_r x[r, i] dy[r, j]` for rows `i0..i1` (`g` row-major `[i1 - i0, n]`), with
/// `dy` as [`pack_columns`] gives it (`dyp`) and as it is (for the scalar columns); `xb` holds
/// four columns of `x` at a time, `[m, 4]`.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn grad_rows_avx2(
    x: &[f32],
    dyp: &[f32],
    dy: &[f32],
    m: usize,
    k: usize,
    n: usize,
    i0: usize,
    i1: usize,
    g: &mut [f32],
    xb: &mut [f32],
    prefetch: &[(*const f32, usize)],
) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let (dyp, dy, g) = (dyp.as_ptr(), dy.as_ptr(), g.as_mut_ptr());
        // The prefetches spread over the block's row groups: one burst would overflow the
        // core's outstanding misses.
        let groups = (i1 - i0).div_ceil(4).max(1);
        let mut i = i0;
        while i < i1 {
            let q = (i - i0) / 4;
            for &(p, len) in prefetch {
                let (a, b) = (len * q / groups, len * (q + 1) / groups);
                for off in (a..b).step_by(16) {
                    std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(p.add(off).cast());
                }
            }
            let ri = (i1 - i).min(4);
            for r in 0..m {
                for a in 0..ri {
                    xb[r * 4 + a] = x[r * k + i + a];
                }
            }
            let (xp, out) = (xb.as_ptr(), g.add((i - i0) * n));
            match ri {
                4 => grad_rows_r::<4>(xp, dyp, dy, m, n, out),
                3 => grad_rows_r::<3>(xp, dyp, dy, m, n, out),
                2 => grad_rows_r::<2>(xp, dyp, dy, m, n, out),
                _ => grad_rows_r::<1>(xp, dyp, dy, m, n, out),
            }
            i += ri;
        }
    }
}

/// `RI` rows of `g` (at `g`, row stride `n`) from `xb` `[m, 4]`: the packed tiles of
/// [`pack_columns`], then the scalar columns.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn grad_rows_r<const RI: usize>(xb: *const f32, dyp: *const f32, dy: *const f32, m: usize, n: usize, g: *mut f32) {
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let (wide, narrow) = (n / TW, (n % TW) / 8);
        for t in 0..wide {
            grad_tile::<RI, 3>(xb, dyp.add(t * m * TW), m, g.add(t * TW), n);
        }
        for t in 0..narrow {
            grad_tile::<RI, 1>(xb, dyp.add(wide * m * TW + t * m * 8), m, g.add(wide * TW + t * 8), n);
        }
        for a in 0..RI {
            for jj in wide * TW + narrow * 8..n {
                let mut t = 0.0f32;
                for r in 0..m {
                    t += *xb.add(r * 4 + a) * *dy.add(r * n + jj);
                }
                *g.add(a * n + jj) = t;
            }
        }
    }
}

/// `g[a, 0..8C] = Σ_r xb[r, a] tile[r, 0..8C]` for `a < RI` (`tile` `[m, 8C]` contiguous).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn grad_tile<const RI: usize, const C: usize>(xb: *const f32, tile: *const f32, m: usize, g: *mut f32, n: usize) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract: every offset is inside its operand, the CPU has AVX2 + FMA.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); C]; RI];
        for r in 0..m {
            let dp = tile.add(r * 8 * C);
            let mut d = [_mm256_setzero_ps(); C];
            for (c, v) in d.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(dp.add(8 * c));
            }
            for (a, row) in acc.iter_mut().enumerate() {
                let b = _mm256_broadcast_ss(&*xb.add(r * 4 + a));
                for (s, v) in row.iter_mut().zip(&d) {
                    *s = _mm256_fmadd_ps(b, *v, *s);
                }
            }
        }
        for (a, row) in acc.iter().enumerate() {
            for (c, s) in row.iter().enumerate() {
                _mm256_storeu_ps(g.add(a * n + 8 * c), *s);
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

    /// Shapes with every tail: rows not a multiple of 4 or 3, columns not of 8 or 24, more than one k block.
    const SHAPES: [(usize, usize, usize); 6] = [(1, 1, 1), (5, 3, 9), (7, 300, 37), (32, 520, 1031), (33, 64, 4100), (2, 9, 16)];

    #[test]
    fn forward_matches_the_definition() {
        if !available() {
            return;
        }
        for &(m, k, n) in &SHAPES {
            let (x, w, b) = (data(m * k, 1), data(k * n, 2), data(n, 3));
            let mut y = vec![f32::NAN; m * n];
            forward(&x, m, &w, k, n, &b, &mut y);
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
            let (x, dy, w0) = (data(m * k, 4), data(m * n, 5), data(k * n, 6));
            let dx_rows = k - k / 3;
            let mut w = w0.clone();
            let mut dxt = vec![f32::NAN; dx_rows * m];
            let mut grad = vec![f32::NAN; k * n];
            // The update scrambles the weight: dX must come from the weight before it.
            backward(&x, &dy, m, k, n, &mut w, [&mut grad], &mut dxt, dx_rows, |w, g, [out]| {
                out.copy_from_slice(g);
                w.iter_mut().for_each(|v| *v = 1e9);
            });
            assert!(w.iter().all(|&v| v == 1e9), "every row updated once");
            let want_g: Vec<f32> = (0..k * n).map(|e| (0..m).map(|r| x[r * k + e / n] * dy[r * n + e % n]).sum()).collect();
            close(&grad, &want_g, &format!("dW {m}x{k}x{n}"));
            let want_dx: Vec<f32> = (0..dx_rows * m).map(|e| (0..n).map(|j| w0[e / m * n + j] * dy[e % m * n + j]).sum()).collect();
            close(&dxt, &want_dx, &format!("dX {m}x{k}x{n}"));
        }
    }
}
