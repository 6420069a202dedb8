//! The score decoder at the released size (embed_dim 1024, pool 8, box_hidden
//! 512, hidden 1024; random weights), batch 1, f32, CPU.
//!
//! Compare with `tools/bench_torch.py decoder` on the same machine.

use burn::tensor::{Distribution, Tensor, TensorData};
use criterion::{Criterion, criterion_group, criterion_main};
use lastmeter::models::decoder::{DecoderConfig, ScoreDecoder};

fn bench(c: &mut Criterion) {
    let device = lastmeter::device::parse("cpu").unwrap();
    let model = ScoreDecoder::random(DecoderConfig::released(), 0, &device).unwrap();
    let emb = || Tensor::<4>::random([1, 1024, 16, 16], Distribution::Normal(0.0, 1.0), &device);
    let (cur_e, goal_e) = (emb(), emb());
    let cur_b = Tensor::<2>::from_data(TensorData::new(vec![612.0f32, 233.0, 801.0, 455.0], [1, 4]), &device);
    let goal_b = Tensor::<2>::from_data(TensorData::new(vec![580.0f32, 201.0, 790.0, 470.0], [1, 4]), &device);
    let mut g = c.benchmark_group("decoder");
    g.bench_function("released_b1_forward", |b| {
        b.iter(|| {
            let out = model.forward(cur_b.clone(), cur_e.clone(), goal_b.clone(), goal_e.clone()).unwrap();
            // Reading the result back forces the whole computation.
            out.logits.into_data()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
