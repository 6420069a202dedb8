//! The `lastmeter` command line.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Args, Parser, Subcommand, ValueEnum};

#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;
use lastmeter::infer::ModelKind;
use lastmeter::device::Precision;
use lastmeter::pipeline::{BoxChoice, IouKind, Models, OnLost, Policy, PolicyConfig, Segment, SegmentMode, Timings, ViewSet, debug};

#[derive(Parser)]
#[command(name = "lastmeter", version, about = "Last-meter navigation: DINOv2 + OWLv2 + SAM2.1 + score decoder on burn")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// How the detector's box is chosen.
#[derive(Clone, Copy, ValueEnum)]
enum Choose {
    /// Highest score (the released code).
    Score,
    /// Highest IoU with the previous box (`--previous-box`, or the last step in `serve`).
    Previous,
}

/// What a step does when the target is not detected.
#[derive(Clone, Copy, ValueEnum)]
enum Lost {
    /// Act on the all-zero embedding, as the reference does (the robot moves blind).
    Act,
    /// Stand still and end the episode as lost (`done` and `lost` in the reply).
    Stop,
}

/// Which IoU the auxiliary stop uses.
#[derive(Clone, Copy, ValueEnum)]
enum Iou {
    /// Box IoU without +1 (the released code).
    Box,
    /// Mask IoU (the paper).
    Mask,
}

/// Options every compute command takes (docs/DESIGN.md).
#[derive(Args)]
struct ComputeArgs {
    /// Compute device: cpu, or a GPU: wgpu, vulkan, cuda (those this build has; also flex, ndarray).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// CPU threads for every CPU op (default: all cores; at most 4 per core).
    #[arg(long, value_parser = lastmeter::checked::threads)]
    threads: Option<usize>,
    /// Arithmetic of the matmul-heavy layers.
    #[arg(long, value_enum, default_value = "f32")]
    precision: Precision,
}

impl ComputeArgs {
    /// Applies the thread count and precision; returns the device.
    fn init(&self) -> lastmeter::Result<burn::tensor::Device> {
        lastmeter::device::init(&self.device, self.threads, self.precision)
    }
}

/// The rules around the models (defaults: the released code).
#[derive(Args)]
struct PolicyArgs {
    #[command(flatten)]
    compute: ComputeArgs,
    /// Detection score threshold, in [0, 1].
    #[arg(long, default_value_t = 0.2, value_parser = lastmeter::checked::score, allow_negative_numbers = true)]
    threshold: f32,
    /// How the box prompt is chosen among the detections.
    #[arg(long, value_enum, default_value = "score")]
    choose: Choose,
    /// IoU of the auxiliary stop.
    #[arg(long, value_enum, default_value = "box")]
    iou: Iou,
    /// Turn the auxiliary stop off.
    #[arg(long)]
    no_aux_stop: bool,
    /// Run DINOv2 on all four views, even those the mask does not touch (same result, slower).
    #[arg(long)]
    all_views: bool,
    /// When the target is not detected: act on the all-zero embedding (the reference) or stop (stand still; the episode ends as lost).
    #[arg(long, value_enum, default_value = "act")]
    on_lost: Lost,
    /// How the mask is found: OWLv2 + SAM2 every step (the reference), or detect once and
    /// track it through SAM2.1's video memory (needs a sam2_video checkpoint; docs/DESIGN.md).
    #[arg(long, value_enum, default_value = "detect")]
    segment: SegmentMode,
    /// With --segment track: detect again every N steps after a prompt (0: only when the
    /// object score says the target is lost).
    #[arg(long, default_value_t = 0)]
    redetect_every: u32,
}

impl PolicyArgs {
    fn config(&self) -> PolicyConfig {
        let mut c = PolicyConfig { threshold: self.threshold, skip_unmasked_views: !self.all_views, ..PolicyConfig::default() };
        c.box_choice = match self.choose {
            Choose::Score => BoxChoice::HighestScore,
            Choose::Previous => BoxChoice::ClosestToPrevious,
        };
        c.aux_stop.iou = match self.iou {
            Iou::Box => IouKind::Box,
            Iou::Mask => IouKind::Mask,
        };
        c.aux_stop.enabled = !self.no_aux_stop;
        c.on_lost = match self.on_lost {
            Lost::Act => OnLost::Act,
            Lost::Stop => OnLost::Stop,
        };
        c.segment = Segment::new(self.segment, self.redetect_every);
        c
    }
}

/// Where the debug images of a step go.
#[derive(Args)]
struct DebugArgs {
    /// Write goal.png and current.png (masked panoramas with boxes) and their masks here.
    #[arg(long)]
    debug_dir: Option<PathBuf>,
    /// Replace debug images already in --debug-dir.
    #[arg(long)]
    force: bool,
}

impl DebugArgs {
    /// Checks the directory before any model runs; returns it.
    fn checked(&self) -> lastmeter::Result<Option<&Path>> {
        if let Some(d) = &self.debug_dir {
            debug::check(d, self.force)?;
        }
        Ok(self.debug_dir.as_deref())
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run one model on raw tensors: IN.safetensors (forward-argument names) -> OUT.safetensors (output-field names).
    Infer {
        /// Which model.
        model: ModelKind,
        /// Checkpoint directory (config.json + model.safetensors).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Input tensors.
        #[arg(long)]
        inputs: PathBuf,
        /// Where to write the outputs (written only on success, whole).
        #[arg(long)]
        output: PathBuf,
        /// Replace an existing --output file.
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        compute: ComputeArgs,
    },
    /// One control step: goal and current views (0..3 .jpg/.jpeg/.png each) and a prompt -> one JSON object.
    Step {
        /// Weights directory: dinov2/, owlv2/ (+ tokenizer files), sam2/, decoder/.
        #[arg(long)]
        weights: PathBuf,
        /// Directory with the goal views.
        #[arg(long)]
        goal: PathBuf,
        /// Directory with the current views.
        #[arg(long)]
        current: PathBuf,
        /// The target object ("chair"; a final "." is added when missing).
        #[arg(long)]
        prompt: String,
        /// The previous step's box x1,y1,x2,y2 (used with --choose previous).
        #[arg(long, value_delimiter = ',', value_name = "X1,Y1,X2,Y2", allow_hyphen_values = true)]
        previous_box: Option<Vec<f32>>,
        /// --goal and --current are captures of Spot's five cameras (docs/SPOT.md), stitched and
        /// ordered as the reference does, instead of view directories.
        #[arg(long)]
        cameras: bool,
        /// With --segment track: the tracking state carried between steps (SAM2.1's video
        /// memory), read when the file exists and rewritten after the step; remove it to start
        /// a new episode. A state of another goal, prompt or weights is an error.
        #[arg(long)]
        state: Option<PathBuf>,
        #[command(flatten)]
        debug: DebugArgs,
        #[command(flatten)]
        policy: PolicyArgs,
    },
    /// The four views of Spot captures (docs/SPOT.md), stitched as the reference does and written
    /// as 0..3.jpg: one capture (--cameras DIR --out DIR) or every capture of a dataset recorded
    /// on the robot (--dataset DIR), one JSON line.
    Views {
        /// One capture directory (the five cameras).
        #[arg(long, conflicts_with = "dataset", required_unless_present = "dataset", requires = "out")]
        cameras: Option<PathBuf>,
        /// Where the capture's views go.
        #[arg(long, conflicts_with = "dataset")]
        out: Option<PathBuf>,
        /// A dataset recorded by tools/spot_collect.py: Goal_Images/cameras/ and NNN/SS/cameras/,
        /// each capture's views written beside it; captures already done are skipped.
        #[arg(long)]
        dataset: Option<PathBuf>,
        /// JPEG quality, 1..100 (75: what the reference's collector writes).
        #[arg(long, default_value_t = lastmeter::pipeline::stitch::VIEW_JPEG_QUALITY, value_parser = clap::value_parser!(u8).range(1..=100))]
        quality: u8,
        /// Replace views already written.
        #[arg(long)]
        force: bool,
    },
    /// Serve the policy as JSON lines on stdin/stdout (set_goal, step, reset, shutdown; docs/DEPLOY.md).
    Serve {
        /// Weights directory.
        #[arg(long)]
        weights: PathBuf,
        #[command(flatten)]
        policy: PolicyArgs,
    },
    /// Each tensor of EXPECTED against the same name in GOT (safetensors files): the relative error
    /// max |got - expected| / max(1, max |expected|), one JSON line; fails past `--tol`.
    Compare {
        /// What was computed (e.g. an `infer` output).
        got: PathBuf,
        /// The reference (e.g. a PyTorch fixture's expected.safetensors).
        expected: PathBuf,
        /// The bar: exit 1 when any tensor's error is above it.
        #[arg(long, value_parser = lastmeter::checked::non_negative, allow_negative_numbers = true)]
        tol: Option<f32>,
    },
    /// The compute devices of this build, one JSON line each; for a GPU device the adapters
    /// found (name, graphics API, type, driver), the one selected and whether it runs f16.
    Devices,
    /// Time one model (real size, seeded random weights) or the warm step: N runs of one loaded
    /// model, one JSON line (median, min, every run, peak RSS). `tools/compare_speed.py` runs it
    /// beside the same work in PyTorch.
    Bench {
        /// What to time: one case or several, run one after the other in this process (one JSON line each).
        #[arg(value_enum, required = true, num_args = 1..)]
        case: Vec<lastmeter::bench::Case>,
        /// Timed runs.
        #[arg(long, default_value_t = 5, value_parser = lastmeter::checked::count)]
        runs: usize,
        /// Untimed runs first.
        #[arg(long, default_value_t = 1)]
        warmup: usize,
        /// Hold every case's models at once and time the cases in turn, one run each per
        /// round, so that they share the host's minutes (for ratios between them).
        #[arg(long)]
        alternate: bool,
        #[command(flatten)]
        compute: ComputeArgs,
    },
    /// One step on the bundled photographs; with no weights installed, on the real architectures
    /// with seeded random weights (the action is then meaningless).
    Demo {
        /// Weights directory; used when it holds all four checkpoints.
        #[arg(long, default_value = "weights")]
        weights: PathBuf,
        /// Goal views (default: the bundled goal photographs, built into the binary).
        #[arg(long)]
        goal: Option<PathBuf>,
        /// Current views (default: the bundled photographs of a moved robot, built into the binary).
        #[arg(long)]
        current: Option<PathBuf>,
        /// The target object.
        #[arg(long, default_value = "chair")]
        prompt: String,
        /// Seed of the random weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        debug: DebugArgs,
        #[command(flatten)]
        policy: PolicyArgs,
    },
    /// Extract per-step boxes and object embeddings of a demonstration dataset (resumable).
    Extract {
        #[command(flatten)]
        args: lastmeter::train::cli::ExtractArgs,
        #[command(flatten)]
        compute: ComputeArgs,
    },
    /// Train the score decoder on extracted embeddings (behavioural cloning, as the reference).
    Train {
        #[command(flatten)]
        args: lastmeter::train::cli::TrainArgs,
        #[command(flatten)]
        compute: ComputeArgs,
    },
    /// The closed-loop simulator: collect demonstrations, render views, score rollouts (src/sim/).
    Sim {
        #[command(subcommand)]
        command: lastmeter::sim::SimCommand,
    },
    /// A score decoder trained by the PyTorch reference (a state dict `.pth`) as a checkpoint
    /// directory (config.json + model.safetensors), e.g. WEIGHTS/decoder; no Python needed.
    ImportDecoder {
        /// The `.pth` file (`torch.save(model.state_dict())`; the decoder's keys, or a whole
        /// model's with the decoder under `action_decoder.`, with or without `module.`).
        pth: PathBuf,
        /// The checkpoint directory to write (new or empty).
        #[arg(long)]
        out: PathBuf,
        /// The DINOv2 width the decoder was trained on (the weights do not fix it).
        #[arg(long, default_value_t = 1024, value_parser = lastmeter::checked::count)]
        embed_dim: usize,
        /// Replace the files of an earlier import in --out.
        #[arg(long)]
        force: bool,
    },
    /// The three hub checkpoints into WEIGHTS/{dinov2,owlv2,sam2}, checked, and a reference
    /// decoder `.pth` into WEIGHTS/decoder: a robot sets itself up without Python. Interrupted
    /// downloads continue where they stopped; what is in place is kept.
    Fetch {
        /// The weights directory.
        #[arg(long, default_value = "weights")]
        out: PathBuf,
        /// Only these, comma-separated (default: the three hub checkpoints, and the decoder when
        /// --decoder-pth is given).
        #[arg(long, value_delimiter = ',', value_parser = ["dinov2", "owlv2", "sam2", "decoder"])]
        only: Vec<String>,
        /// A branch, tag or commit of the hub repositories (default: main).
        #[arg(long)]
        revision: Option<String>,
        /// The hub, or a mirror of it.
        #[arg(long, env = "HF_ENDPOINT", default_value = lastmeter::fetch::HUB)]
        endpoint: String,
        /// A hub token, for gated repositories.
        #[arg(long, env = "HF_TOKEN", hide_env_values = true)]
        token: Option<String>,
        /// A score decoder trained by the PyTorch reference (as `import-decoder` takes it).
        #[arg(long)]
        decoder_pth: Option<PathBuf>,
        /// The DINOv2 width that decoder was trained on.
        #[arg(long, default_value_t = 1024, value_parser = lastmeter::checked::count)]
        embed_dim: usize,
        /// Retries of an interrupted download within this run.
        #[arg(long, default_value_t = 3)]
        retries: usize,
        /// List what would come, download nothing.
        #[arg(long)]
        dry_run: bool,
        /// Fetch again (or import again) what is already in place.
        #[arg(long)]
        force: bool,
    },
    /// Accuracy, per-head accuracy and confusion matrices of a decoder checkpoint on embeddings.
    Validate {
        #[command(flatten)]
        args: lastmeter::train::cli::ValidateArgs,
        #[command(flatten)]
        compute: ComputeArgs,
    },
}

/// Whether `dir` holds the four checkpoints of a weights directory.
fn has_weights(dir: &Path) -> bool {
    ["dinov2", "owlv2", "sam2", "decoder"].iter().all(|m| dir.join(m).join("config.json").is_file())
}

/// Set goal, step once, print the JSON (and debug images). A view directory left out is the
/// bundled set of that name (`goal`, `moved`), built into the binary; with `cameras` the
/// directories are captures of Spot's five cameras.
// The step's inputs as `step` and `demo` parse them; a struct would only rename them.
#[allow(clippy::too_many_arguments)]
/// Where one step's inputs and extra outputs are (`None` views: the bundled example).
struct StepFiles<'a> {
    goal: Option<&'a Path>,
    current: Option<&'a Path>,
    /// The views are Spot camera captures.
    cameras: bool,
    debug_dir: Option<&'a Path>,
    /// The tracking state file and what it must belong to.
    state: Option<(&'a Path, serde_json::Value)>,
}

fn one_step(mut policy: Policy, mut timings: Timings, files: &StepFiles, prompt: &str, previous_box: Option<[f32; 4]>) -> lastmeter::Result<serde_json::Value> {
    let (goal, current, cameras, debug_dir) = (files.goal, files.current, files.cameras, files.debug_dir);
    let load = |dir: Option<&Path>, bundled: &str| match dir {
        None => lastmeter::pipeline::views::bundled(bundled),
        Some(dir) if cameras => ViewSet::new(lastmeter::pipeline::stitch::views_from_camera_dir(dir)?),
        Some(dir) => ViewSet::from_dir(dir),
    };
    let goal_views = timings.time("load_goal_views", || load(goal, "goal"))?;
    let current_views = timings.time("load_current_views", || load(current, "moved"))?;
    let t = Instant::now();
    policy.set_goal(&goal_views, prompt)?;
    timings.push("goal", t.elapsed().as_secs_f64() * 1e3);
    policy.set_previous_box(previous_box);
    if let Some((file, identity)) = &files.state
        && let Some(state) = lastmeter::pipeline::track_state::load(file, identity, policy.models().sam2.device())?
    {
        policy.set_track_state(state);
    }
    let out = policy.step(&current_views)?;
    if let Some((file, identity)) = &files.state {
        timings.time("save_state", || lastmeter::pipeline::track_state::save(file, policy.track_state(), identity))?;
    }
    timings.0.extend(out.timings.0.iter().cloned());
    if let Some(dir) = debug_dir {
        let g = policy.goal().expect("set above");
        timings.time("debug_images", || debug::write(dir, &goal_views, &g.observation, &current_views, &out.current))?;
    }
    let mut json = out.to_json();
    json["prompt"] = policy.goal().expect("set above").prompt.clone().into();
    json["timings_ms"] = timings.to_json();
    Ok(json)
}

fn run(cli: Cli) -> lastmeter::Result<()> {
    match cli.command {
        Command::Extract { args, compute } => lastmeter::train::cli::extract(&args, &compute.init()?),
        Command::Train { args, compute } => {
            if compute.precision != Precision::F32 {
                // Half-precision training would need loss scaling and f32 master weights.
                return Err(lastmeter::Error::Input("train: --precision f32 only (the decoder trains in f32)".into()));
            }
            if lastmeter::train::cli::train(&args, &compute.init()?)? {
                Ok(())
            } else {
                // Interrupted: the state is written; exit as a SIGINT-ended process does.
                std::process::exit(130)
            }
        }
        Command::Sim { command } => lastmeter::sim::run(command),
        Command::ImportDecoder { pth, out, embed_dim, force } => {
            let r = lastmeter::train::import::import_decoder(&pth, &out, embed_dim, force)?;
            if !r.ignored.is_empty() {
                eprintln!("lastmeter import-decoder: {} keys that are not the score decoder's left out (e.g. {})", r.ignored.len(), r.ignored[0]);
            }
            let c = r.config;
            println!(
                "{}",
                serde_json::json!({"out": out.display().to_string(), "embed_dim": c.embed_dim, "pool_size": c.pool_size, "box_hidden": c.box_hidden, "hidden": c.hidden})
            );
            Ok(())
        }
        Command::Fetch { out, only, revision, endpoint, token, decoder_pth, embed_dim, retries, dry_run, force } => {
            let decoder = only.iter().any(|n| n == "decoder") || (only.is_empty() && decoder_pth.is_some());
            if decoder && decoder_pth.is_none() {
                return Err(lastmeter::Error::Input("fetch --only decoder: the decoder is not on the hub; give --decoder-pth PATH (a reference .pth)".into()));
            }
            if !decoder && decoder_pth.is_some() {
                return Err(lastmeter::Error::Input("fetch: --decoder-pth is given but --only leaves the decoder out; add `decoder` to --only".into()));
            }
            let models: Vec<String> = if only.is_empty() { lastmeter::fetch::HUB_MODELS.iter().map(|m| m.name.to_string()).collect() } else { only.into_iter().filter(|n| n != "decoder").collect() };
            let opts = lastmeter::fetch::FetchOptions { out: out.clone(), models, revision, endpoint, token, retries, dry_run, force };
            lastmeter::fetch::fetch(&opts, |done| println!("{done}"))?;
            if let Some(pth) = decoder_pth.filter(|_| decoder) {
                println!("{}", lastmeter::fetch::import_decoder(&pth, &out, embed_dim, dry_run, force)?);
            }
            Ok(())
        }
        Command::Validate { args, compute } => lastmeter::train::cli::validate(&args, &compute.init()?),
        Command::Compare { got, expected, tol } => {
            let errs = lastmeter::infer::compare(&got, &expected)?;
            let worst = errs.iter().map(|(_, e)| *e).fold(0.0f32, f32::max);
            let mut json = serde_json::json!({ "got": got.display().to_string(), "expected": expected.display().to_string() });
            for (key, err) in &errs {
                json["rel_err"][key] = (*err as f64).into();
            }
            json["max_rel_err"] = (worst as f64).into();
            if let Some(tol) = tol {
                json["tol"] = (tol as f64).into();
                json["pass"] = (worst <= tol).into();
            }
            println!("{json}");
            match tol {
                // Not `worst > tol`: a NaN error must fail too.
                #[allow(clippy::neg_cmp_op_on_partial_ord)]
                Some(tol) if !(worst <= tol) => Err(lastmeter::Error::Input(format!("{}: max relative error {worst:e} > {tol:e}", got.display()))),
                _ => Ok(()),
            }
        }
        Command::Devices => {
            for line in lastmeter::device::report() {
                println!("{line}");
            }
            Ok(())
        }
        Command::Infer { model, checkpoint, inputs, output, force, compute } => {
            lastmeter::output::check_apart("--output", &output, &[("--inputs file", &inputs), ("checkpoint", &checkpoint)])?;
            lastmeter::output::fresh_file("--output", &output, force)?;
            let device = compute.init()?;
            let outputs = lastmeter::infer::run(model, &checkpoint, &inputs, &output, &device)?;
            // A short account of what was computed; the tensors themselves are in OUT.
            println!("wrote {}", output.display());
            for (name, t) in &outputs {
                println!("  {name} {:?}: {}", t.shape, lastmeter::infer::summary(t));
            }
            Ok(())
        }
        Command::Step { weights, goal, current, prompt, previous_box, cameras, state, debug, policy } => {
            lastmeter::pipeline::policy::normalize_prompt(&prompt)?;
            let debug_dir = debug.checked()?;
            let previous = match previous_box.as_deref() {
                None => None,
                Some(&[x1, y1, x2, y2]) if [x1, y1, x2, y2].iter().all(|v| v.is_finite()) => Some([x1, y1, x2, y2]),
                Some(&[x1, y1, x2, y2]) => return Err(lastmeter::Error::Input(format!("--previous-box {x1},{y1},{x2},{y2}: expected finite numbers"))),
                Some(b) => return Err(lastmeter::Error::Input(format!("--previous-box: {} values, expected 4 (x1,y1,x2,y2)", b.len()))),
            };
            let config = policy.config();
            let state = match (&state, config.segment) {
                (None, _) => None,
                (Some(_), Segment::Detect) => return Err(lastmeter::Error::Input("--state carries the tracking memory: use it with --segment track".into())),
                (Some(file), Segment::Track { .. }) => {
                    let canonical = |p: &Path| std::fs::canonicalize(p).map_err(|e| lastmeter::Error::io(p, e)).map(|p| p.display().to_string());
                    let identity = serde_json::json!({
                        "prompt": lastmeter::pipeline::policy::normalize_prompt(&prompt)?,
                        "goal": canonical(&goal)?,
                        "weights": canonical(&weights)?,
                    });
                    Some((file.as_path(), identity))
                }
            };
            let device = policy.compute.init()?;
            let mut timings = Timings::default();
            let p = timings.time("load_models", || Policy::load(&weights, &device, config))?;
            let steps = StepFiles { goal: Some(&goal), current: Some(&current), cameras, debug_dir, state };
            let json = one_step(p, timings, &steps, &prompt, previous)?;
            println!("{json}");
            Ok(())
        }
        Command::Views { cameras, out, dataset, quality, force } => {
            use lastmeter::pipeline::stitch;
            let t = std::time::Instant::now();
            let (written, skipped) = match (cameras, out, dataset) {
                (Some(c), Some(o), None) => {
                    stitch::write_capture_views(&c, &o, quality, force)?;
                    (1, 0)
                }
                (None, None, Some(d)) => {
                    let r = stitch::write_dataset_views(&d, quality, force)?;
                    (r.written, r.skipped)
                }
                _ => return Err(lastmeter::Error::Input("views: --cameras DIR --out DIR, or --dataset DIR".into())),
            };
            println!("{}", serde_json::json!({"written": written, "skipped": skipped, "ms": t.elapsed().as_secs_f64() * 1e3}));
            Ok(())
        }
        Command::Serve { weights, policy } => {
            let device = policy.compute.init()?;
            let mut p = Policy::load(&weights, &device, policy.config())?;
            eprintln!("lastmeter serve: models loaded from {}; reading JSON lines on stdin", weights.display());
            lastmeter::serve::serve_stdio(&mut p).map(|_| ())
        }
        Command::Bench { case, runs, warmup, alternate, compute } => {
            let device = compute.init()?;
            let emit = |report: lastmeter::bench::Report| {
                let mut json = report.to_json();
                json["device"] = compute.device.clone().into();
                json["precision"] = format!("{:?}", compute.precision).to_lowercase().into();
                if alternate {
                    json["alternated"] = true.into();
                }
                if lastmeter::device::is_gpu(&device) {
                    json["adapter"] = lastmeter::device::describe(&device).into();
                    if let Some(m) = device.memory_pool_usage() {
                        // What the device's allocator holds after the runs (in use, reserved).
                        json["gpu_in_use_mb"] = (m.bytes_in_use as f64 / 1048576.0).into();
                        json["gpu_reserved_mb"] = (m.bytes_reserved as f64 / 1048576.0).into();
                    }
                }
                println!("{json}");
            };
            if alternate {
                lastmeter::bench::run_alternating(&case, &device, runs, warmup)?.into_iter().for_each(emit);
            } else {
                for case in case {
                    emit(lastmeter::bench::run(case, &device, runs, warmup)?);
                }
            }
            Ok(())
        }
        Command::Demo { weights, goal, current, prompt, seed, debug, policy } => {
            let debug_dir = debug.checked()?;
            // Views given on the command line are checked before the (long) model set-up.
            for dir in [&goal, &current].into_iter().flatten() {
                ViewSet::from_dir(dir)?;
            }
            lastmeter::pipeline::policy::normalize_prompt(&prompt)?;
            let device = policy.compute.init()?;
            let mut timings = Timings::default();
            let real = has_weights(&weights);
            let models = if real {
                eprintln!("lastmeter demo: weights from {}", weights.display());
                timings.time("load_models", || Models::load(&weights, &device))?
            } else {
                eprintln!(
                    "lastmeter demo: no weights in {} (run tools/fetch_weights.py): running the real architectures \
                     (DINOv2 ViT-L/14-reg4, OWLv2 B/16 at 960, SAM2.1 Hiera-L, score decoder) on seeded random weights. \
                     THE ACTION IS MEANINGLESS; this shows the pipeline and its timings only.",
                    weights.display()
                );
                timings.time("random_models", || Models::random_real(seed, &device))?
            };
            let p = Policy::new(models, policy.config());
            let steps = StepFiles { goal: goal.as_deref(), current: current.as_deref(), cameras: false, debug_dir, state: None };
            let mut json = one_step(p, timings, &steps, &prompt, None)?;
            json["weights"] = if real { weights.display().to_string().into() } else { format!("random (seed {seed}): the action is meaningless").into() };
            println!("{}", serde_json::to_string_pretty(&json).expect("json"));
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.use_stderr() => {
            // A usage error is one line: what is wrong (`--threshold nan`: the option, the value
            // and what it must be; a missing option by name), then the usage in brackets.
            let text = e.render().to_string();
            let (mut said, mut usage) = (Vec::new(), None);
            for l in text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with("For more information")) {
                match l.strip_prefix("Usage: ") {
                    Some(u) => usage = Some(u.to_string()),
                    None => said.push(l),
                }
            }
            let usage = usage.map(|u| format!(" (usage: {u})")).unwrap_or_default();
            eprintln!("lastmeter: {}{usage}", said.join(" "));
            return ExitCode::from(2);
        }
        // --help and --version.
        Err(e) => e.exit(),
    };
    // A panic is a bug, but the user still gets one line and a non-zero exit, not a backtrace.
    std::panic::set_hook(Box::new(|info| {
        eprintln!("lastmeter: internal error: {info}");
    }));
    match std::panic::catch_unwind(|| run(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("lastmeter: error: {e}");
            ExitCode::from(1)
        }
        Err(_) => ExitCode::from(101),
    }
}
