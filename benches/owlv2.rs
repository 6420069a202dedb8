//! OWLv2 base-patch16 (the real config, random weights), f32, CPU: the vision tower + heads on one
//! 960x960 image, and the text tower on one 16-token prompt.
//!
//! Compare with `tools/bench_torch.py owlv2` on the same machine.

use burn::tensor::{Distribution, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use lastmeter::models::owlv2::{Owlv2Config, Owlv2ForObjectDetection, TextInput};

fn bench(c: &mut Criterion) {
    let device = lastmeter::device::parse("cpu").unwrap();
    let model = Owlv2ForObjectDetection::random(Owlv2Config::base_patch16(), 0, &device).unwrap();
    // "a photo of a chair" as CLIP tokenises it, padded to 16.
    let mut ids = vec![49406, 320, 1125, 539, 320, 4269, 49407];
    let mut mask = vec![1; ids.len()];
    ids.resize(16, 0);
    mask.resize(16, 0);
    let text = TextInput { input_ids: ids, attention_mask: mask, rows: 1, len: 16 };
    let queries = model.encode_text(&text).unwrap();
    let x = Tensor::<4>::random([1, 3, 960, 960], Distribution::Normal(0.0, 1.0), &device);
    let mut g = c.benchmark_group("owlv2");
    g.sample_size(10);
    // One forward takes seconds: flat sampling runs 10 iterations, not the 55 of linear sampling.
    g.sampling_mode(criterion::SamplingMode::Flat);
    g.bench_function("base16_960_vision_heads", |b| {
        b.iter(|| {
            let out = model.detect(x.clone(), &queries).unwrap();
            // Reading the results back forces the whole computation.
            (out.logits.into_data(), out.pred_boxes.into_data(), out.objectness_logits.into_data())
        })
    });
    g.bench_function("base16_text_one_prompt", |b| b.iter(|| model.encode_text(&text).unwrap().embeds.into_data()));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
