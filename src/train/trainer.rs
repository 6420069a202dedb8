//! The training loop of the reference's `train_single_step.py`, resumable bit for bit.
//!
//! Per epoch: batches of the sample list (in order, or a seeded permutation of
//! it), each a forward, the cross-entropy, backward and one Adam step; the
//! epoch's loss is the f32 sum of the batch losses divided by the number of
//! batches (as the reference accumulates it), its accuracy the percentage of
//! samples with all 3 heads right (predictions from the logits the step's
//! forward computed, before the update). Then `ReduceLROnPlateau.step(accuracy)`;
//! every `val_every`-th epoch and the last: validation accuracy and a decoder
//! checkpoint `RUN/weights/E/`, and the resumable state `RUN/state.safetensors`.
//!
//! The state holds the parameters, Adam's moments and step, the learning rate,
//! the scheduler, the position in the epoch (batch, running loss, counts) and
//! the metrics so far; the shuffle of epoch `e` is a function of (seed, e), so
//! there is no generator state to carry. A resumed run therefore repeats
//! exactly the arithmetic of an uninterrupted one. Ctrl-C (SIGINT) stops after
//! the current batch and writes that state.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::tensor::{Device, Tensor};

pub use super::metrics::{Counts, METRICS_HEADER, MetricsRow, metrics_csv, read_metrics};

use super::adam::Adam;
use super::data::{Batch, Prepared};
use super::emb::{self, EmbDir, Sample};
use super::model::{self, Params};
use super::plot;
use super::scheduler::ReduceLrOnPlateau;
use super::state::{STATE_FILE, StateMeta, load_state, same_path, save_state};
use super::step::HostStep;
use crate::checkpoint::to_host;
use crate::error::{Error, Result};
use crate::models::decoder::DecoderConfig;
use crate::nn::cpu::thin;
use crate::output::write_atomic;
use crate::progress::{bar, say};

/// What `lastmeter train` was asked to do.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Training datasets (EMB directories), concatenated in this order.
    pub datasets: Vec<PathBuf>,
    /// Validation dataset.
    pub val: PathBuf,
    /// Run directory.
    pub out: PathBuf,
    /// Epochs in all (a resumed run may extend them).
    pub epochs: u32,
    /// Batch size.
    pub batch_size: usize,
    /// Initial learning rate.
    pub lr: f64,
    /// Seed of the shuffle and of the initial weights.
    pub seed: u64,
    /// Shuffle each epoch (otherwise the sample order).
    pub shuffle: bool,
    /// Start from this decoder checkpoint.
    pub init: Option<PathBuf>,
    /// Continue the run in `out`.
    pub resume: bool,
    /// Architecture of a fresh decoder (embed_dim is taken from the data).
    pub pool_size: usize,
    /// Hidden width of the box MLP of a fresh decoder.
    pub box_hidden: usize,
    /// Trunk width of a fresh decoder.
    pub hidden: usize,
    /// Validate and checkpoint every this many epochs (and after the last).
    pub val_every: u32,
    /// Validation batch size (the reference's 16; it changes no result).
    pub val_batch_size: usize,
    /// Stop as Ctrl-C would after this many batches of this invocation (tests of `--resume`).
    pub interrupt_after: Option<u64>,
    /// Draw progress bars (on a terminal).
    pub progress: bool,
}

impl TrainOptions {
    /// The reference's settings for `datasets`, `val`, `out`.
    pub fn new(datasets: Vec<PathBuf>, val: PathBuf, out: PathBuf) -> Self {
        let r = DecoderConfig::released();
        TrainOptions {
            datasets,
            val,
            out,
            epochs: 1000,
            batch_size: 32,
            lr: 1e-4,
            seed: 0,
            shuffle: true,
            init: None,
            resume: false,
            pool_size: r.pool_size,
            box_hidden: r.box_hidden,
            hidden: r.hidden,
            val_every: 10,
            val_batch_size: 16,
            interrupt_after: None,
            progress: true,
        }
    }
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum TrainEnd {
    /// All epochs done.
    Finished,
    /// Stopped by Ctrl-C (or `interrupt_after`) with a resumable state written.
    Interrupted {
        /// Epoch (1-based) in progress.
        epoch: u32,
        /// Batches of it done.
        batch: u64,
    },
}

/// The result of [`train`].
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// How it ended.
    pub end: TrainEnd,
    /// Every epoch's metrics so far (a resumed run's include the earlier ones).
    pub metrics: Vec<MetricsRow>,
    /// Training samples.
    pub samples: usize,
    /// Validation samples.
    pub val_samples: usize,
    /// Scalar parameters.
    pub parameters: usize,
    /// The last checkpoint written.
    pub last_checkpoint: Option<PathBuf>,
    /// Per-step losses of this invocation, in order.
    pub step_losses: Vec<f32>,
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Makes the first SIGINT set a flag the loop checks after each batch; the
/// handler resets itself, so a second Ctrl-C ends the process at once.
#[cfg(unix)]
fn install_sigint() {
    crate::signal::install(&[libc::SIGINT], on_sigint, libc::SA_RESETHAND);
}

/// Elsewhere Ctrl-C ends the process (the last checkpoint stays resumable).
#[cfg(not(unix))]
fn install_sigint() {}

/// The sample order of epoch `epoch` (0-based): a Fisher-Yates shuffle seeded by (seed, epoch).
pub fn epoch_order(n: usize, seed: u64, epoch: u32, shuffle: bool) -> Vec<u32> {
    let mut order: Vec<u32> = (0..n as u32).collect();
    if shuffle {
        let mut rng = crate::rng::SplitMix64(seed ^ (epoch as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03));
        for i in (1..n).rev() {
            let j = rng.below(i as u64 + 1) as usize;
            order.swap(i, j);
        }
    }
    order
}

fn host2(t: Tensor<2>) -> Result<Vec<f32>> {
    Ok(to_host(t)?.to_f32().expect("f32"))
}

/// One training step on `batch`: forward with autodiff, loss, backward, Adam.
/// Returns the loss and the predictions of the forward (before the update).
///
/// On the flex device with lastmeter's CPU kernels ([`super::tokens::serves`]) the
/// step is [`super::step::train_step`] on the host data; elsewhere burn's autodiff.
pub fn train_step(params: &mut Params, adam: &mut Adam, batch: &Batch, t: usize, c: usize, device: &Device) -> Result<(f32, Vec<[u8; 3]>)> {
    if super::tokens::serves(device) {
        if batch.current.len() != batch.n * t * c || batch.goal.len() != batch.n * t * c {
            return Err(Error::Input(format!("training step: tokens of {} values for {} samples of [{t}, {c}]", batch.current.len(), batch.n)));
        }
        let scores = super::tokens::scores(&batch.current, &batch.goal, batch.n, t, c);
        return super::step::train_step(params, adam, &batch.boxes, &scores, &batch.labels);
    }
    let (boxes, scores) = batch.inputs(t, c, device);
    train_step_burn(params, adam, boxes, scores, &batch.labels)
}

/// [`train_step`] on device inputs: boxes `[B, 8]`, flattened score matrices `[B, T²]`, labels
/// (the CPU fast path on flex, as [`train_step`], else burn's autodiff).
pub fn train_step_on(params: &mut Params, adam: &mut Adam, boxes: Tensor<2>, scores: Tensor<2>, labels: &[[u8; 3]]) -> Result<(f32, Vec<[u8; 3]>)> {
    if super::tokens::serves(&boxes.device()) {
        let (b, s) = (crate::nn::cpu::View::of(boxes), crate::nn::cpu::View::of(scores));
        return super::step::train_step(params, adam, b.data(), s.data(), labels);
    }
    train_step_burn(params, adam, boxes, scores, labels)
}

/// The training step with burn's autodiff, on any device (the reference of [`super::step::train_step`]).
pub fn train_step_burn(params: &mut Params, adam: &mut Adam, boxes: Tensor<2>, scores: Tensor<2>, labels: &[[u8; 3]]) -> Result<(f32, Vec<[u8; 3]>)> {
    let leaves = params.leaves();
    let logits = model::logits(&leaves, boxes.autodiff(), scores.autodiff());
    let loss = model::cross_entropy(logits.clone(), labels);
    let loss_value = to_host(loss.clone().without_autodiff())?.to_f32().expect("f32")[0];
    let predictions = model::predictions(&host2(logits.without_autodiff())?);
    let grads = loss.backward();
    let mut g = Vec::with_capacity(leaves.len());
    for (k, leaf) in leaves.iter().enumerate() {
        g.push(leaf.grad(&grads).ok_or_else(|| Error::Backend(format!("no gradient for parameter tensor {k}")))?);
    }
    adam.update(params, g)?;
    Ok((loss_value, predictions))
}

/// Counts of `params` over `samples` (no autodiff), in batches of `batch_size`.
pub fn evaluate(params: &Params, prep: &Prepared, samples: &[Sample], batch_size: usize, device: &Device) -> Result<Counts> {
    let mut counts = Counts::default();
    let idx: Vec<u32> = (0..samples.len() as u32).collect();
    for chunk in idx.chunks(batch_size.max(1)) {
        let b = prep.batch(samples, chunk);
        let (boxes, scores) = b.inputs(prep.t, prep.c, device);
        let logits = model::logits(&params.tensors, boxes, scores);
        counts.add(&model::predictions(&host2(logits)?), &b.labels);
    }
    Ok(counts)
}

/// Opens the datasets and the validation set; the embedding shape must agree.
fn open_all(opts: &TrainOptions) -> Result<(Vec<EmbDir>, EmbDir)> {
    if opts.datasets.is_empty() {
        return Err(Error::Input("train: no training datasets given".into()));
    }
    let train = opts.datasets.iter().map(EmbDir::open).collect::<Result<Vec<_>>>()?;
    let val = EmbDir::open(&opts.val)?;
    if val.embedding_shape != train[0].embedding_shape {
        return Err(Error::Input(format!(
            "{}: embeddings {:?}, but the training data ({}) has {:?}",
            val.root.display(),
            val.embedding_shape,
            train[0].root.display(),
            train[0].embedding_shape
        )));
    }
    Ok((train, val))
}

/// What a run's data is, by content: every file of each training set and of the validation set.
fn data_identity(opts: &TrainOptions) -> Result<serde_json::Value> {
    let train = opts.datasets.iter().map(|d| crate::output::tree_identity(d)).collect::<Result<Vec<_>>>()?;
    Ok(serde_json::json!({"training data": train, "validation data": crate::output::tree_identity(&opts.val)?}))
}

/// Runs (or resumes) a training run; see the module documentation.
pub fn train(opts: &TrainOptions, device: &Device) -> Result<TrainOutcome> {
    if opts.batch_size == 0 || opts.epochs == 0 || opts.val_every == 0 {
        return Err(Error::Input("train: --batch-size, --epochs and the validation interval must be at least 1".into()));
    }
    if !(opts.lr > 0.0 && opts.lr.is_finite()) {
        return Err(Error::Input(format!("train: --lr {}: expected a positive number", opts.lr)));
    }
    let state_path = opts.out.join(STATE_FILE);
    let mut inputs: Vec<(&str, &Path)> = opts.datasets.iter().map(|d| ("training data", d.as_path())).collect();
    inputs.push(("validation data", &opts.val));
    if let Some(init) = &opts.init {
        inputs.push(("--init checkpoint", init));
    }
    crate::output::check_apart("--out", &opts.out, &inputs)?;
    crate::output::is_empty_dir("--out", &opts.out)?;
    let (train_sets, val_set) = open_all(opts)?;
    let shape = train_sets[0].embedding_shape;
    let data_id = data_identity(opts)?;
    let train_samples = emb::samples(&train_sets);
    let val_samples = emb::samples(std::slice::from_ref(&val_set));

    let (mut meta, mut params, mut adam) = if opts.resume {
        if opts.init.is_some() {
            return Err(Error::Input("train: --init and --resume exclude each other (a resumed run has its own weights)".into()));
        }
        if !state_path.exists() {
            return Err(Error::io(&state_path, std::io::Error::new(std::io::ErrorKind::NotFound, "--resume: no training state in this run directory")));
        }
        let (meta, params, adam) = load_state(&state_path, device)?;
        let differs = |what: &str, was: String, now: String| {
            Error::Input(format!("--resume: {what} is {now}, but the run in {} used {was}", opts.out.display()))
        };
        if meta.datasets.len() != opts.datasets.len() || !meta.datasets.iter().zip(&opts.datasets).all(|(a, b)| same_path(a, b)) {
            return Err(differs("the training data", format!("{:?}", meta.datasets), format!("{:?}", opts.datasets)));
        }
        if !same_path(&meta.val, &opts.val) {
            return Err(differs("--val", meta.val.display().to_string(), opts.val.display().to_string()));
        }
        if let Some(e) = meta.inputs.as_ref().and_then(|was| crate::output::changed("--resume", &state_path, was, &data_id)) {
            return Err(e);
        }
        if meta.samples != train_samples.len() {
            return Err(differs("the number of samples", meta.samples.to_string(), train_samples.len().to_string()));
        }
        for (what, was, now) in [
            ("--batch-size", meta.batch_size.to_string(), opts.batch_size.to_string()),
            ("--seed", meta.seed.to_string(), opts.seed.to_string()),
            ("the shuffle", meta.shuffle.to_string(), opts.shuffle.to_string()),
            ("--lr", meta.initial_lr.to_string(), opts.lr.to_string()),
        ] {
            if was != now {
                return Err(differs(what, was, now));
            }
        }
        if params.config.embed_dim != shape[0] {
            return Err(differs("the embedding width", params.config.embed_dim.to_string(), shape[0].to_string()));
        }
        if meta.epoch >= opts.epochs {
            return Err(Error::Input(format!(
                "--resume: the run in {} has already done {} epochs; pass --epochs above that to continue",
                opts.out.display(),
                meta.epoch
            )));
        }
        (meta, params, adam)
    } else {
        if state_path.exists() {
            return Err(Error::Input(format!(
                "{}: a training run is already there; pass --resume to continue it, or choose another --out",
                opts.out.display()
            )));
        }
        if !crate::output::is_empty_dir("--out", &opts.out)? {
            return Err(Error::Input(format!("--out {}: not empty (earlier results?); choose a new directory for the run", opts.out.display())));
        }
        let params = match &opts.init {
            Some(dir) => {
                let p = Params::from_checkpoint(dir, device)?;
                if p.config.embed_dim != shape[0] {
                    return Err(Error::config(
                        dir.join("config.json"),
                        "embed_dim",
                        format!("is {}, but the embeddings have {} channels", p.config.embed_dim, shape[0]),
                    ));
                }
                p
            }
            None => {
                let config = DecoderConfig { embed_dim: shape[0], pool_size: opts.pool_size, box_hidden: opts.box_hidden, hidden: opts.hidden };
                config.validate(Path::new("<train options>"))?;
                Params::init(config, opts.seed, device)?
            }
        };
        let c = params.config;
        let meta = StateMeta {
            version: 1,
            config: (c.embed_dim, c.pool_size, c.box_hidden, c.hidden),
            datasets: opts.datasets.clone(),
            val: opts.val.clone(),
            samples: train_samples.len(),
            batch_size: opts.batch_size,
            seed: opts.seed,
            shuffle: opts.shuffle,
            initial_lr: opts.lr,
            epoch: 0,
            batch: 0,
            running_loss_bits: 0f32.to_bits(),
            correct: 0,
            total: 0,
            adam_step: 0,
            lr: opts.lr,
            scheduler: ReduceLrOnPlateau::reference(),
            metrics: Vec::new(),
            inputs: Some(data_id.clone()),
        };
        let adam = Adam::new(&params, opts.lr);
        (meta, params, adam)
    };
    let grid = shape[1].min(shape[2]);
    if params.config.pool_size > grid {
        return Err(Error::Input(format!(
            "--pool-size {}: larger than the embeddings' {}x{} grid (at most {grid})",
            params.config.pool_size, shape[1], shape[2]
        )));
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::io(&opts.out, e))?;

    let pool = params.config.pool_size;
    let steps: usize = train_sets.iter().map(EmbDir::steps).sum::<usize>() + val_set.steps();
    let pb = bar(steps as u64, opts.progress, "preparing tokens [{bar:30}] {pos}/{len} steps, ETA {eta}");
    // On the flex fast path each sample's score matrix is computed once here, not once an epoch.
    let (prep, train_scores) = if super::tokens::serves(device) {
        let (prep, scores) = Prepared::scored(train_sets, pool, device, |n| pb.inc(n as u64))?;
        (prep, Some(scores))
    } else {
        (Prepared::new(train_sets, pool, device, |n| pb.inc(n as u64))?, None)
    };
    if let Some(s) = &train_scores
        && s.len() != train_samples.len() * prep.t * prep.t
    {
        return Err(Error::Backend(format!("train: {} score values for {} samples", s.len(), train_samples.len())));
    }
    let val_prep = Prepared::new(vec![val_set], pool, device, |n| pb.inc(n as u64))?;
    pb.finish_and_clear();

    let n = train_samples.len();
    let nb = n.div_ceil(opts.batch_size) as u64;
    let remaining = (opts.epochs - meta.epoch) as u64 * nb - meta.batch;
    let pb = bar(remaining, opts.progress, "{prefix} [{bar:30}] {pos}/{len} batches {msg} ETA {eta}");
    install_sigint();
    let mut outcome = TrainOutcome {
        end: TrainEnd::Finished,
        metrics: Vec::new(),
        samples: n,
        val_samples: val_samples.len(),
        parameters: params.numel(),
        last_checkpoint: None,
        step_losses: Vec::new(),
    };
    let mut batches_run = 0u64;
    let started = Instant::now();
    let mut last_msg = String::new();
    // On AVX2 + FMA the step keeps the parameters and moments tiled for the whole run; they are
    // written back into `params` and `adam` before anything reads them (validation, saving).
    let mut host = match &train_scores {
        Some(_) if thin::available() => Some(HostStep::new(&params, &adam)?),
        _ => None,
    };
    let sync = |host: &Option<HostStep>, params: &mut Params, adam: &mut Adam| host.as_ref().map_or(Ok(()), |h| h.write_back(params, adam));
    while meta.epoch < opts.epochs {
        let epoch = meta.epoch;
        pb.set_prefix(format!("epoch {}/{}", epoch + 1, opts.epochs));
        let order = epoch_order(n, meta.seed, epoch, meta.shuffle);
        let mut running = f32::from_bits(meta.running_loss_bits);
        let mut counts = Counts { correct: meta.correct, total: meta.total, ..Counts::default() };
        for bi in meta.batch..nb {
            let lo = bi as usize * opts.batch_size;
            let idx = &order[lo..(lo + opts.batch_size).min(n)];
            let (loss, pred, labels) = match &train_scores {
                Some(scores) => {
                    let (boxes, s, labels) = prep.scored_batch(&train_samples, scores, idx);
                    let (loss, pred) = match &mut host {
                        Some(h) => h.step(&mut adam, &boxes, &s, &labels)?,
                        None => super::step::train_step(&mut params, &mut adam, &boxes, &s, &labels)?,
                    };
                    (loss, pred, labels)
                }
                None => {
                    let batch = prep.batch(&train_samples, idx);
                    let (loss, pred) = train_step(&mut params, &mut adam, &batch, prep.t, prep.c, device)?;
                    (loss, pred, batch.labels)
                }
            };
            if !loss.is_finite() {
                return Err(Error::Input(format!("train: the loss became {loss} at epoch {} batch {}", epoch + 1, bi + 1)));
            }
            outcome.step_losses.push(loss);
            running += loss;
            counts.add(&pred, &labels);
            batches_run += 1;
            pb.inc(1);
            let rate = (batches_run as f64 * opts.batch_size as f64) / started.elapsed().as_secs_f64().max(1e-9);
            pb.set_message(format!("{last_msg}lr {:.2e}, {rate:.0} samples/s", adam.lr));
            let stop = INTERRUPTED.load(Ordering::SeqCst) || opts.interrupt_after.is_some_and(|k| batches_run >= k);
            if stop && bi + 1 < nb {
                meta.batch = bi + 1;
                meta.running_loss_bits = running.to_bits();
                meta.correct = counts.correct;
                meta.total = counts.total;
                meta.adam_step = adam.step;
                meta.lr = adam.lr;
                sync(&host, &mut params, &mut adam)?;
                save_state(&state_path, &meta, &params, &adam)?;
                plot::write_png(&opts.out.join("curves.png"), &meta.metrics)?;
                pb.abandon();
                say(&pb, format!("interrupted in epoch {} after batch {}/{nb}: state written to {}; continue with --resume", epoch + 1, bi + 1, state_path.display()));
                outcome.end = TrainEnd::Interrupted { epoch: epoch + 1, batch: bi + 1 };
                outcome.metrics = meta.metrics.clone();
                return Ok(outcome);
            }
        }
        let train_loss = (running / nb as f32) as f64;
        let train_accuracy = counts.accuracy();
        let lr_used = adam.lr;
        adam.lr = meta.scheduler.step(train_accuracy, adam.lr);
        let e1 = epoch + 1;
        let validate = e1 % opts.val_every == 0 || e1 == opts.epochs;
        let mut row = MetricsRow { epoch: e1, train_loss, train_accuracy, val_accuracy: None, lr: lr_used };
        last_msg = format!("loss {train_loss:.4}, acc {train_accuracy:.2}%, ");
        meta.epoch = e1;
        meta.batch = 0;
        meta.running_loss_bits = 0f32.to_bits();
        meta.correct = 0;
        meta.total = 0;
        meta.adam_step = adam.step;
        meta.lr = adam.lr;
        let stop = INTERRUPTED.load(Ordering::SeqCst) || opts.interrupt_after.is_some_and(|k| batches_run >= k);
        if validate || stop {
            sync(&host, &mut params, &mut adam)?;
        }
        if validate {
            let v = evaluate(&params, &val_prep, &val_samples, opts.val_batch_size, device)?;
            row.val_accuracy = Some(v.accuracy());
            let dir = opts.out.join("weights").join(e1.to_string());
            params.save_checkpoint(&dir)?;
            outcome.last_checkpoint = Some(dir.clone());
            say(
                &pb,
                format!(
                    "epoch {e1}: train loss {train_loss:.6}, train accuracy {train_accuracy:.2}%, val accuracy {:.2}% ({}/{}), lr {lr_used:e}; saved {}",
                    v.accuracy(),
                    v.correct,
                    v.total,
                    dir.display()
                ),
            );
        }
        meta.metrics.push(row);
        write_atomic(&opts.out.join("metrics.csv"), metrics_csv(&meta.metrics).as_bytes())?;
        if validate || (stop && meta.epoch < opts.epochs) {
            save_state(&state_path, &meta, &params, &adam)?;
            plot::write_png(&opts.out.join("curves.png"), &meta.metrics)?;
        }
        if stop && meta.epoch < opts.epochs {
            pb.abandon();
            say(&pb, format!("interrupted after epoch {e1}: state written to {}; continue with --resume", state_path.display()));
            outcome.end = TrainEnd::Interrupted { epoch: e1 + 1, batch: 0 };
            outcome.metrics = meta.metrics.clone();
            return Ok(outcome);
        }
    }
    pb.finish_and_clear();
    outcome.metrics = meta.metrics.clone();
    Ok(outcome)
}

