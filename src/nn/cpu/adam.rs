//! Adam's element-wise update, the one kernel of training's optimiser: every element in the order
//! of ATen's kernels, the same bits as PyTorch's on every instruction set.

/// Adam's update of the elements `p` with gradient `g` and moments `m`, `v`
/// (same lengths), element by element in the order of ATen's kernels (see
/// `crate::train::adam::Adam`). The burn path and the CPU fast path (`crate::train::step`) both run
/// this; the AVX-512 form is the same IEEE operations (no fused multiply-add),
/// so it gives the same bits as the scalar loop.
pub fn adam_apply(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], consts: [f32; 6]) {
    assert!(g.len() == p.len() && m.len() == p.len() && v.len() == p.len(), "adam_apply: lengths {} {} {} {}", p.len(), g.len(), m.len(), v.len());
    #[cfg(target_arch = "x86_64")]
    if super::isa::avx512() {
        // SAFETY: the CPU has AVX-512F (checked above).
        unsafe { adam_avx512(p, g, m, v, consts) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked above).
        unsafe { adam_avx2(p, g, m, v, consts) };
        return;
    }
    adam_scalar(p, g, m, v, consts);
}

#[inline(always)]
fn adam_scalar(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], consts: [f32; 6]) {
    // From step ~16,600 on, `sqrt(1 - beta2^t)` rounds to 1.0 in f32, and `x / 1.0` is `x`
    // exactly: the loop without that division gives the same bits for one division less.
    if consts[3] == 1.0 {
        adam_loop::<false>(p, g, m, v, consts)
    } else {
        adam_loop::<true>(p, g, m, v, consts)
    }
}

/// The update, with (`BC2`) or without the division by `sqrt(1 - beta2^t)`.
#[inline(always)]
fn adam_loop<const BC2: bool>(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], [w1, b2, w2, bc2s, eps, neg_step_size]: [f32; 6]) {
    for i in 0..p.len() {
        let gi = g[i];
        m[i] += w1 * (gi - m[i]);
        v[i] = v[i] * b2 + (w2 * gi) * gi;
        let denom = if BC2 { v[i].sqrt() / bc2s } else { v[i].sqrt() } + eps;
        p[i] += (neg_step_size * m[i]) / denom;
    }
}

/// Adam's constants ([`adam_apply`]'s `consts`) in 8-lane vectors, for kernels that update
/// weights straight from the gradient in their registers ([`adam_lanes`]).
#[cfg(target_arch = "x86_64")]
pub struct AdamLanes {
    lanes: [std::arch::x86_64::__m256; 6],
    /// Whether `sqrt(1 - beta2^t)` is 1.0 in f32, so that its division can go (see `adam_scalar`).
    unit_bc2: bool,
}

#[cfg(target_arch = "x86_64")]
impl AdamLanes {
    /// The constants broadcast.
    ///
    /// # Safety
    /// The CPU must have AVX.
    #[target_feature(enable = "avx")]
    pub unsafe fn new(consts: [f32; 6]) -> Self {
        AdamLanes { lanes: consts.map(|c| std::arch::x86_64::_mm256_set1_ps(c)), unit_bc2: consts[3] == 1.0 }
    }
}

/// [`adam_apply`] on 8 consecutive weights at `p` with the gradient `g` in a register and the
/// moments at `m`, `v`: the same IEEE operations in the same order as the scalar loop (no
/// fused multiply-add), so the same bits.
///
/// # Safety
/// `p`, `m` and `v` must each point to 8 writable floats; the CPU must have AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
pub unsafe fn adam_lanes(p: *mut f32, g: std::arch::x86_64::__m256, m: *mut f32, v: *mut f32, c: &AdamLanes) {
    use std::arch::x86_64::*;
    let [w1, b2, w2, bc2s, eps, neg_step_size] = c.lanes;
    // SAFETY: the caller's contract: 8 floats at each pointer, AVX.
    unsafe {
        let m1 = _mm256_loadu_ps(m);
        let m1 = _mm256_add_ps(m1, _mm256_mul_ps(w1, _mm256_sub_ps(g, m1)));
        let v1 = _mm256_add_ps(_mm256_mul_ps(_mm256_loadu_ps(v), b2), _mm256_mul_ps(_mm256_mul_ps(w2, g), g));
        let root = _mm256_sqrt_ps(v1);
        let denom = _mm256_add_ps(if c.unit_bc2 { root } else { _mm256_div_ps(root, bc2s) }, eps);
        let p1 = _mm256_add_ps(_mm256_loadu_ps(p), _mm256_div_ps(_mm256_mul_ps(neg_step_size, m1), denom));
        _mm256_storeu_ps(m, m1);
        _mm256_storeu_ps(v, v1);
        _mm256_storeu_ps(p, p1);
    }
}

/// [`adam_scalar`] compiled for AVX-512F (the compiler vectorises the loop; Rust never
/// contracts `a * b + c` into a fused multiply-add, so the results are the scalar ones).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn adam_avx512(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], consts: [f32; 6]) {
    adam_scalar(p, g, m, v, consts)
}

/// [`adam_scalar`] compiled for AVX2 (8 lanes; the same results, as above).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn adam_avx2(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], consts: [f32; 6]) {
    adam_scalar(p, g, m, v, consts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_lanes_give_the_scalar_bits() {
        if !std::arch::is_x86_feature_detected!("avx") {
            return;
        }
        let n = 64;
        let g: Vec<f32> = (0..n).map(|i| ((i * 37 % 101) as f32 - 50.0) * 1e-3).collect();
        let p0: Vec<f32> = (0..n).map(|i| ((i * 13 % 29) as f32 - 14.0) * 1e-2).collect();
        let m0: Vec<f32> = (0..n).map(|i| ((i * 7 % 31) as f32 - 15.0) * 1e-4).collect();
        let v0: Vec<f32> = (0..n).map(|i| (i % 5) as f32 * 1e-7).collect();
        // Early (the bias correction divides) and late (it has rounded to 1.0: no division).
        for step in [7, 20_000] {
            let consts = crate::train::adam::adam_consts(3e-4, step);
            assert_eq!(consts[3] == 1.0, step > 16_000, "step {step}: sqrt(1 - beta2^t) = {}", consts[3]);
            let (mut p, mut m, mut v) = (p0.clone(), m0.clone(), v0.clone());
            adam_loop::<true>(&mut p, &g, &mut m, &mut v, consts);
            let (mut ps, mut ms, mut vs) = (p0.clone(), m0.clone(), v0.clone());
            adam_scalar(&mut ps, &g, &mut ms, &mut vs, consts);
            assert_eq!((&ps, &ms, &vs), (&p, &m, &v), "step {step}: the loop that skips a division by 1.0");
            let (mut pl, mut ml, mut vl) = (p0.clone(), m0.clone(), v0.clone());
            // SAFETY: AVX checked above; every pointer has 8 floats from its offset.
            unsafe {
                let c = AdamLanes::new(consts);
                for o in (0..n).step_by(8) {
                    let gv = std::arch::x86_64::_mm256_loadu_ps(g.as_ptr().add(o));
                    adam_lanes(pl.as_mut_ptr().add(o), gv, ml.as_mut_ptr().add(o), vl.as_mut_ptr().add(o), &c);
                }
            }
            assert_eq!((&pl, &ml, &vl), (&p, &m, &v), "step {step}: the lanes");
        }
    }
}
