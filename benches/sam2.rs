//! SAM2.1 hiera-large (the real config, random weights), f32, CPU: the image
//! encoder on one 1024x1024 image, and the prompt encoder + mask decoder for one
//! box on precomputed image embeddings.
//!
//! Compare with `tools/bench_torch.py sam2_image` and `sam2_decoder` on the same machine.

use burn::tensor::{Distribution, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use lastmeter::models::sam2::{Sam2Config, Sam2Model};

fn bench(c: &mut Criterion) {
    let device = lastmeter::device::parse("cpu").unwrap();
    let model = Sam2Model::random(Sam2Config::hiera_large(), 0, &device).unwrap();
    let x = Tensor::<4>::random([1, 3, 1024, 1024], Distribution::Normal(0.0, 1.0), &device);
    let mut g = c.benchmark_group("sam2");
    g.sample_size(10);
    // One forward takes seconds: flat sampling runs 10 iterations, not the 55 of linear sampling.
    g.sampling_mode(criterion::SamplingMode::Flat);
    g.bench_function("hiera_large_1024_image_embeddings", |b| {
        b.iter(|| {
            let emb = model.image_embeddings(x.clone()).unwrap();
            // Reading the results back forces the whole computation.
            (emb.image.into_data(), emb.feat_s0.into_data(), emb.feat_s1.into_data())
        })
    });
    let emb = model.image_embeddings(x).unwrap();
    let boxes = [212.0f32, 310.5, 640.0, 902.0];
    g.bench_function("hiera_large_prompt_and_mask_decoder_1_box", |b| {
        b.iter(|| {
            let pred = model.predict(&emb, &boxes, 1).unwrap();
            (pred.pred_masks.into_data(), pred.iou_scores.into_data())
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
