//! Element-wise math of the fused kernels: `exp`, `erf` and the activations, in
//! AVX-512 (16 lanes), AVX2 + FMA (8 lanes) and scalar form with the same
//! formulas, so that the vector body and the tail of a row compute the same
//! function.
//!
//! The formulas are ATen's vectorised CPU ones, so results sit as close to
//! PyTorch as the operation order allows: GELU is `x/2 (1 + erf(x/sqrt 2))` with
//! Abramowitz & Stegun 7.1.26 for `erf` (ATen's `Vectorized<float>::erf`, abs.
//! error < 1.5e-7), sigmoid is `1 / (1 + exp(-x))`; `exp` is a Cephes-style
//! range reduction with a degree-6 polynomial (< 2 ulp).

/// Activation applied in a matmul epilogue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    /// Identity.
    None,
    /// Exact (erf) GELU.
    Gelu,
    /// tanh-approximated GELU (`gelu_new`, `gelu_pytorch_tanh`).
    GeluTanh,
    /// `x * sigmoid(1.702 x)` (CLIP).
    QuickGelu,
    /// `max(x, 0)`.
    Relu,
    /// `x * sigmoid(x)`.
    Silu,
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split so that `n * LN2_HI` is exact for the |n| <= 150 that occur.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
// Below this exp(x) is subnormal (< f32::MIN_POSITIVE); it is returned as exactly 0 instead.
// Subnormal results would cost a microcode assist of ~100 cycles each (GELU of large
// negative inputs computes exp(-x^2)), and -inf (masked scores) gives exactly 0.
const EXP_LO: f32 = -87.336_54;
const EXP_HI: f32 = 88.722_83;
const EXP_P: [f32; 6] = [1.987_569_2e-4, 1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5];
const ERF_P: f32 = 0.327_591_1;
const ERF_A: [f32; 5] = [1.061_405_4, -1.453_152_1, 1.421_413_8, -0.284_496_74, 0.254_829_6];
const SQRT1_2: f32 = std::f32::consts::FRAC_1_SQRT_2;

/// `exp(x)`, scalar twin of the vector version (0 below `EXP_LO`: no subnormals).
#[inline]
pub fn exp(x: f32) -> f32 {
    if x < EXP_LO {
        return 0.0;
    }
    let x = x.min(EXP_HI);
    let n = (x * LOG2E).round_ties_even();
    let r = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, x));
    let mut p = EXP_P[0];
    for c in &EXP_P[1..] {
        p = p.mul_add(r, *c);
    }
    let y = (p * r).mul_add(r, r) + 1.0;
    // y * 2^n, in two steps so that n down to -150 does not overflow the exponent field.
    let n = n as i32;
    let (n1, n2) = (n / 2, n - n / 2);
    y * f32::from_bits(((n1 + 127) as u32) << 23) * f32::from_bits(((n2 + 127) as u32) << 23)
}

/// `erf(x)` (A&S 7.1.26, as ATen's vectorised kernel).
#[inline]
pub fn erf(x: f32) -> f32 {
    let ax = x.abs();
    let t = 1.0 / ERF_P.mul_add(ax, 1.0);
    let mut r = ERF_A[0];
    for c in &ERF_A[1..] {
        r = r.mul_add(t, *c);
    }
    let e = exp(-(x * x));
    let y = (-e * t).mul_add(r, 1.0);
    y.copysign(x)
}

/// Scalar activation.
#[inline]
pub fn act(a: Act, x: f32) -> f32 {
    match a {
        Act::None => x,
        Act::Gelu => x * 0.5 * (1.0 + erf(x * SQRT1_2)),
        Act::GeluTanh => {
            // ATen: 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))
            let inner = (2.0f32 / std::f32::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
            0.5 * x * (1.0 + inner.tanh())
        }
        Act::QuickGelu => x * (1.0 / (1.0 + exp(-(1.702 * x)))),
        Act::Relu => x.max(0.0),
        Act::Silu => x / (1.0 + exp(-x)),
    }
}

/// Applies `a` to every element.
pub fn act_slice(a: Act, xs: &mut [f32]) {
    if a == Act::None {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx512() {
        // SAFETY: the CPU has AVX-512F (checked above).
        unsafe { avx512::act_slice(a, xs) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        unsafe { avx2::act_slice(a, xs) };
        return;
    }
    for x in xs {
        *x = act(a, *x);
    }
}

/// [`act_slice`] in parallel chunks.
pub fn act_slice_par(a: Act, xs: &mut [f32]) {
    use rayon::prelude::*;
    if xs.len() < 1 << 15 {
        act_slice(a, xs);
    } else {
        xs.par_chunks_mut(1 << 14).for_each(|c| act_slice(a, c));
    }
}

#[cfg(target_arch = "x86_64")]
pub mod avx512 {
    //! 16-lane versions. Every function needs AVX-512F; they are inlined into
    //! kernels compiled with that feature.
    use super::*;
    use std::arch::x86_64::*;

    /// `exp` on 16 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX-512F (the compiler checks it where the caller has the features).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn exp(x: __m512) -> __m512 {
        let tiny = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, _mm512_set1_ps(EXP_LO));
        let x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(EXP_LO)), _mm512_set1_ps(EXP_HI));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(x, _mm512_set1_ps(LOG2E)));
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
        let mut p = _mm512_set1_ps(EXP_P[0]);
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(EXP_P[1]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(EXP_P[2]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(EXP_P[3]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(EXP_P[4]));
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(EXP_P[5]));
        let y = _mm512_add_ps(_mm512_fmadd_ps(_mm512_mul_ps(p, r), r, r), _mm512_set1_ps(1.0));
        // vscalefps: y * 2^n; lanes below EXP_LO are 0.
        _mm512_mask_mov_ps(_mm512_scalef_ps(y, n), tiny, _mm512_setzero_ps())
    }

    /// `1 / d` from `vrcp14ps` and one Newton step (about 1 ulp; a division
    /// issues only every ~10 cycles, and GELU needs one per element).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn recip(d: __m512) -> __m512 {
        let r = _mm512_rcp14_ps(d);
        _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)))
    }

    /// `erf` on 16 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX-512F (the compiler checks it where the caller has the features).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn erf(x: __m512) -> __m512 {
        let sign = _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(x), _mm512_set1_epi32(i32::MIN)));
        let ax = _mm512_abs_ps(x);
        let one = _mm512_set1_ps(1.0);
        let t = recip(_mm512_fmadd_ps(_mm512_set1_ps(ERF_P), ax, one));
        let mut r = _mm512_set1_ps(ERF_A[0]);
        r = _mm512_fmadd_ps(r, t, _mm512_set1_ps(ERF_A[1]));
        r = _mm512_fmadd_ps(r, t, _mm512_set1_ps(ERF_A[2]));
        r = _mm512_fmadd_ps(r, t, _mm512_set1_ps(ERF_A[3]));
        r = _mm512_fmadd_ps(r, t, _mm512_set1_ps(ERF_A[4]));
        let e = exp(_mm512_sub_ps(_mm512_setzero_ps(), _mm512_mul_ps(x, x)));
        let y = _mm512_fnmadd_ps(_mm512_mul_ps(e, t), r, one);
        _mm512_castsi512_ps(_mm512_or_si512(_mm512_castps_si512(y), _mm512_castps_si512(sign)))
    }

    /// `1 / (1 + exp(-x))`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn sigmoid(x: __m512) -> __m512 {
        recip(_mm512_add_ps(_mm512_set1_ps(1.0), exp(_mm512_sub_ps(_mm512_setzero_ps(), x))))
    }

    /// The activation on 16 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX-512F (the compiler checks it where the caller has the features).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub fn act(a: Act, x: __m512) -> __m512 {
        match a {
            Act::None => x,
            Act::Gelu => {
                let e = erf(_mm512_mul_ps(x, _mm512_set1_ps(SQRT1_2)));
                _mm512_mul_ps(_mm512_mul_ps(x, _mm512_set1_ps(0.5)), _mm512_add_ps(_mm512_set1_ps(1.0), e))
            }
            Act::GeluTanh => {
                // Rare (no model here uses it on a hot path): lane by lane with the scalar formula.
                let mut v = [0.0f32; 16];
                // SAFETY: v holds 16 floats.
                unsafe { _mm512_storeu_ps(v.as_mut_ptr(), x) };
                for e in &mut v {
                    *e = super::act(Act::GeluTanh, *e);
                }
                // SAFETY: as above.
                unsafe { _mm512_loadu_ps(v.as_ptr()) }
            }
            Act::QuickGelu => _mm512_mul_ps(x, sigmoid(_mm512_mul_ps(x, _mm512_set1_ps(1.702)))),
            Act::Relu => _mm512_max_ps(x, _mm512_setzero_ps()),
            Act::Silu => _mm512_mul_ps(x, sigmoid(x)),
        }
    }

    /// A mask of the first `n` (< 16) lanes.
    #[inline]
    pub fn tail_mask(n: usize) -> __mmask16 {
        ((1u32 << n) - 1) as __mmask16
    }

    /// [`super::act_slice`] on 16 lanes at a time.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn act_slice(a: Act, xs: &mut [f32]) {
        let n = xs.len();
        let p = xs.as_mut_ptr();
        let mut i = 0;
        // SAFETY: every access is inside xs (full vectors below n, a masked one for the tail).
        unsafe {
            while i + 16 <= n {
                _mm512_storeu_ps(p.add(i), act(a, _mm512_loadu_ps(p.add(i))));
                i += 16;
            }
            if i < n {
                let m = tail_mask(n - i);
                let v = _mm512_maskz_loadu_ps(m, p.add(i));
                _mm512_mask_storeu_ps(p.add(i), m, act(a, v));
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub mod avx2 {
    //! 8-lane versions for CPUs without AVX-512 (e.g. AMD Zen 2/3). Every
    //! function needs AVX2 and FMA; they are inlined into kernels compiled with them.
    use super::*;
    use std::arch::x86_64::*;

    /// `exp` on 8 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA (the compiler checks it where the caller has the features).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn exp(x: __m256) -> __m256 {
        let tiny = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(EXP_LO));
        let x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(EXP_LO)), _mm256_set1_ps(EXP_HI));
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(x, _mm256_set1_ps(LOG2E)));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
        let mut p = _mm256_set1_ps(EXP_P[0]);
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(EXP_P[1]));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(EXP_P[2]));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(EXP_P[3]));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(EXP_P[4]));
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(EXP_P[5]));
        let y = _mm256_add_ps(_mm256_fmadd_ps(_mm256_mul_ps(p, r), r, r), _mm256_set1_ps(1.0));
        // y * 2^n as y * 2^(n >> 1) * 2^(n - (n >> 1)), as the scalar form: n reaches 128,
        // one step past the exponent field. Any split gives the same product here
        // (n >= -126, so no intermediate is subnormal).
        let ni = _mm256_cvtps_epi32(n);
        let n1 = _mm256_srai_epi32::<1>(ni);
        let n2 = _mm256_sub_epi32(ni, n1);
        let bias = _mm256_set1_epi32(127);
        let p1 = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(n1, bias)));
        let p2 = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(n2, bias)));
        // Lanes below EXP_LO are 0.
        _mm256_andnot_ps(tiny, _mm256_mul_ps(_mm256_mul_ps(y, p1), p2))
    }

    /// `exp(x)` for `x <= 0`, the softmax's `exp(score - max)`: [`exp`]'s polynomial
    /// (the same ~1-2 ulp) behind a cheaper range reduction, which only holds for
    /// `n = round(x log2 e)` in -126..=0: `n` from one FMA against 1.5 * 2^23 (the sum's
    /// low mantissa bits are `n`), `2^n` as one shift of those bits into the exponent
    /// field, one multiply. 18 vector operations instead of 25. Below `EXP_LO` (and -inf,
    /// a hidden key) 0; NaN stays NaN.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA (the compiler checks it where the caller has the features).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn exp_nonpos(x: __m256) -> __m256 {
        exp_nonpos_n([x])[0]
    }

    /// [`exp_nonpos`] of `N` vectors in lock step: each step for all of them before the
    /// next, so that `N` independent dependency chains sit side by side in the instruction
    /// stream (one vector at a time, the out-of-order window did not cover their latency:
    /// OWLv2's attention took 322 ms that way, 298 ms in lock step of 8, same run).
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA (the compiler checks it where the caller has the features).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn exp_nonpos_n<const N: usize>(x: [__m256; N]) -> [__m256; N] {
        // Plain index loops, not array maps: test builds (opt-level 1) call a closure per vector.
        const SHIFTER: f32 = 12_582_912.0; // 1.5 * 2^23
        let (mut tiny, mut t, mut r, mut p) = ([_mm256_setzero_ps(); N], [_mm256_setzero_ps(); N], x, [_mm256_set1_ps(EXP_P[0]); N]);
        for i in 0..N {
            tiny[i] = _mm256_cmp_ps::<_CMP_LT_OQ>(x[i], _mm256_set1_ps(EXP_LO));
            // max(lo, x), not max(x, lo): vmaxps returns its second operand for a NaN.
            r[i] = _mm256_max_ps(_mm256_set1_ps(EXP_LO), x[i]);
        }
        for i in 0..N {
            t[i] = _mm256_fmadd_ps(r[i], _mm256_set1_ps(LOG2E), _mm256_set1_ps(SHIFTER));
        }
        for i in 0..N {
            let n = _mm256_sub_ps(t[i], _mm256_set1_ps(SHIFTER));
            r[i] = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), r[i]));
        }
        for c in &EXP_P[1..] {
            for i in 0..N {
                p[i] = _mm256_fmadd_ps(p[i], r[i], _mm256_set1_ps(*c));
            }
        }
        for i in 0..N {
            let y = _mm256_add_ps(_mm256_fmadd_ps(_mm256_mul_ps(p[i], r[i]), r[i], r[i]), _mm256_set1_ps(1.0));
            // t's bits are 0x4B40_0000 + n; shifted by 23 only n + 127 (mod 2^9) remains.
            let pow2n = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_castps_si256(t[i]), _mm256_set1_epi32(127))));
            p[i] = _mm256_andnot_ps(tiny[i], _mm256_mul_ps(y, pow2n));
        }
        p
    }

    /// `erf` on 8 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA (the compiler checks it where the caller has the features).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn erf(x: __m256) -> __m256 {
        let sign_bit = _mm256_set1_ps(-0.0);
        let sign = _mm256_and_ps(x, sign_bit);
        let ax = _mm256_andnot_ps(sign_bit, x);
        let one = _mm256_set1_ps(1.0);
        // An exact division, as the scalar form (Zen's vdivps issues every ~5 cycles: cheap enough).
        let t = _mm256_div_ps(one, _mm256_fmadd_ps(_mm256_set1_ps(ERF_P), ax, one));
        let mut r = _mm256_set1_ps(ERF_A[0]);
        r = _mm256_fmadd_ps(r, t, _mm256_set1_ps(ERF_A[1]));
        r = _mm256_fmadd_ps(r, t, _mm256_set1_ps(ERF_A[2]));
        r = _mm256_fmadd_ps(r, t, _mm256_set1_ps(ERF_A[3]));
        r = _mm256_fmadd_ps(r, t, _mm256_set1_ps(ERF_A[4]));
        let e = exp(_mm256_sub_ps(_mm256_setzero_ps(), _mm256_mul_ps(x, x)));
        let y = _mm256_fnmadd_ps(_mm256_mul_ps(e, t), r, one);
        _mm256_or_ps(y, sign)
    }

    /// `1 / (1 + exp(-x))`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn sigmoid(x: __m256) -> __m256 {
        let one = _mm256_set1_ps(1.0);
        _mm256_div_ps(one, _mm256_add_ps(one, exp(_mm256_sub_ps(_mm256_setzero_ps(), x))))
    }

    /// The activation on 8 lanes.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA (the compiler checks it where the caller has the features).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn act(a: Act, x: __m256) -> __m256 {
        match a {
            Act::None => x,
            Act::Gelu => {
                let e = erf(_mm256_mul_ps(x, _mm256_set1_ps(SQRT1_2)));
                _mm256_mul_ps(_mm256_mul_ps(x, _mm256_set1_ps(0.5)), _mm256_add_ps(_mm256_set1_ps(1.0), e))
            }
            Act::GeluTanh => {
                let mut v = [0.0f32; 8];
                // SAFETY: v holds 8 floats.
                unsafe { _mm256_storeu_ps(v.as_mut_ptr(), x) };
                for e in &mut v {
                    *e = super::act(Act::GeluTanh, *e);
                }
                // SAFETY: as above.
                unsafe { _mm256_loadu_ps(v.as_ptr()) }
            }
            Act::QuickGelu => _mm256_mul_ps(x, sigmoid(_mm256_mul_ps(x, _mm256_set1_ps(1.702)))),
            Act::Relu => _mm256_max_ps(x, _mm256_setzero_ps()),
            Act::Silu => _mm256_mul_ps(x, sigmoid(x)),
        }
    }

    /// A `maskload`/`maskstore` mask of the first `n` (<= 8) lanes.
    ///
    /// # Safety
    /// The CPU must have AVX2 (the compiler checks it where the caller has the features).
    #[inline]
    #[target_feature(enable = "avx2")]
    pub fn tail_mask(n: usize) -> __m256i {
        _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
    }

    /// [`super::act_slice`] on 8 lanes at a time.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn act_slice(a: Act, xs: &mut [f32]) {
        let n = xs.len();
        let p = xs.as_mut_ptr();
        let mut i = 0;
        // SAFETY: every access is inside xs (full vectors below n, a masked one for the tail).
        unsafe {
            while i + 8 <= n {
                _mm256_storeu_ps(p.add(i), act(a, _mm256_loadu_ps(p.add(i))));
                i += 8;
            }
            if i < n {
                let m = tail_mask(n - i);
                let v = _mm256_maskload_ps(p.add(i), m);
                _mm256_maskstore_ps(p.add(i), m, act(a, v));
            }
        }
    }
}

// SiLU and its derivative over a slice (training's host step): forward from stored
// pre-activations into another buffer, or the gradient scaled in place.

/// SiLU of `z` into `a`: `z σ(z)`, `σ(z) = 1 / (1 + exp(-z))`.
pub fn silu_into(z: &[f32], a: &mut [f32]) {
    map2(z, a, false)
}

/// `g[i] *= silu'(z[i])` with `silu'(z) = σ(z) (1 + z (1 - σ(z)))` (ATen's `silu_backward`).
pub fn silu_backward(z: &[f32], g: &mut [f32]) {
    map2(z, g, true)
}

/// `out = silu(z)`, or `out *= silu'(z)` when `backward`.
fn map2(z: &[f32], out: &mut [f32], backward: bool) {
    assert_eq!(z.len(), out.len());
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx512() {
        // SAFETY: the CPU has AVX-512F (checked above).
        unsafe { silu_avx512::map2(z, out, backward) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx2() {
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        unsafe { silu_avx2::map2(z, out, backward) };
        return;
    }
    map2_scalar(z, out, backward)
}

#[inline(always)]
fn map2_scalar(z: &[f32], out: &mut [f32], backward: bool) {
    for (x, o) in z.iter().zip(out.iter_mut()) {
        let s = 1.0 / (1.0 + exp(-x));
        *o = if backward { *o * (s * (1.0 + x * (1.0 - s))) } else { x * s };
    }
}

/// 8 lanes of [`map2`]'s scalar loop, written out: left to the compiler, the scalar loop's
/// `exp` kept its float-to-int conversions (saturating in Rust) lane by lane, and SiLU took
/// ~4.6 % of a training step (`perf`, released decoder on a Zen 3).
#[cfg(target_arch = "x86_64")]
mod silu_avx2 {
    use super::avx2 as vm;
    use std::arch::x86_64::*;

    /// The scalar loop's formulas on 8 lanes (no fused multiply-add where it has none; `exp`
    /// is the vector twin of `math::exp`, the same bits).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn lanes<const BACKWARD: bool>(zv: __m256, o: __m256) -> __m256 {
        let one = _mm256_set1_ps(1.0);
        let s = _mm256_div_ps(one, _mm256_add_ps(one, vm::exp(_mm256_sub_ps(_mm256_setzero_ps(), zv))));
        if BACKWARD {
            _mm256_mul_ps(o, _mm256_mul_ps(s, _mm256_add_ps(one, _mm256_mul_ps(zv, _mm256_sub_ps(one, s)))))
        } else {
            _mm256_mul_ps(zv, s)
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run<const BACKWARD: bool>(z: &[f32], out: &mut [f32]) {
        let n = z.len().min(out.len());
        let body = n / 8 * 8;
        let (zp, op) = (z.as_ptr(), out.as_mut_ptr());
        // SAFETY: every access is inside z and out (full vectors below `body`).
        unsafe {
            for i in (0..body).step_by(8) {
                let r = lanes::<BACKWARD>(_mm256_loadu_ps(zp.add(i)), _mm256_loadu_ps(op.add(i)));
                _mm256_storeu_ps(op.add(i), r);
            }
        }
        super::map2_scalar(&z[body..n], &mut out[body..n], BACKWARD);
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA; `z` and `out` have the same length.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn map2(z: &[f32], out: &mut [f32], backward: bool) {
        // SAFETY: the caller's contract.
        unsafe {
            if backward {
                run::<true>(z, out)
            } else {
                run::<false>(z, out)
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod silu_avx512 {
    use super::avx512 as vm;
    use std::arch::x86_64::*;

    /// 16 lanes of [`super::map2`]'s scalar loop (the same formulas; `exp` is the vector twin of `math::exp`).
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn lanes(zv: __m512, o: __m512, backward: bool) -> __m512 {
        let one = _mm512_set1_ps(1.0);
        let s = _mm512_div_ps(one, _mm512_add_ps(one, vm::exp(_mm512_sub_ps(_mm512_setzero_ps(), zv))));
        if backward {
            _mm512_mul_ps(o, _mm512_mul_ps(s, _mm512_add_ps(one, _mm512_mul_ps(zv, _mm512_sub_ps(one, s)))))
        } else {
            _mm512_mul_ps(zv, s)
        }
    }

    /// # Safety
    /// The CPU must have AVX-512F; `z` and `out` have the same length.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn map2(z: &[f32], out: &mut [f32], backward: bool) {
        let n = z.len().min(out.len());
        let (zp, op) = (z.as_ptr(), out.as_mut_ptr());
        let mut i = 0;
        // SAFETY: every access is inside z and out (full vectors below n, a masked one for the tail).
        unsafe {
            while i + 16 <= n {
                let r = lanes(_mm512_loadu_ps(zp.add(i)), _mm512_loadu_ps(op.add(i)), backward);
                _mm512_storeu_ps(op.add(i), r);
                i += 16;
            }
            if i < n {
                let m = vm::tail_mask(n - i);
                let r = lanes(_mm512_maskz_loadu_ps(m, zp.add(i)), _mm512_maskz_loadu_ps(m, op.add(i)), backward);
                _mm512_mask_storeu_ps(op.add(i), m, r);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn erf_ref(x: f64) -> f64 {
        // erf by its Taylor series (|x| < 3) or the continued fraction of erfc, to 1e-15.
        if x.abs() < 3.0 {
            let mut sum = 0.0;
            let mut term = x;
            let mut n = 0.0;
            while term.abs() > 1e-18 {
                sum += term / (2.0 * n + 1.0);
                n += 1.0;
                term *= -x * x / n;
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            let ax = x.abs();
            let mut f = 0.0;
            for k in (1..60).rev() {
                f = (k as f64 / 2.0) / (ax + f);
            }
            let erfc = (-ax * ax).exp() / std::f64::consts::PI.sqrt() / (ax + f);
            (1.0 - erfc).copysign(x)
        }
    }

    fn grid() -> Vec<f32> {
        (-4000..=4000).map(|i| i as f32 * 0.0025 * 4.0).chain([0.0, -0.0, 1e-30, -1e-30, 1e-6, 88.0, -88.0, -103.0]).collect()
    }

    #[test]
    fn exp_is_within_two_ulp() {
        for x in grid().into_iter().chain((-870..=887).map(|i| i as f32 * 0.1)) {
            let want = (x as f64).exp();
            let got = exp(x) as f64;
            if want < f32::MIN_POSITIVE as f64 {
                assert_eq!(got, 0.0, "exp({x}): subnormal results are flushed");
                continue;
            }
            let ulp = (want as f32).to_bits().abs_diff((got as f32).to_bits());
            assert!(ulp <= 2, "exp({x}): {got} vs {want} ({ulp} ulp)");
        }
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-88.0), 0.0);
        assert!(exp(-87.3) >= f32::MIN_POSITIVE);
    }

    #[test]
    fn erf_is_within_the_formula_error() {
        // A&S 7.1.26 is within 1.5e-7 in exact arithmetic; evaluated in f32 (as ATen does) the
        // rounding of `1 - r t e` (|r t e| < 1) adds a few ulps of 1.
        let mut worst = 0.0f64;
        for x in grid() {
            let e = (erf(x) as f64 - erf_ref(x as f64)).abs();
            worst = worst.max(e);
            assert!(e < 1.5e-7 + 4.0 * f32::EPSILON as f64, "erf({x}): {} vs {} ({e})", erf(x), erf_ref(x as f64));
        }
        eprintln!("erf: max abs error {worst:e}");
    }

    #[test]
    fn activations_match_their_definitions() {
        for x in grid() {
            let xd = x as f64;
            let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
            let cases = [
                (Act::Gelu, xd * 0.5 * (1.0 + erf_ref(xd / 2f64.sqrt()))),
                (Act::QuickGelu, xd * sig(1.702 * xd)),
                (Act::Silu, xd * sig(xd)),
                (Act::Relu, xd.max(0.0)),
                (Act::None, xd),
            ];
            for (a, want) in cases {
                let got = act(a, x) as f64;
                assert!((got - want).abs() <= 4e-7 * want.abs().max(1.0), "{a:?}({x}) = {got}, want {want}");
            }
        }
    }

    #[test]
    fn vector_and_scalar_forms_agree() {
        let xs = grid();
        for a in [Act::Gelu, Act::GeluTanh, Act::QuickGelu, Act::Relu, Act::Silu] {
            // Odd length: exercises the masked tail.
            let check = |v: &[f32], which: &str| {
                for (x, y) in xs.iter().zip(v) {
                    let want = act(a, *x);
                    assert!((want - y).abs() <= 2e-7 * want.abs().max(1.0), "{which} {a:?}({x}): vector {y}, scalar {want}");
                }
            };
            let mut v: Vec<f32> = xs.iter().copied().take(8003).collect();
            act_slice(a, &mut v);
            check(&v, "best");
            #[cfg(target_arch = "x86_64")]
            if crate::nn::cpu::isa::avx2() {
                let mut v: Vec<f32> = xs.iter().copied().take(8003).collect();
                // SAFETY: the CPU has AVX2 and FMA.
                unsafe { avx2::act_slice(a, &mut v) };
                check(&v, "avx2");
            }
        }
    }

    /// SiLU and its derivative (training's element-wise work) in 8 lanes: the scalar loop's bits.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx2_silu_gives_the_scalar_bits() {
        if !crate::nn::cpu::isa::avx2() {
            eprintln!("skipped: this CPU has no AVX2 + FMA");
            return;
        }
        // Odd length (the tail), the grid's extremes, and subnormal, huge and infinite inputs.
        let z: Vec<f32> = grid().into_iter().chain([1e-40, -1e-40, 200.0, -200.0, f32::INFINITY, f32::NEG_INFINITY]).take(8011).collect();
        let g: Vec<f32> = (0..z.len()).map(|i| ((i * 37 % 101) as f32 - 50.0) * 1e-3).collect();
        for backward in [false, true] {
            let (mut want, mut got) = (g.clone(), g.clone());
            map2_scalar(&z, &mut want, backward);
            // SAFETY: the CPU has AVX2 and FMA; same lengths.
            unsafe { silu_avx2::map2(&z, &mut got, backward) };
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert_eq!(a.to_bits(), b.to_bits(), "backward {backward}: silu at {}: {a} vs {b}", z[i]);
            }
        }
    }

    /// The 8-lane `exp` and `erf` against the scalar twins (which the 2-ulp tests bound).
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx2_exp_and_erf_match_the_scalar_forms() {
        use std::arch::x86_64::*;
        if !crate::nn::cpu::isa::avx2() {
            eprintln!("skipped: this CPU has no AVX2 + FMA");
            return;
        }
        let xs = grid();
        for c in xs.chunks_exact(8) {
            let (mut e, mut f) = ([0.0f32; 8], [0.0f32; 8]);
            // SAFETY: the CPU has AVX2 and FMA; each array holds 8 floats.
            unsafe {
                let v = _mm256_loadu_ps(c.as_ptr());
                _mm256_storeu_ps(e.as_mut_ptr(), avx2::exp(v));
                _mm256_storeu_ps(f.as_mut_ptr(), avx2::erf(v));
            }
            for i in 0..8 {
                assert_eq!(e[i].to_bits(), exp(c[i]).to_bits(), "exp({})", c[i]);
                assert!((f[i] - erf(c[i])).abs() <= 1e-7, "erf({}): {} vs {}", c[i], f[i], erf(c[i]));
            }
        }
    }

    /// The softmax's 8-lane `exp` of non-positive arguments: within 2 ulp of the true value
    /// where that is normal, 0 below `EXP_LO` and for -inf, NaN for NaN, and equal to
    /// [`exp`] but for the last bit (its `n` rounds the exact `x log2 e`, not the product).
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx2_exp_nonpos_is_within_two_ulp() {
        use std::arch::x86_64::*;
        if !crate::nn::cpu::isa::avx2() {
            eprintln!("skipped: this CPU has no AVX2 + FMA");
            return;
        }
        let special = [0.0, -0.0, -1e-30, -1e-7, -87.3, EXP_LO, -87.34, -88.0, -103.0, -1e30, f32::NEG_INFINITY, f32::NAN];
        let xs: Vec<f32> = (0..=400_000).map(|i| i as f32 * -2.2e-4).chain(special).collect();
        let mut worst = 0;
        for c in xs.chunks(8) {
            let mut x = [f32::NEG_INFINITY; 8];
            x[..c.len()].copy_from_slice(c);
            let mut e = [0.0f32; 8];
            // SAFETY: the CPU has AVX2 and FMA; each array holds 8 floats.
            unsafe { _mm256_storeu_ps(e.as_mut_ptr(), avx2::exp_nonpos(_mm256_loadu_ps(x.as_ptr()))) };
            for (&x, &got) in x.iter().zip(&e) {
                if x.is_nan() {
                    assert!(got.is_nan(), "exp_nonpos(NaN) = {got}");
                    continue;
                }
                let want = (x as f64).exp();
                if x < EXP_LO {
                    assert_eq!(got, 0.0, "exp_nonpos({x})");
                    continue;
                }
                let ulp = (want as f32).to_bits().abs_diff(got.to_bits());
                worst = worst.max(ulp);
                assert!(ulp <= 2, "exp_nonpos({x}): {got} vs {want} ({ulp} ulp)");
                assert!(got.to_bits().abs_diff(exp(x).to_bits()) <= 1, "exp_nonpos({x}) = {got}, exp: {}", exp(x));
            }
        }
        eprintln!("exp_nonpos: worst {worst} ulp");
    }
}
