//! The timed cases of `lastmeter bench` and the criterion benches: each model
//! at its real size with seeded random weights on the inputs
//! `tools/bench_torch.py` gives PyTorch, and the warm control step on the
//! bundled photographs. One definition serves both timers, so the Rust and
//! PyTorch sides time the same work.

use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};

use crate::error::Result;
use crate::models::decoder::{DecoderConfig, ScoreDecoder};
use crate::models::dinov2::{Dinov2Config, Dinov2Model};
use crate::models::owlv2::{Owlv2Config, Owlv2ForObjectDetection, TextInput};
use crate::models::sam2::{Sam2Config, Sam2Model};
use crate::pipeline::{Models, Policy, PolicyConfig, ViewSet};

/// What is timed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Case {
    /// DINOv2 ViT-L/14-reg4, one 476x476 view.
    Dinov2,
    /// OWLv2-B/16 vision tower + heads at 960 (text embeddings computed once).
    Owlv2,
    /// OWLv2-B/16 text tower, one 16-token prompt.
    Owlv2Text,
    /// SAM2.1 Hiera-L image embeddings at 1024.
    Sam2Image,
    /// SAM2.1 prompt encoder + mask decoder, one box.
    Sam2Decoder,
    /// The score decoder at the released size, batch 1.
    Decoder,
    /// One control step with the goal cached: views -> action, pre- and post-processing included.
    Step,
    /// SAM2.1 video model, one tracked frame at 1024 with the memory bank full: image
    /// encoder, memory attention, SAM head (multimask), memory encoder.
    Sam2Track,
    /// The warm control step with `--segment track`, the memory bank full.
    StepTrack,
}

impl Case {
    /// Every case, in the comparison table's order.
    pub const ALL: [Case; 9] =
        [Case::Dinov2, Case::Owlv2, Case::Owlv2Text, Case::Sam2Image, Case::Sam2Decoder, Case::Decoder, Case::Step, Case::Sam2Track, Case::StepTrack];

    /// The name `tools/bench_torch.py` and the criterion benches use.
    pub fn name(self) -> &'static str {
        match self {
            Case::Dinov2 => "dinov2",
            Case::Owlv2 => "owlv2",
            Case::Owlv2Text => "owlv2_text",
            Case::Sam2Image => "sam2_image",
            Case::Sam2Decoder => "sam2_decoder",
            Case::Decoder => "decoder",
            Case::Step => "step",
            Case::Sam2Track => "sam2_track",
            Case::StepTrack => "step_track",
        }
    }
}

/// One iteration of a case; it reads its outputs back to the host, so the work is done when it
/// returns, and says whether they were all finite (an f16 overflow shows there, not as a speed-up).
pub type Run = Box<dyn FnMut() -> Result<bool>>;

/// Whether every value read back is finite.
fn finite<const D: usize>(t: Tensor<D>) -> bool {
    crate::checkpoint::to_host(t).ok().and_then(|h| h.to_f32()).is_some_and(|v| v.iter().all(|x| x.is_finite()))
}

/// `"a photo of a chair"` as CLIP tokenises it, padded to 16 (what the PyTorch side feeds).
pub fn chair_prompt() -> TextInput {
    let mut ids = vec![49406, 320, 1125, 539, 320, 4269, 49407];
    let mut mask = vec![1; ids.len()];
    ids.resize(16, 0);
    mask.resize(16, 0);
    TextInput { input_ids: ids, attention_mask: mask, rows: 1, len: 16 }
}

/// The bundled view sets (`goal`, `moved`), built into the binary.
pub fn bundled_views(set: &str) -> Result<ViewSet> {
    crate::pipeline::views::bundled(set)
}

/// Builds the case's models and inputs (seed 0), ready to run.
pub fn prepare(case: Case, device: &Device) -> Result<Run> {
    let d = device.clone();
    Ok(match case {
        Case::Dinov2 => {
            let model = Dinov2Model::random(Dinov2Config::vit_large_reg4(), 0, device)?;
            let x = Tensor::<4>::random([1, 3, 476, 476], Distribution::Normal(0.0, 1.0), device);
            Box::new(move || {
                Ok(finite(model.forward(x.clone())?.last_hidden_state))
            })
        }
        Case::Owlv2 | Case::Owlv2Text => {
            let model = Owlv2ForObjectDetection::random(Owlv2Config::base_patch16(), 0, device)?;
            let text = chair_prompt();
            if case == Case::Owlv2Text {
                return Ok(Box::new(move || Ok(finite(model.encode_text(&text)?.embeds))));
            }
            let queries = model.encode_text(&text)?;
            let x = Tensor::<4>::random([1, 3, 960, 960], Distribution::Normal(0.0, 1.0), device);
            Box::new(move || {
                let out = model.detect(x.clone(), &queries)?;
                Ok([finite(out.logits), finite(out.pred_boxes), finite(out.objectness_logits)].iter().all(|&f| f))
            })
        }
        Case::Sam2Image | Case::Sam2Decoder => {
            let model = Sam2Model::random(Sam2Config::hiera_large(), 0, device)?;
            let x = Tensor::<4>::random([1, 3, 1024, 1024], Distribution::Normal(0.0, 1.0), device);
            if case == Case::Sam2Image {
                return Ok(Box::new(move || {
                    let emb = model.image_embeddings(x.clone())?;
                    Ok([finite(emb.image), finite(emb.feat_s0), finite(emb.feat_s1)].iter().all(|&f| f))
                }));
            }
            let emb = model.image_embeddings(x)?;
            let boxes = [212.0f32, 310.5, 640.0, 902.0];
            Box::new(move || {
                let pred = model.predict(&emb, &boxes, 1)?;
                Ok(finite(pred.pred_masks) && finite(pred.iou_scores))
            })
        }
        Case::Decoder => {
            let model = ScoreDecoder::random(DecoderConfig::released(), 0, device)?;
            let emb = || Tensor::<4>::random([1, 1024, 16, 16], Distribution::Normal(0.0, 1.0), &d);
            let (cur_e, goal_e) = (emb(), emb());
            let boxes = |b: [f32; 4]| crate::models::decoder::boxes_to_device(b.to_vec(), 1, &d);
            let (cur_b, goal_b) = (boxes([612.0, 233.0, 801.0, 455.0]), boxes([580.0, 201.0, 790.0, 470.0]));
            Box::new(move || {
                Ok(finite(model.forward(cur_b.clone(), cur_e.clone(), goal_b.clone(), goal_e.clone())?.logits))
            })
        }
        Case::Sam2Track => {
            use crate::models::sam2::video::{Sam2VideoModel, VideoSession};
            let model = Sam2VideoModel::random(Sam2Config::hiera_large_video(), 0, device)?;
            let x = Tensor::<4>::random([1, 3, 1024, 1024], Distribution::Normal(0.0, 1.0), device);
            let emb = model.image.image_embeddings(x.clone())?;
            let mut session = VideoSession::new();
            // The bank at its steady size: the prompted frame plus the most recent frames and pointers.
            let v = model.memory.video_config();
            let fill = v.num_maskmem.max(v.max_object_pointers_in_encoder);
            for i in 0..fill {
                model.track_embedded(&mut session, &emb, (i == 0).then_some([212.0, 310.5, 640.0, 902.0]))?;
            }
            Box::new(move || {
                let mut s = session.clone();
                let out = model.track(&mut s, x.clone(), None)?;
                Ok(out.pred_masks.iter().all(|x| x.is_finite()))
            })
        }
        Case::StepTrack => {
            let config = PolicyConfig { segment: crate::pipeline::Segment::Track { redetect_every: 0 }, ..PolicyConfig::default() };
            let mut policy = Policy::new(Models::random_real(0, device)?, config);
            policy.set_goal(&bundled_views("goal")?, "chair")?;
            let current = bundled_views("moved")?;
            // Fill the bank (the first step detects and prompts), then time tracked steps on it.
            for _ in 0..7 {
                policy.step(&current)?;
            }
            let state = policy.track_state().clone();
            Box::new(move || {
                policy.set_track_state(state.clone());
                let out = policy.step(&current)?;
                if !out.current.tracked {
                    return Err(crate::error::Error::Input("bench step_track: the random SAM2 lost the target, so OWLv2 ran".into()));
                }
                Ok(out.logits.iter().flatten().all(|x| x.is_finite()))
            })
        }
        Case::Step => {
            let mut policy = Policy::new(Models::random_real(0, device)?, PolicyConfig::default());
            policy.set_goal(&bundled_views("goal")?, "chair")?;
            let current = bundled_views("moved")?;
            Box::new(move || Ok(policy.step(&current)?.logits.iter().flatten().all(|x| x.is_finite())))
        }
    })
}

/// Timings of one case.
#[derive(Debug, Clone)]
pub struct Report {
    /// The case.
    pub case: Case,
    /// Wall time of each timed run, ms.
    pub runs_ms: Vec<f64>,
    /// Building the models and inputs (random weights to the device), ms.
    pub prepare_ms: f64,
    /// Wall time of each untimed warm-up run, ms (on a GPU the first holds shader
    /// compilation and, in a `gpu` build, autotune).
    pub warmup_ms: Vec<f64>,
    /// Peak resident set of the process so far (`VmHWM`), bytes.
    pub peak_rss: Option<u64>,
    /// Whether every run's outputs were finite.
    pub finite: bool,
}

impl Report {
    /// The median run.
    pub fn median_ms(&self) -> f64 {
        let mut v = self.runs_ms.clone();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n == 0 {
            f64::NAN
        } else if n % 2 == 1 {
            v[n / 2]
        } else {
            (v[n / 2 - 1] + v[n / 2]) / 2.0
        }
    }

    /// As one JSON object.
    pub fn to_json(&self) -> serde_json::Value {
        let min = self.runs_ms.iter().copied().fold(f64::INFINITY, f64::min);
        serde_json::json!({
            "case": self.case.name(),
            "runs": self.runs_ms.len(),
            "median_ms": self.median_ms(),
            "min_ms": min,
            "runs_ms": self.runs_ms,
            "prepare_ms": self.prepare_ms,
            "warmup_ms": self.warmup_ms,
            "peak_rss_mb": self.peak_rss.map(|b| b as f64 / (1024.0 * 1024.0)),
            "threads": rayon::current_num_threads(),
            "finite": self.finite,
        })
    }
}

/// Prepares `case`, runs it `warmup` times untimed and `runs` times timed.
pub fn run(case: Case, device: &Device, runs: usize, warmup: usize) -> Result<Report> {
    Ok(run_alternating(&[case], device, runs, warmup)?.remove(0))
}

/// Prepares every case (all held at once), warms each up `warmup` times, then times them in
/// turn, `runs` rounds of one run each: the cases see the same minutes of a host whose speed
/// drifts, which cases run one after the other do not. `peak_rss` is the process's, all cases
/// loaded.
pub fn run_alternating(cases: &[Case], device: &Device, runs: usize, warmup: usize) -> Result<Vec<Report>> {
    let mut prepared = Vec::with_capacity(cases.len());
    for &case in cases {
        let t = Instant::now();
        let f = prepare(case, device)?;
        let report = Report { case, runs_ms: Vec::with_capacity(runs), prepare_ms: t.elapsed().as_secs_f64() * 1e3, warmup_ms: Vec::new(), peak_rss: None, finite: true };
        prepared.push((f, report));
    }
    let timed = |f: &mut Run, r: &mut Report| -> Result<f64> {
        let t = Instant::now();
        r.finite &= f()?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    for (f, r) in &mut prepared {
        for _ in 0..warmup {
            let ms = timed(f, r)?;
            r.warmup_ms.push(ms);
        }
    }
    for _ in 0..runs {
        for (f, r) in &mut prepared {
            let ms = timed(f, r)?;
            r.runs_ms.push(ms);
        }
    }
    let rss = peak_rss();
    Ok(prepared.into_iter().map(|(_, r)| Report { peak_rss: rss, ..r }).collect())
}

/// The process's peak resident set size (`VmHWM` of `/proc/self/status`), where Linux tells it.
pub fn peak_rss() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
