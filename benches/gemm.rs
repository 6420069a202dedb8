//! The packed-weight GEMM of `nn::cpu` on the models' linear layers, in GFLOP/s
//! (criterion's throughput, counting one multiply-add as two), f32, every core, no
//! epilogue. The PyTorch side on the same machine is `tools/bench_torch.py gemm_<name>`
//! (`torch.nn.functional.linear` on the same shapes, the weight `[n, k]` as a Linear
//! holds it).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use lastmeter::nn::cpu::gemm::{Epilogue, PackedB, gemm};

/// (name, m, k, n) = (layer, tokens, inputs, outputs): DINOv2-L at 476 (1161 tokens),
/// OWLv2-B/16 at 960 (3601), and Hiera-L at 1024 in its first stage (256 x 256 tokens of
/// 144), where the reduction is shortest, and its third (64 x 64 of 576), which has 36 of
/// its 48 blocks. MLP up (fc1) and down (fc2) and the fused qkv projection.
pub const SHAPES: [(&str, usize, usize, usize); 10] = [
    ("dinov2_fc1", 1161, 1024, 4096),
    ("dinov2_fc2", 1161, 4096, 1024),
    ("dinov2_qkv", 1161, 1024, 3072),
    ("owlv2_fc1", 3601, 768, 3072),
    ("owlv2_fc2", 3601, 3072, 768),
    ("hiera_s1_fc1", 65536, 144, 576),
    ("hiera_s1_fc2", 65536, 576, 144),
    ("hiera_s3_fc1", 4096, 576, 2304),
    ("hiera_s3_fc2", 4096, 2304, 576),
    ("hiera_s3_qkv", 4096, 576, 1728),
];

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("gemm");
    for (name, m, k, n) in SHAPES {
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5).collect();
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 104_729) % 1000) as f32 * 1e-3 - 0.5).collect();
        let b = PackedB::from_nk(&w, n, k);
        let mut out = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements(2 * (m * k * n) as u64));
        g.sample_size(20);
        g.bench_function(name, |bch| bch.iter(|| gemm(&a, k, m, &b, &mut out, n, &Epilogue::bias(None))));
    }
    g.finish();
}

/// The score decoder's training products at batch 32 (released size): forward `X W` (m 32),
/// backward `dY Wᵀ` (m 32) and `Xᵀ dY` (k 32); (name, m, k, n).
pub const TRAIN_SHAPES: [(&str, usize, usize, usize); 6] = [
    ("fwd_fc1", 32, 8192, 1024),
    ("fwd_box", 32, 512, 4096),
    ("fwd_trunk", 32, 1024, 1024),
    ("dx_fc1_box_half", 32, 1024, 4096),
    ("dw_fc1", 8192, 32, 1024),
    ("dw_box", 512, 32, 4096),
];

/// lastmeter's GEMM with the B panels packed inside the timed loop (training's weights change
/// every step), against the `gemm` crate on the row-major operands, as the training step uses it.
fn bench_train(c: &mut Criterion) {
    let mut g = c.benchmark_group("gemm_train");
    for (name, m, k, n) in TRAIN_SHAPES {
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5).collect();
        let w: Vec<f32> = (0..k * n).map(|i| ((i * 104_729) % 1000) as f32 * 1e-3 - 0.5).collect();
        let mut out = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements(2 * (m * k * n) as u64));
        g.sample_size(20);
        g.bench_function(format!("{name}_lastmeter_pack_and_gemm"), |bch| {
            bch.iter(|| {
                let b = PackedB::from_kn(&w, k, n, n);
                gemm(&a, k, m, &b, &mut out, n, &Epilogue::bias(None))
            })
        });
        g.bench_function(format!("{name}_gemm_crate"), |bch| {
            bch.iter(|| {
                // SAFETY: row-major operands of exactly these shapes; C does not alias them.
                unsafe {
                    gemm::gemm(
                        m, n, k, out.as_mut_ptr(), 1, n as isize, false, a.as_ptr(), 1, k as isize, w.as_ptr(), 1, n as isize, 1.0, 1.0, false, false,
                        false, gemm::Parallelism::Rayon(rayon::current_num_threads()),
                    )
                }
            })
        });
        g.bench_function(format!("{name}_gemm_crate_split_n"), |bch| {
            let t = rayon::current_num_threads();
            let cols = n.div_ceil(t).div_ceil(16) * 16;
            let (cp, ap, wp) = (out.as_mut_ptr() as usize, a.as_ptr() as usize, w.as_ptr() as usize);
            bch.iter(|| {
                use rayon::prelude::*;
                (0..n.div_ceil(cols)).into_par_iter().for_each(|i| {
                    let (j0, nn) = (i * cols, cols.min(n - i * cols));
                    // SAFETY: as above; each task writes its own columns of C.
                    unsafe {
                        gemm::gemm(
                            m, nn, k, (cp as *mut f32).add(j0), 1, n as isize, false, ap as *const f32, 1, k as isize, (wp as *const f32).add(j0), 1,
                            n as isize, 1.0, 1.0, false, false, false, gemm::Parallelism::None,
                        )
                    }
                })
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench, bench_train);
criterion_main!(benches);
