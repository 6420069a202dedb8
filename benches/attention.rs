//! The CPU attention kernel of `nn::cpu` on the models' shapes, in GFLOP/s
//! (criterion's throughput: `4 nq nk hd` per head, the two matrix products;
//! the softmax is not counted), f32, every core, q/k/v read in place from a
//! fused `[B, N, 3D]` projection as the models do. The PyTorch side on the same
//! machine is `tools/bench_torch.py attention` (SDPA on `[B, H, N, hd]`).

use std::mem::MaybeUninit;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use lastmeter::nn::cpu::attention::{Heads, Shape, attention};

/// (name, batch, heads, tokens, head_dim): DINOv2-L at 476, OWLv2-B/16 at 960,
/// Hiera-L's global blocks (64 x 64 tokens) and its first stage's 8 x 8 windows.
pub const SHAPES: [(&str, usize, usize, usize, usize); 4] =
    [("dinov2", 1, 16, 1161, 64), ("owlv2", 1, 12, 3601, 64), ("sam2_global", 1, 8, 4096, 72), ("sam2_window", 1024, 2, 64, 72)];

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("attention");
    for (name, batch, heads, n, hd) in SHAPES {
        let d = heads * hd;
        let qkv: Vec<f32> = (0..batch * n * 3 * d).map(|i| ((i * 7919) % 1000) as f32 * 2e-3 - 1.0).collect();
        let mut out = vec![MaybeUninit::new(0.0f32); batch * n * d];
        let s = Shape::new(batch, heads, n, n, hd);
        let h = |c: usize| Heads::packed(&qkv, n, 3 * d, c * d, hd);
        g.throughput(Throughput::Elements(4 * (batch * heads * n * n * hd) as u64));
        g.sample_size(10);
        g.bench_function(name, |b| b.iter(|| attention(s, h(0), h(1), h(2), None, 1.0 / (hd as f32).sqrt(), &mut out)));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
