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

criterion_group!(benches, bench);
criterion_main!(benches);
