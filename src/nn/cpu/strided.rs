//! The GEMM for operands read through strides: the `gemm` crate (the one under burn-flex's matmul;
//! AVX2+FMA or AVX-512 picked at run time), the training step's products where the CPU lacks
//! the AVX2 + FMA of [`super::thin`] (and the score matrices). Training's host step multiplies by transposes
//! (`dX = dY Wᵀ`, `dW = Xᵀ dY`) of weights that change every step: read through swapped strides
//! they are never copied, where [`super::gemm`] (inference) packs each weight once into its
//! micro-kernel's panels and pays that back over every later product with the same weight. Two
//! GEMMs, then, for two access patterns: packing per step would cost the step what it saves
//! (`cargo bench --bench gemm -- gemm_train` times both on the training step's products, packing
//! counted; the packed GEMM was the slower one there, docs/SIMULATOR.md (Speed)).

/// A matrix operand: its elements and the strides of its rows and columns.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    /// The elements.
    pub data: &'a [f32],
    /// Row stride.
    pub rs: usize,
    /// Column stride.
    pub cs: usize,
}

impl<'a> Mat<'a> {
    /// Row-major with `cols` columns.
    pub fn rows(data: &'a [f32], cols: usize) -> Self {
        Mat { data, rs: cols, cs: 1 }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub fn t(data: &'a [f32], cols: usize) -> Self {
        Mat { data, rs: 1, cs: cols }
    }

    fn check(&self, r: usize, c: usize, what: &str) {
        assert!(r == 0 || c == 0 || (r - 1) * self.rs + (c - 1) * self.cs < self.data.len(), "{what}: [{r}, {c}] outside {} values", self.data.len());
    }
}

/// `c[m, n] (row-major, row stride ldc) = a[m, k] · b[k, n]`, plus `c`'s
/// previous contents when `accumulate`; on the rayon pool when `parallel`.
#[allow(clippy::too_many_arguments)]
pub fn matmul(m: usize, n: usize, k: usize, a: Mat, b: Mat, c: &mut [f32], ldc: usize, accumulate: bool, parallel: bool) {
    if m == 0 || n == 0 {
        return;
    }
    a.check(m, k, "matmul lhs");
    b.check(k, n, "matmul rhs");
    assert!((m - 1) * ldc + n <= c.len(), "matmul: C [{m}, {n}] with stride {ldc} outside {} values", c.len());
    if k == 0 {
        if !accumulate {
            (0..m).for_each(|i| c[i * ldc..i * ldc + n].fill(0.0));
        }
        return;
    }
    let par = if parallel && m * n * k >= 1 << 18 { gemm::Parallelism::Rayon(rayon::current_num_threads()) } else { gemm::Parallelism::None };
    // SAFETY: every element the strides reach is inside its slice (checked above); C is
    // written through the unique borrow; the operands do not alias C.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            ldc as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}
