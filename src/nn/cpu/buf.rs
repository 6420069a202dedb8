//! A zeroed, 64-byte aligned f32 buffer for packed GEMM operands.
//!
//! Packed panels are read with aligned full-vector loads, so they must not
//! straddle cache lines; buffers of 2 MiB and more are also aligned to 2 MiB
//! and advised to the kernel as transparent huge pages (where the system
//! allows `madvise`), so that streaming megabytes of weights does not walk the
//! page tables every 4 KiB.

use std::alloc::{Layout, alloc, dealloc, handle_alloc_error};
use std::ptr::NonNull;

const LINE: usize = 64;
const HUGE: usize = 2 << 20;

/// See the module documentation.
pub struct AlignedBuf {
    ptr: NonNull<f32>,
    len: usize,
    cap: usize,
}

// SAFETY: AlignedBuf owns its allocation like a Vec<f32>.
unsafe impl Send for AlignedBuf {}
// SAFETY: shared access is read-only.
unsafe impl Sync for AlignedBuf {}

impl AlignedBuf {
    fn layout(cap: usize) -> Layout {
        let bytes = (cap * 4).max(LINE);
        let align = if bytes >= HUGE { HUGE } else { LINE };
        Layout::from_size_align(bytes.next_multiple_of(align), align).expect("AlignedBuf: size overflow")
    }

    /// A zeroed buffer of `len` floats.
    pub fn zeros(len: usize) -> Self {
        let layout = Self::layout(len);
        // SAFETY: the layout has a non-zero size.
        let raw = unsafe { alloc(layout) };
        let Some(ptr) = NonNull::new(raw.cast::<f32>()) else { handle_alloc_error(layout) };
        #[cfg(target_os = "linux")]
        if layout.align() == HUGE {
            // SAFETY: the range is this allocation, 2 MiB aligned and sized. Only advice: a failure is harmless.
            unsafe { libc::madvise(raw.cast(), layout.size(), libc::MADV_HUGEPAGE) };
        }
        // SAFETY: the allocation holds layout.size() bytes; zeroing after the advice lets the first touch fault huge pages in.
        unsafe { std::ptr::write_bytes(raw, 0, layout.size()) };
        AlignedBuf { ptr, len, cap: layout.size() / 4 }
    }

    /// Makes it `len` floats long, reallocating (contents unspecified) only to grow
    /// the capacity: scratch buffers are sized per call and reused.
    pub fn resize(&mut self, len: usize) {
        if len > self.cap {
            *self = Self::zeros(len.max(self.cap * 2));
        }
        self.len = len;
    }

    /// The floats.
    pub fn as_slice(&self) -> &[f32] {
        // SAFETY: ptr holds cap >= len initialised floats.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }

    /// The floats, mutably.
    pub fn as_mut_slice(&mut self) -> &mut [f32] {
        // SAFETY: as in as_slice, and self is borrowed mutably.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.len) }
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.cap * 4
    }
}

impl std::ops::Deref for AlignedBuf {
    type Target = [f32];

    fn deref(&self) -> &[f32] {
        self.as_slice()
    }
}

impl std::ops::DerefMut for AlignedBuf {
    fn deref_mut(&mut self) -> &mut [f32] {
        self.as_mut_slice()
    }
}

impl Default for AlignedBuf {
    fn default() -> Self {
        Self::zeros(0)
    }
}

impl Clone for AlignedBuf {
    fn clone(&self) -> Self {
        let mut c = Self::zeros(self.len);
        c.as_mut_slice().copy_from_slice(self.as_slice());
        c
    }
}

impl Drop for AlignedBuf {
    fn drop(&mut self) {
        // SAFETY: allocated in `zeros` with this layout.
        unsafe { dealloc(self.ptr.as_ptr().cast(), Self::layout(self.cap)) };
    }
}

impl std::fmt::Debug for AlignedBuf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AlignedBuf({} floats)", self.len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeroed_aligned_and_growing() {
        for n in [0, 1, 17, 1 << 19, (1 << 19) + 3] {
            let mut b = AlignedBuf::zeros(n);
            assert_eq!(b.as_slice().len(), n);
            assert!(b.as_slice().iter().all(|&x| x == 0.0));
            assert_eq!(b.as_slice().as_ptr() as usize % LINE, 0);
            b.resize(n + 100);
            assert_eq!(b.as_slice().len(), n + 100);
            assert_eq!(b.clone().as_slice(), b.as_slice());
        }
    }
}
