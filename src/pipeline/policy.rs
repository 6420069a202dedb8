//! One control step end to end (docs/DESIGN.md (One control step)): four views, a goal and a prompt in,
//! an action out.
//!
//! [`Policy`] holds the four models of a weights directory (docs/DESIGN.md
//! layout). [`Policy::set_goal`] computes, once per goal, the prompt's text
//! embedding and the goal's detection, mask, box and object embedding;
//! [`Policy::step`] runs steps 1-7 on the current views only.
//!
//! One observation, as the released code computes it:
//! 1. panorama `[3, 640, 1920]` in `[0, 1]` ([`ViewSet`]);
//! 2. OWLv2 on the panorama (processor with `do_rescale=False`), sigmoid of the
//!    max logit > 0.2, the overlap filter, the best box ([`BoxChoice`]);
//! 3. only when something was detected: SAM2 on the float panorama with that
//!    box, single mask, logits > 0 at panorama size; the box becomes the mask's
//!    tight box;
//! 4. DINOv2 per view, bilinear 640x480 -> (34 x patch)², ImageNet
//!    normalisation, final-LayerNorm patch tokens;
//! 5. the object-centric embedding.
//!
//! Savings the reference leaves out, both exact: the goal is computed once,
//! and DINOv2 runs only on the views where the mask, resized to the feature
//! grid, has a cell (the embedding multiplies every other view's features by
//! zero). Each view is encoded on its own, so which views are skipped cannot
//! change the others' features.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::tensor::{Device, Tensor};
use serde_json::{Value, json};

use super::views::{NUM_VIEWS, PANORAMA_HEIGHT, PANORAMA_WIDTH, VIEW_HEIGHT, VIEW_WIDTH, ViewSet};
use super::{Action, AuxStop, AuxStopSignal, Episode, EpisodeStatus, Mask, ObjectEmbedding, PixelBox, object_embedding};
use crate::checkpoint::{to_device, to_host};
use crate::error::{Error, Result};
use crate::models::decoder::ScoreDecoder;
use crate::models::dinov2::Dinov2Model;
use crate::models::owlv2::processing::{self as owl_proc, Detection};
use crate::models::owlv2::{ClipTokenizer, Owlv2ForObjectDetection, TextEmbeds};
use crate::checkpoint::Checkpoint;
use crate::models::sam2::video::{Sam2Memory, Sam2VideoModel, VideoSession, validate_video};
use crate::models::sam2::{Sam2Config, Sam2Model};
use crate::models::sam2::processing::{IMAGE_MEAN, IMAGE_STD};
use crate::nn::interpolate::{Filter, resize};

/// DINOv2's input grid: 34 patches per side (476 x 476 at patch 14), whatever its training size.
pub const DINO_GRID: usize = 34;

/// Which detection becomes the box prompt.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BoxChoice {
    /// The highest score (the released code; the default).
    #[default]
    HighestScore,
    /// The highest IoU with the previous step's box, falling back to the highest
    /// score (the option the reference documents but does not implement).
    ClosestToPrevious,
}

/// What a step does when the target is not detected in the current views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OnLost {
    /// Act on what the decoder says about an all-zero box and embedding (the reference's
    /// behaviour; the default). The action then means little: the robot moves blind.
    #[default]
    Act,
    /// Stand still (the stop action) and end the episode as lost, not arrived: `done` with
    /// `lost`, so that an operator or the client decides what happens next.
    Stop,
}

/// How a step finds the target's mask.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Segment {
    /// OWLv2 then SAM2 on every step (the reference).
    #[default]
    Detect,
    /// OWLv2 and a SAM2.1 video prompt on the first step; later steps carry the
    /// mask through SAM2.1's video memory. OWLv2 runs again when the object score
    /// says the target is lost (on the same frame, which then becomes a new
    /// prompted frame), and every `redetect_every` steps when that is not 0.
    Track {
        /// Steps after a prompt before the next forced detection (0: only when lost).
        redetect_every: u32,
    },
}

/// [`Segment`]'s kind, as the command lines name it (`--segment`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SegmentMode {
    /// OWLv2 then SAM2 on every step (the reference).
    Detect,
    /// Detect once, then carry the mask through SAM2.1's video memory.
    Track,
}

impl Segment {
    /// From the command-line options (`redetect_every` counts only when tracking).
    pub fn new(mode: SegmentMode, redetect_every: u32) -> Self {
        match mode {
            SegmentMode::Detect => Segment::Detect,
            SegmentMode::Track => Segment::Track { redetect_every },
        }
    }
}

/// The rules around the models.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyConfig {
    /// Detection score threshold (0.2); detections must score above it.
    pub threshold: f32,
    /// How the box prompt is chosen.
    pub box_choice: BoxChoice,
    /// The auxiliary stop and its thresholds.
    pub aux_stop: AuxStop,
    /// Run DINOv2 only on views the mask touches (exact; on by default).
    pub skip_unmasked_views: bool,
    /// Consecutive stops that end an episode (2).
    pub stops_required: u32,
    /// What a step does when nothing is detected.
    pub on_lost: OnLost,
    /// Detect on every step, or track.
    pub segment: Segment,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            threshold: owl_proc::DEFAULT_THRESHOLD,
            box_choice: BoxChoice::default(),
            aux_stop: AuxStop::default(),
            skip_unmasked_views: true,
            stops_required: 2,
            on_lost: OnLost::Act,
            segment: Segment::Detect,
        }
    }
}

/// Wall times of named stages, in milliseconds, in the order they ran.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Timings(pub Vec<(String, f64)>);

impl Timings {
    /// Runs `f`, recording its wall time under `name`.
    pub fn time<T>(&mut self, name: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
        let t = Instant::now();
        let out = f()?;
        self.0.push((name.to_string(), t.elapsed().as_secs_f64() * 1e3));
        Ok(out)
    }

    /// Records a time measured elsewhere.
    pub fn push(&mut self, name: &str, ms: f64) {
        self.0.push((name.to_string(), ms));
    }

    /// A JSON object `{stage: ms}`.
    pub fn to_json(&self) -> Value {
        Value::Object(self.0.iter().map(|(k, v)| (k.clone(), json!(round3(*v)))).collect())
    }
}

fn round3(v: f64) -> f64 {
    (v * 1e3).round() / 1e3
}

/// The four models of a weights directory.
#[derive(Debug)]
pub struct Models {
    /// DINOv2 with registers.
    pub dinov2: Dinov2Model,
    /// OWLv2 detector.
    pub owlv2: Owlv2ForObjectDetection,
    /// Its CLIP tokenizer.
    pub tokenizer: ClipTokenizer,
    /// SAM2.1.
    pub sam2: Sam2Model,
    /// SAM2.1's video parts (memory encoder, memory attention, object pointers), for
    /// [`Segment::Track`]; `Err` says why the checkpoint has none.
    pub sam2_memory: std::result::Result<Sam2Memory, String>,
    /// Score decoder.
    pub decoder: ScoreDecoder,
}

impl Models {
    /// Checks that `weights` is a weights directory: `dinov2/`, `owlv2/`, `sam2/` and `decoder/`
    /// inside it (what is in them is checked when they load).
    pub fn check_dir(weights: &Path) -> Result<()> {
        if !weights.is_dir() {
            return Err(Error::io(
                weights,
                std::io::Error::new(std::io::ErrorKind::NotFound, "not a weights directory (dinov2/, owlv2/, sam2/, decoder/)"),
            ));
        }
        for name in ["dinov2", "owlv2", "sam2", "decoder"] {
            let p = weights.join(name);
            if !p.is_dir() {
                return Err(Error::io(&p, std::io::Error::new(std::io::ErrorKind::NotFound, format!("the weights directory has no {name}/ checkpoint"))));
            }
        }
        Ok(())
    }

    /// Loads `WEIGHTS/{dinov2,owlv2,sam2,decoder}` (docs/DESIGN.md); the tokenizer files sit in `WEIGHTS/owlv2/`.
    pub fn load(weights: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let weights = weights.as_ref();
        if !weights.is_dir() {
            return Err(Error::io(
                weights,
                std::io::Error::new(std::io::ErrorKind::NotFound, "not a weights directory (dinov2/, owlv2/, sam2/, decoder/)"),
            ));
        }
        let sub = |name: &str| -> Result<PathBuf> {
            let p = weights.join(name);
            if p.is_dir() {
                Ok(p)
            } else {
                Err(Error::io(&p, std::io::Error::new(std::io::ErrorKind::NotFound, format!("the weights directory has no {name}/ checkpoint"))))
            }
        };
        let (d, o, s, c) = (sub("dinov2")?, sub("owlv2")?, sub("sam2")?, sub("decoder")?);
        let dinov2 = Dinov2Model::from_checkpoint(&d, device)?;
        let owlv2 = Owlv2ForObjectDetection::from_checkpoint(&o, device)?;
        let tokenizer = ClipTokenizer::from_dir(&o, owlv2.config.text_config.max_position_embeddings)?;
        let (sam2, sam2_memory) = load_sam2(&s, device)?;
        let decoder = ScoreDecoder::from_checkpoint(&c, device)?;
        let models = Models { dinov2, owlv2, tokenizer, sam2, sam2_memory, decoder };
        models.check(&c.join("config.json"), &d.join("config.json"))?;
        Ok(models)
    }

    /// The real architectures (DINOv2 ViT-L/14-reg4, OWLv2 B/16 at 960, SAM2.1 Hiera-L, the
    /// released decoder size) on seeded random weights, with the CLIP tokenizer built into the
    /// binary: what `lastmeter demo` runs when no weights are installed. Its actions are meaningless.
    pub fn random_real(seed: u64, device: &Device) -> Result<Self> {
        use crate::models::decoder::DecoderConfig;
        use crate::models::dinov2::Dinov2Config;
        use crate::models::owlv2::Owlv2Config;
        let owlv2 = Owlv2ForObjectDetection::random(Owlv2Config::base_patch16(), seed.wrapping_add(1), device)?;
        let tokenizer = builtin_tokenizer(owlv2.config.text_config.max_position_embeddings)?;
        let sam2 = Sam2VideoModel::random(Sam2Config::hiera_large_video(), seed.wrapping_add(2), device)?;
        let models = Models {
            dinov2: Dinov2Model::random(Dinov2Config::vit_large_reg4(), seed, device)?,
            owlv2,
            tokenizer,
            sam2: sam2.image,
            sam2_memory: Ok(sam2.memory),
            decoder: ScoreDecoder::random(DecoderConfig::released(), seed.wrapping_add(3), device)?,
        };
        models.check(Path::new("<random decoder>"), Path::new("<random dinov2>"))?;
        Ok(models)
    }

    /// Checks that the models fit together; the paths name the configs in errors.
    pub fn check(&self, decoder_config: &Path, dinov2_config: &Path) -> Result<()> {
        let (e, h) = (self.decoder.config.embed_dim, self.dinov2.config.hidden_size);
        if e != h {
            return Err(Error::config(
                decoder_config,
                "embed_dim",
                format!("is {e}, but the DINOv2 checkpoint ({}) has hidden_size {h}", dinov2_config.display()),
            ));
        }
        Ok(())
    }
}

/// Loads `WEIGHTS/sam2`: the image model, and the video parts when the checkpoint is a
/// `sam2_video` one that the video model can run (else why not, for [`Segment::Track`]).
fn load_sam2(dir: &Path, device: &Device) -> Result<(Sam2Model, std::result::Result<Sam2Memory, String>)> {
    let ckpt = Checkpoint::open(dir)?;
    let config = ckpt.validated_config(Sam2Config::validate)?;
    let config_path = dir.join("config.json");
    if let Err(e) = validate_video(&config, &config_path) {
        let sam2 = ckpt.weights(device)?.build(|w| Sam2Model::load(w, config))?;
        return Ok((sam2, Err(e.to_string())));
    }
    let m = ckpt.weights(device)?.build(|w| Sam2VideoModel::load(w, config))?;
    Ok((m.image, Ok(m.memory)))
}

/// The CLIP BPE vocabulary and OWLv2's tokenizer config, built into the binary (gzipped, 0.5 MB)
/// so that `lastmeter demo` runs with nothing installed. The same files as the tokenizer fixture.
pub fn builtin_tokenizer(max_length: usize) -> Result<ClipTokenizer> {
    use crate::models::owlv2::tokenizer::SpecialTokens;
    use std::io::Read;
    const VOCAB: &[u8] = include_bytes!("../../tests/fixtures/owlv2/tokenizer/vocab.json.gz");
    const MERGES: &[u8] = include_bytes!("../../tests/fixtures/owlv2/tokenizer/merges.txt.gz");
    let gunzip = |b: &[u8]| -> Result<String> {
        let mut s = String::new();
        flate2::read::GzDecoder::new(b).read_to_string(&mut s).map_err(|e| Error::Input(format!("built-in tokenizer: {e}")))?;
        Ok(s)
    };
    // OWLv2's tokenizer_config.json: CLIP's tokens, with "!" as the padding token.
    let special = SpecialTokens { pad: "!".into(), model_max_length: Some(max_length), ..SpecialTokens::default() };
    ClipTokenizer::from_vocab_merges(&gunzip(VOCAB)?, &gunzip(MERGES)?, special, max_length, Path::new("<built-in CLIP tokenizer>"))
}

/// The prompt as the pipeline uses it: trimmed, with a final "." added when
/// missing (the reference's `get_goal_condition.py`). An empty prompt is an error.
pub fn normalize_prompt(prompt: &str) -> Result<String> {
    let p = prompt.trim();
    if p.is_empty() {
        return Err(Error::Input("the prompt is empty: name the target object, e.g. \"chair\"".into()));
    }
    Ok(if p.ends_with('.') { p.to_string() } else { format!("{p}.") })
}

/// What one observation (goal or current) gave.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Detections above the threshold, before the overlap filter.
    pub detections: usize,
    /// Detections left by the overlap filter.
    pub kept: usize,
    /// The chosen detection (box in panorama pixels), `None` when nothing was detected.
    pub detection: Option<Detection>,
    /// The mask at panorama size (empty when nothing was detected).
    pub mask: Mask,
    /// Object-centric embedding `[D, 16, 16]` and the mask's tight boxes.
    pub object: ObjectEmbedding,
    /// Which views DINOv2 ran on.
    pub views_encoded: [bool; NUM_VIEWS],
    /// The mask came from SAM2.1's video memory, not from a detection on this step.
    pub tracked: bool,
    /// Stage times.
    pub timings: Timings,
}

impl Observation {
    /// The tight box of the mask in panorama pixels, `None` when empty.
    pub fn panorama_box(&self) -> Option<PixelBox> {
        self.object.panorama_box
    }

    /// `[x1, y1, x2, y2]`, zeros when nothing was detected (the decoder's and JSON's form).
    pub fn box_or_zeros(&self) -> [f32; 4] {
        self.object.box_input()
    }
}

/// A goal: the prompt, its text embedding and the goal observation.
#[derive(Debug, Clone)]
pub struct Goal {
    /// The prompt as used ([`normalize_prompt`]).
    pub prompt: String,
    text: TextEmbeds,
    /// Steps 1-5 on the goal views.
    pub observation: Observation,
    /// Stage times (text embedding, then the observation's).
    pub timings: Timings,
}

/// The result of one control step.
#[derive(Debug, Clone)]
pub struct StepOutcome {
    /// The action to execute (after the auxiliary stop).
    pub action: Action,
    /// The decoder's argmax per head, before the auxiliary stop.
    pub classes: Action,
    /// Decoder logits, rows x, y, theta.
    pub logits: [[f32; 3]; 3],
    /// Steps 1-5 on the current views.
    pub current: Observation,
    /// The goal box it was compared with (zeros when none).
    pub goal_box: [f32; 4],
    /// What the auxiliary stop measured and decided.
    pub aux: AuxStopSignal,
    /// The episode after this step (done after `stops_required` consecutive stops).
    pub episode: EpisodeStatus,
    /// Consecutive stops up to and including this step.
    pub consecutive_stops: u32,
    /// Index of this step in the episode (0-based).
    pub step: u32,
    /// Stage times of this step.
    pub timings: Timings,
    /// Under [`Segment::Track`], the video memory after this step.
    pub tracking: Option<TrackingSummary>,
}

/// The size of the target's video memory after a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrackingSummary {
    /// Frames that entered the session.
    pub frames: usize,
    /// Frames whose memory is held (conditioning frames and those within reach).
    pub held: usize,
    /// Bytes of tensor data held.
    pub memory_bytes: usize,
    /// Steps since the last prompted frame.
    pub since_prompt: u32,
}

impl StepOutcome {
    /// Whether the action is the stop action.
    pub fn stop(&self) -> bool {
        self.action.is_stop()
    }

    /// Whether the auxiliary stop fired (it then sets the action to stop, as the reference does,
    /// whatever the decoder said).
    pub fn aux_stop(&self) -> bool {
        self.aux.fires
    }

    /// The `lastmeter step` JSON object (docs/DESIGN.md fields, then extras).
    pub fn to_json(&self) -> Value {
        let [sx, sy, st] = self.action.signs();
        let det = |d: &Option<Detection>| d.map_or(Value::Null, |d| json!({"score": d.score, "box": d.bbox}));
        json!({
            "action": {"x": sx, "y": sy, "theta": st},
            "classes": self.classes.classes(),
            "logits": self.logits,
            "box": box_json(self.current.box_or_zeros()),
            "goal_box": box_json(self.goal_box),
            "iou": self.aux.iou,
            "com_dx": self.aux.com_dx,
            "aux_stop": self.aux_stop(),
            "stop": self.stop(),
            "timings_ms": self.timings.to_json(),
            "detection": det(&self.current.detection),
            "detections": self.current.detections,
            "mask_pixels": self.current.mask.count(),
            "views_encoded": self.current.views_encoded,
            "tracked": self.current.tracked,
            "tracking": self.tracking.map_or(Value::Null, |t| json!({
                "frames": t.frames, "held": t.held, "memory_bytes": t.memory_bytes, "since_prompt": t.since_prompt,
            })),
            "done": self.episode.is_done(),
            "lost": self.episode == EpisodeStatus::Lost,
            "consecutive_stops": self.consecutive_stops,
            "step": self.step,
        })
    }
}

/// A box as integers when it holds pixel indices (always, for mask boxes).
fn box_json(b: [f32; 4]) -> Value {
    json!(b.map(|v| v as i64))
}

/// The policy: models, rules, the current goal and the episode state.
#[derive(Debug)]
pub struct Policy {
    models: Models,
    /// The rules around the models.
    pub config: PolicyConfig,
    goal: Option<Goal>,
    previous_box: Option<[f32; 4]>,
    episode: Episode,
    steps: u32,
    track: TrackState,
}

/// What [`Segment::Track`] carries from step to step.
#[derive(Debug, Clone, Default)]
pub struct TrackState {
    /// The target's video memory.
    pub session: VideoSession,
    /// Steps since the last prompted (detected) frame.
    pub since_prompt: u32,
}

impl Policy {
    /// Loads the models of a weights directory.
    pub fn load(weights: impl AsRef<Path>, device: &Device, config: PolicyConfig) -> Result<Self> {
        Ok(Self::new(Models::load(weights, device)?, config))
    }

    /// A policy around loaded models.
    pub fn new(models: Models, config: PolicyConfig) -> Self {
        Policy { models, config, goal: None, previous_box: None, episode: Episode::new(config.stops_required, None), steps: 0, track: TrackState::default() }
    }

    /// The models.
    pub fn models(&self) -> &Models {
        &self.models
    }

    /// The current goal, if set.
    pub fn goal(&self) -> Option<&Goal> {
        self.goal.as_ref()
    }

    /// The box the last step found (the tight mask box; `None` before a step or when nothing was detected).
    pub fn previous_box(&self) -> Option<[f32; 4]> {
        self.previous_box
    }

    /// Sets the box [`BoxChoice::ClosestToPrevious`] compares with on the next step.
    pub fn set_previous_box(&mut self, b: Option<[f32; 4]>) {
        self.previous_box = b;
    }

    /// Starts a new episode with the same goal: stop counter and previous box cleared.
    pub fn reset(&mut self) {
        self.episode = Episode::new(self.config.stops_required, None);
        self.previous_box = None;
        self.steps = 0;
        self.track = TrackState::default();
    }

    /// The tracking state ([`Segment::Track`]): the video memory and the steps since the last prompt.
    pub fn track_state(&self) -> &TrackState {
        &self.track
    }

    /// Replaces the tracking state (e.g. one saved by `lastmeter step --state`).
    pub fn set_track_state(&mut self, state: TrackState) {
        self.track = state;
    }

    /// Computes the goal once (text embedding of the prompt, goal detection, mask,
    /// box and object embedding) and starts a new episode.
    pub fn set_goal(&mut self, views: &ViewSet, prompt: &str) -> Result<&Goal> {
        self.set_goal_inner(views, prompt, None)
    }

    /// [`Policy::set_goal`] with the target's mask given (e.g. a simulator's ground truth)
    /// instead of detected and segmented: the detection becomes the mask's tight box
    /// (score 1), nothing when the mask is empty; DINOv2 and the object embedding run as usual.
    pub fn set_goal_with_mask(&mut self, views: &ViewSet, prompt: &str, mask: &Mask) -> Result<&Goal> {
        self.set_goal_inner(views, prompt, Some(mask))
    }

    fn set_goal_inner(&mut self, views: &ViewSet, prompt: &str, given: Option<&Mask>) -> Result<&Goal> {
        let prompt = normalize_prompt(prompt)?;
        let mut timings = Timings::default();
        let text = timings.time("text", || {
            let input = self.models.tokenizer.encode(&[prompt.as_str()])?;
            self.models.owlv2.encode_text(&input)
        })?;
        let observation = self.observe_inner(views, &text, None, given)?;
        timings.0.extend(observation.timings.0.iter().cloned());
        self.goal = Some(Goal { prompt, text, observation, timings });
        self.reset();
        Ok(self.goal.as_ref().expect("just set"))
    }

    /// One control step on the current views (steps 1-7), updating the episode state.
    pub fn step(&mut self, views: &ViewSet) -> Result<StepOutcome> {
        self.step_inner(views, None)
    }

    /// [`Policy::step`] with the target's mask given instead of detected and segmented
    /// (see [`Policy::set_goal_with_mask`]); everything after segmentation is unchanged.
    pub fn step_with_mask(&mut self, views: &ViewSet, mask: &Mask) -> Result<StepOutcome> {
        self.step_inner(views, Some(mask))
    }

    fn step_inner(&mut self, views: &ViewSet, given: Option<&Mask>) -> Result<StepOutcome> {
        let goal = self.goal.as_ref().ok_or_else(|| Error::Input("step before set_goal: no goal is set".into()))?;
        let previous = match self.config.box_choice {
            BoxChoice::ClosestToPrevious => self.previous_box,
            BoxChoice::HighestScore => None,
        };
        let mut track = std::mem::take(&mut self.track);
        let observed = self.observe_with(views, &goal.text, previous, given, Some(&mut track));
        self.track = track;
        let current = observed?;
        let mut timings = current.timings.clone();
        let goal_box = goal.observation.box_or_zeros();
        let d = &self.models.decoder;
        let device = self.models.dinov2.device().clone();
        let logits = timings.time("decoder", || {
            let boxes = |b: [f32; 4]| crate::models::decoder::boxes_to_device(b.to_vec(), 1, &device);
            let emb = |o: &ObjectEmbedding| {
                let [c, h, w] = o.embedding.dims();
                o.embedding.clone().reshape([1, c, h, w])
            };
            let out = d.forward(boxes(current.box_or_zeros()), emb(&current.object), boxes(goal_box), emb(&goal.observation.object))?;
            let l = to_host(out.logits)?.to_f32().expect("f32");
            Ok([[l[0], l[1], l[2]], [l[3], l[4], l[5]], [l[6], l[7], l[8]]])
        })?;
        if let Some(v) = logits.as_flattened().iter().find(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "the score decoder's logits hold {v} ({logits:?}): the weights or the embeddings are not finite; no action is given"
            )));
        }
        let classes = Action::from_logits(&logits);
        let aux = self.config.aux_stop.evaluate(current.panorama_box(), goal.observation.panorama_box(), &current.mask, &goal.observation.mask)?;
        let lost = current.detection.is_none() && self.config.on_lost == OnLost::Stop;
        let action = if lost { Action::STOP } else { self.config.aux_stop.apply(classes, &aux) };
        let episode = if lost { self.episode.lose() } else { self.episode.observe(action, std::time::Duration::ZERO) };
        self.previous_box = current.panorama_box().map(PixelBox::to_f32);
        let step = self.steps;
        self.steps += 1;
        let tracking = matches!(self.config.segment, Segment::Track { .. }).then(|| TrackingSummary {
            frames: self.track.session.frames(),
            held: self.track.session.held().count(),
            memory_bytes: self.track.session.memory_bytes(),
            since_prompt: self.track.since_prompt,
        });
        Ok(StepOutcome {
            action,
            classes,
            logits,
            goal_box,
            aux,
            episode,
            consecutive_stops: self.episode.consecutive_stops(),
            step,
            current,
            timings,
            tracking,
        })
    }

    /// Steps 1-5 on one view set with the prompt's text embedding; `previous`
    /// is the box [`BoxChoice::ClosestToPrevious`] compares with.
    pub fn observe(&self, views: &ViewSet, text: &TextEmbeds, previous: Option<[f32; 4]>) -> Result<Observation> {
        self.observe_inner(views, text, previous, None)
    }

    /// [`Policy::observe`], or with `given` the mask taken as it is in place of
    /// detection and segmentation (the simulator's ground-truth perception).
    fn observe_inner(&self, views: &ViewSet, text: &TextEmbeds, previous: Option<[f32; 4]>, given: Option<&Mask>) -> Result<Observation> {
        self.observe_with(views, text, previous, given, None)
    }

    /// [`Self::observe_inner`]; with `track` (a current observation under [`Segment::Track`])
    /// the mask comes from, and goes into, the target's video memory.
    fn observe_with(&self, views: &ViewSet, text: &TextEmbeds, previous: Option<[f32; 4]>, given: Option<&Mask>, track: Option<&mut TrackState>) -> Result<Observation> {
        let m = &self.models;
        let mut timings = Timings::default();
        let (ph, pw) = (PANORAMA_HEIGHT, PANORAMA_WIDTH);
        if let Some(mask) = given {
            if (mask.height(), mask.width()) != (ph, pw) {
                return Err(Error::Input(format!("given mask is {}x{}, expected the panorama's {ph}x{pw}", mask.height(), mask.width())));
            }
            let detection = mask.tight_box().map(|b| Detection { score: 1.0, label: 0, bbox: b.to_f32(), index: 0 });
            let n = usize::from(detection.is_some());
            let mask = mask.clone();
            let (features, views_encoded) = timings.time("features", || self.features(views, &mask))?;
            let object = timings.time("object_embedding", || object_embedding(features, &mask))?;
            return Ok(Observation { detections: n, kept: n, detection, mask, object, views_encoded, timings, tracked: false });
        }
        let panorama = views.panorama_chw();
        if let (Segment::Track { redetect_every }, Some(track)) = (self.config.segment, track) {
            let memory = m.sam2_memory.as_ref().map_err(|why| Error::Input(format!("--segment track: the SAM2 checkpoint has no usable video model: {why}")))?;
            // "detect" is OWLv2 when it ran; "segment" the rest (the image side, memory, mask).
            let start = Instant::now();
            let mut detect_ms = None;
            let segmented = (|| {
                let sam2 = &m.sam2;
                let s = sam2.input_size();
                let px = to_device(crate::models::sam2::processing::preprocess_chw(&panorama, ph, pw, s)?, [1, 3, s, s], sam2.device());
                let emb = sam2.image_embeddings(px)?;
                let to_mask = |f: &crate::models::sam2::video::TrackedFrame| {
                    Mask::new(ph, pw, crate::models::sam2::processing::postprocess_masks(&f.pred_masks, 1, f.mask_hw, (ph, pw)))
                };
                let due = !track.session.has_prompt() || (redetect_every > 0 && track.since_prompt >= redetect_every);
                // A tracked frame goes into the memory only when it keeps the target; a lost
                // one is replaced by a prompted frame when the detector finds the target again.
                let mut lost = None;
                if !due {
                    let mut trial = track.session.clone();
                    let out = memory.track_embedded(sam2, &mut trial, &emb, None)?;
                    let mask = to_mask(&out)?;
                    if out.object_present() {
                        track.session = trial;
                        track.since_prompt += 1;
                        let score = 1.0 / (1.0 + (-out.object_score_logit).exp());
                        let detection = mask.tight_box().map(|b| Detection { score, label: 0, bbox: b.to_f32(), index: 0 });
                        return Ok((0, 0, detection, mask, true));
                    }
                    lost = Some(trial);
                }
                let t = Instant::now();
                let (detections, kept, detection) = self.detect(&panorama, text, previous)?;
                detect_ms = Some(t.elapsed().as_secs_f64() * 1e3);
                match &detection {
                    Some(d) => {
                        let b = crate::models::sam2::processing::scale_boxes(&d.bbox, (ph, pw), s);
                        let out = memory.track_embedded(sam2, &mut track.session, &emb, Some([b[0], b[1], b[2], b[3]]))?;
                        track.since_prompt = 1;
                        Ok((detections, kept, detection, to_mask(&out)?, false))
                    }
                    None => {
                        if let Some(trial) = lost {
                            track.session = trial;
                            track.since_prompt += 1;
                        }
                        Ok((detections, kept, None, Mask::empty(ph, pw), false))
                    }
                }
            })();
            let total = start.elapsed().as_secs_f64() * 1e3;
            if let Some(d) = detect_ms {
                timings.push("detect", d);
            }
            timings.push("segment", total - detect_ms.unwrap_or(0.0));
            let (detections, kept, detection, mask, tracked) = segmented?;
            let (features, views_encoded) = timings.time("features", || self.features(views, &mask))?;
            let object = timings.time("object_embedding", || object_embedding(features, &mask))?;
            return Ok(Observation { detections, kept, detection, mask, object, views_encoded, timings, tracked });
        }

        let (detections, kept, detection) = timings.time("detect", || self.detect(&panorama, text, previous))?;

        let mask = timings.time("segment", || match &detection {
            None => Ok(Mask::empty(ph, pw)),
            Some(d) => {
                let out = m.sam2.segment_chw(&panorama, (ph, pw), &d.bbox)?;
                Mask::new(ph, pw, out.masks)
            }
        })?;

        let (features, views_encoded) = timings.time("features", || self.features(views, &mask))?;
        let object = timings.time("object_embedding", || object_embedding(features, &mask))?;
        Ok(Observation { detections, kept, detection, mask, object, views_encoded, timings, tracked: false })
    }

    /// Step 2: OWLv2 on the panorama -> (detections above the threshold, kept by the overlap filter, the chosen one).
    fn detect(&self, panorama: &[f32], text: &TextEmbeds, previous: Option<[f32; 4]>) -> Result<(usize, usize, Option<Detection>)> {
        let m = &self.models;
        let (ph, pw) = (PANORAMA_HEIGHT, PANORAMA_WIDTH);
        let s = m.owlv2.config.vision_config.image_size;
        let px = owl_proc::preprocess_chw(panorama, ph, pw, s)?;
        let out = m.owlv2.detect(to_device(px, [1, 3, s, s], m.owlv2.device()), text)?;
        let q = text.rows();
        let logits = to_host(out.logits)?.to_f32().expect("f32");
        let boxes = to_host(out.pred_boxes)?.to_f32().expect("f32");
        let dets = owl_proc::postprocess(&logits, &boxes, q, (ph, pw), self.config.threshold)?;
        let kept = owl_proc::filter_overlaps(&dets);
        let chosen = owl_proc::choose(&dets, &kept, previous.as_ref()).map(|i| dets[i]);
        Ok((dets.len(), kept.len(), chosen))
    }

    /// Which views the mask touches on the feature grid (`DINO_GRID` rows, `4 x DINO_GRID` columns).
    pub fn views_touched(mask: &Mask) -> [bool; NUM_VIEWS] {
        let grid = mask.resize_nearest(DINO_GRID, NUM_VIEWS * DINO_GRID);
        let mut touched = [false; NUM_VIEWS];
        for y in 0..DINO_GRID {
            for x in 0..NUM_VIEWS * DINO_GRID {
                if grid.get(y, x) {
                    touched[x / DINO_GRID] = true;
                }
            }
        }
        touched
    }

    /// Panorama features `[D, 34, 136]`: DINOv2 on each needed view, zeros for the others.
    fn features(&self, views: &ViewSet, mask: &Mask) -> Result<(Tensor<3>, [bool; NUM_VIEWS])> {
        let dino = &self.models.dinov2;
        let device = dino.device();
        let d = dino.config.hidden_size;
        let needed = if self.config.skip_unmasked_views { Self::views_touched(mask) } else { [true; NUM_VIEWS] };
        let (p, _) = dino.config.patch_size.hw();
        let side = DINO_GRID * p;
        let mut per_view = Vec::with_capacity(NUM_VIEWS);
        for (v, &need) in needed.iter().enumerate() {
            if !need {
                per_view.push(Tensor::zeros([d, DINO_GRID, DINO_GRID], device));
                continue;
            }
            let px = dino_pixels(&views.view_chw(v), side);
            let f = dino.patch_features(to_device(px, [1, 3, side, side], device))?;
            let [_, fd, gh, gw] = f.dims();
            if (gh, gw) != (DINO_GRID, DINO_GRID) {
                return Err(Error::Input(format!("dinov2: a {side}x{side} view gave a {gh}x{gw} grid, expected {DINO_GRID}x{DINO_GRID}")));
            }
            per_view.push(f.reshape([fd, gh, gw]));
        }
        Ok((Tensor::cat(per_view, 2), needed))
    }
}

/// DINOv2 input of one `[3, 640, 480]` view in `[0, 1]`: bilinear (align_corners=False, no
/// antialias) to `side x side`, then ImageNet mean/std (the reference's `resize_and_normalize_tensor`).
pub fn dino_pixels(view_chw: &[f32], side: usize) -> Vec<f32> {
    let mut px = resize(view_chw, 3, (VIEW_HEIGHT, VIEW_WIDTH), (side, side), Filter::Bilinear);
    let plane = side * side;
    for c in 0..3 {
        for v in &mut px[c * plane..(c + 1) * plane] {
            *v = (*v - IMAGE_MEAN[c]) / IMAGE_STD[c];
        }
    }
    px
}
