//! DINOv2 ViT-L/14-reg4 (the real config, random weights) on one 476x476 view, f32, CPU.
//!
//! Compare with `tools/bench_torch.py dinov2` on the same machine.

use burn::tensor::{Distribution, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use lastmeter::models::dinov2::{Dinov2Config, Dinov2Model};

fn bench(c: &mut Criterion) {
    let device = lastmeter::device::parse("cpu").unwrap();
    let model = Dinov2Model::random(Dinov2Config::vit_large_reg4(), 0, &device).unwrap();
    let x = Tensor::<4>::random([1, 3, 476, 476], Distribution::Normal(0.0, 1.0), &device);
    let mut g = c.benchmark_group("dinov2");
    g.sample_size(10);
    // One forward takes seconds: flat sampling runs 10 iterations, not the 55 of linear sampling.
    g.sampling_mode(criterion::SamplingMode::Flat);
    g.bench_function("vitl14_reg4_476_forward", |b| {
        b.iter(|| {
            let out = model.forward(x.clone()).unwrap();
            // Reading the result back forces the whole computation.
            out.last_hidden_state.into_data()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
