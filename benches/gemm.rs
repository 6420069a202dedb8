//! The packed-weight GEMM of `nn::cpu` on the shapes of a ViT-L block (DINOv2 at
//! 476: 1161 tokens, width 1024), in GFLOP/s (criterion's throughput, counting one
//! multiply-add as two), f32, every core. The PyTorch side on the same machine:
//!
//!     python -c "import torch,time; a=torch.randn(1161,1024); b=torch.randn(1024,4096); \
//!       [a@b for _ in range(3)]; t=time.perf_counter(); [a@b for _ in range(10)]; \
//!       print(2*1161*1024*4096*10/(time.perf_counter()-t)/1e9, 'GFLOP/s')"

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use lastmeter::nn::cpu::gemm::{Epilogue, PackedB, gemm};

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("gemm");
    // (m, k, n): MLP up (fc1), MLP down (fc2), the qkv projection.
    for (m, k, n) in [(1161, 1024, 4096), (1161, 4096, 1024), (1161, 1024, 3072)] {
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5).collect();
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 104_729) % 1000) as f32 * 1e-3 - 0.5).collect();
        let b = PackedB::from_nk(&w, n, k);
        let mut out = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements(2 * (m * k * n) as u64));
        g.sample_size(20);
        g.bench_function(format!("m{m}_k{k}_n{n}"), |bch| bch.iter(|| gemm(&a, k, m, &b, &mut out, n, &Epilogue::bias(None))));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
