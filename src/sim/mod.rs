//! A closed-loop simulator: collect demonstrations, train, and score rollouts with the paper's
//! protocol, no robot needed.
//!
//! - [`scene`]: the scene file (JSON) and what it builds (room, target, distractors, cameras, goal);
//! - [`render`]: the CPU rasterizer: four 640 x 480 views of a pose and the target's ground-truth mask;
//! - [`expert`]: the expert of the training data and the paper's training and evaluation starts;
//! - [`collision`]: Spot's footprint against the walls and the objects;
//! - [`collect`]: `lastmeter sim collect`, the reference's dataset layout;
//! - [`rollout`]: `lastmeter sim rollout`, closed-loop episodes ([`perturb`]: the paper's failure
//!   causes as perturbations); [`metrics`]: the evaluation metrics and table; [`plot`]: the
//!   top-down PNG;
//! - [`experiment`]: `lastmeter sim experiment`, collect -> extract -> train -> rollouts (-> DAgger)
//!   and a report, resumable.
//!
//! `src/main.rs` only delegates its `sim` subcommand to [`run`].

pub mod collect;
pub mod collision;
pub mod experiment;
pub mod expert;
pub mod metrics;
pub mod perturb;
pub mod plot;
pub mod render;
pub mod rollout;
pub mod scene;

use std::path::PathBuf;
use std::time::Instant;

use clap::{Args, Subcommand, ValueEnum};
use serde_json::json;

pub use rollout::PerceptionKind;
pub use scene::{Pose, Scene};

use crate::error::{Error, Result};
use crate::pipeline::{IouKind, PolicyConfig};

/// `lastmeter sim ...`.
#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// Drive the expert from the paper's 715 training starts and write the reference's dataset layout.
    Collect {
        /// Scene file (JSON; default: the bundled scene).
        #[arg(long, default_value_os_t = scene::default_scene_path())]
        scene: PathBuf,
        /// Dataset directory to create (new or empty).
        #[arg(long)]
        out: PathBuf,
        /// Only N of the 715 starts, spread evenly over radii, approach angles and headings.
        #[arg(long, value_parser = crate::checked::count)]
        subset: Option<usize>,
    },
    /// Closed-loop episodes from the paper's 49 evaluation starts; metrics as a table, JSON and a PNG.
    Rollout(RolloutArgs),
    /// The paper's experiment in one command: collect -> extract -> train -> rollouts (-> DAgger), a report.
    Experiment(experiment::ExperimentArgs),
    /// Render the four views (and the target mask) of one pose: PNGs and the render time.
    Render {
        /// Scene file.
        #[arg(long, default_value_os_t = scene::default_scene_path())]
        scene: PathBuf,
        /// Pose x,y,yaw_deg in the world frame (default: the goal pose).
        #[arg(long, value_delimiter = ',', value_name = "X,Y,YAW_DEG", allow_hyphen_values = true)]
        pose: Option<Vec<f64>>,
        /// Directory for 0..3.png and mask.png.
        #[arg(long)]
        out: PathBuf,
        /// Renders to time (the median is reported).
        #[arg(long, default_value_t = 1, value_parser = crate::checked::count)]
        repeat: usize,
        /// Replace the images of an earlier render in --out.
        #[arg(long)]
        force: bool,
    },
}

/// Who drives a rollout.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum DriverKind {
    /// The learned policy (`--weights`).
    Policy,
    /// The expert (knows the pose): the success rate the demonstrations stand for.
    Expert,
}

/// `lastmeter sim rollout`.
#[derive(Args, Debug)]
pub struct RolloutArgs {
    /// Scene file.
    #[arg(long, default_value_os_t = scene::default_scene_path())]
    pub scene: PathBuf,
    /// Weights directory (dinov2/, owlv2/, sam2/, decoder/); needed with --policy policy.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output directory: rollouts.json, table.txt, paths.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Who drives.
    #[arg(long, value_enum, default_value = "policy")]
    pub policy: DriverKind,
    /// Mask source of the policy.
    #[arg(long, value_enum, default_value = "models")]
    pub perception: PerceptionKind,
    /// With --perception models: OWLv2 + SAM2 every step, or detect once and track through
    /// SAM2.1's video memory (the session lasts the episode).
    #[arg(long, value_enum, default_value = "detect")]
    pub segment: crate::pipeline::SegmentMode,
    /// With --segment track: detect again every N steps after a prompt (0: only when lost).
    #[arg(long, default_value_t = 0)]
    pub redetect_every: u32,
    /// `eval` (the paper's 49), `train` (the 715), or `R:A:H;R:A:H;...` (metres, degrees, degrees).
    #[arg(long, default_value = "eval", allow_hyphen_values = true)]
    pub starts: String,
    /// Step limit standing for the 100 s limit.
    #[arg(long, default_value_t = rollout::DEFAULT_MAX_STEPS, value_parser = crate::checked::count)]
    pub max_steps: usize,
    /// tau_CoM in panorama pixels (default: from --dataset's record, else computed from the 715 training trajectories).
    #[arg(long, value_parser = crate::checked::positive, allow_negative_numbers = true)]
    pub tau_com: Option<f64>,
    /// A dataset written by `sim collect`, whose record gives tau_CoM.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Detection score threshold, in [0, 1].
    #[arg(long, default_value_t = 0.2, value_parser = crate::checked::score, allow_negative_numbers = true)]
    pub threshold: f32,
    /// Turn the auxiliary stop off.
    #[arg(long)]
    pub no_aux_stop: bool,
    /// Mask IoU in the auxiliary stop (the paper) instead of box IoU (the released code).
    #[arg(long)]
    pub mask_iou: bool,
    /// Perturb the policy's observations: mask-drop=P,box-jitter=PX,light=F (any subset).
    #[arg(long, default_value = "none")]
    pub perturb: String,
    /// Seed of the perturbations' draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Do not end episodes when Spot's footprint hits a wall or an object.
    #[arg(long)]
    pub no_collisions: bool,
    /// Replace an earlier rollout in --out.
    #[arg(long)]
    pub force: bool,
    /// Compute device: cpu or wgpu.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// CPU threads (default: all cores; at most 4 per core).
    #[arg(long, value_parser = crate::checked::threads)]
    pub threads: Option<usize>,
    /// Arithmetic of the matmul-heavy layers.
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: crate::device::Precision,
}

/// Runs a `sim` subcommand (prints its result).
pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Collect { scene, out, subset } => {
            let progress = std::io::IsTerminal::is_terminal(&std::io::stderr());
            let record = collect::collect(&collect::CollectOptions { scene, out: out.clone(), subset, progress })?;
            let mut s = record.clone();
            s.as_object_mut().expect("object").remove("trajectories");
            s["out"] = json!(out.display().to_string());
            println!("{s}");
            Ok(())
        }
        SimCommand::Rollout(a) => {
            let device = crate::device::init(&a.device, a.threads, a.precision)?;
            let driver = match a.policy {
                DriverKind::Expert => rollout::Driver::Expert,
                DriverKind::Policy => {
                    let weights = a.weights.clone().ok_or_else(|| Error::Input("--policy policy needs --weights WEIGHTS (or use --policy expert)".into()))?;
                    let segment = crate::pipeline::Segment::new(a.segment, a.redetect_every);
                    let mut config = PolicyConfig { threshold: a.threshold, segment, ..PolicyConfig::default() };
                    config.aux_stop.enabled = !a.no_aux_stop;
                    if a.mask_iou {
                        config.aux_stop.iou = IouKind::Mask;
                    }
                    let perception = match a.perception {
                        PerceptionKind::Models => rollout::Perception::Models,
                        PerceptionKind::GroundTruth => rollout::Perception::GroundTruth,
                    };
                    rollout::Driver::Policy { weights, perception, config }
                }
            };
            let opts = rollout::RolloutOptions {
                scene: a.scene,
                out: a.out,
                driver,
                starts: rollout::parse_starts(&a.starts)?,
                max_steps: a.max_steps,
                tau_com: a.tau_com,
                dataset: a.dataset,
                perturb: perturb::Perturbation::parse(&a.perturb)?,
                seed: a.seed,
                collisions: !a.no_collisions,
                progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
                force: a.force,
            };
            let (summary, table) = rollout::rollout(&opts, &device)?;
            print!("{table}");
            eprintln!("{summary}");
            Ok(())
        }
        SimCommand::Experiment(a) => {
            let r = experiment::run(a)?;
            println!("{r}");
            Ok(())
        }
        SimCommand::Render { scene, pose, out, repeat, force } => {
            let scene = Scene::load(&scene)?;
            let pose = match pose.as_deref() {
                None => scene.goal,
                Some(&[x, y, _]) if [x, y].iter().all(|v| v.is_finite()) && !scene.contains(x, y) => {
                    let r = &scene.spec.room;
                    return Err(Error::Input(format!("--pose {x},{y}: outside the room ({:?} .. {:?})", r.min, r.max)));
                }
                Some(&[x, y, yaw]) if [x, y, yaw].iter().all(|v| v.is_finite()) => Pose { x, y, yaw: yaw.to_radians() },
                Some(&[x, y, yaw]) => return Err(Error::Input(format!("--pose {x},{y},{yaw}: expected finite numbers (x,y,yaw_deg)"))),
                Some(v) => return Err(Error::Input(format!("--pose: {} values, expected 3 (x,y,yaw_deg)", v.len()))),
            };
            crate::output::check_apart("--out", &out, &[("scene", &scene.path)])?;
            crate::output::fresh_dir("--out", &out, force)?;
            let mut times = Vec::new();
            let mut r = None;
            for _ in 0..repeat.max(1) {
                let t = Instant::now();
                r = Some(render::render(&scene, &pose));
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let r = r.expect("rendered once");
            for (i, v) in r.views.iter().enumerate() {
                crate::output::write_png(&out.join(format!("{i}.png")), v.image.as_raw(), v.image.width(), v.image.height(), image::ExtendedColorType::Rgb8)?;
            }
            let m = r.target_mask();
            let img = crate::pipeline::debug::mask_image(&m);
            crate::output::write_png(&out.join("mask.png"), img.as_raw(), img.width(), img.height(), image::ExtendedColorType::L8)?;
            times.sort_by(f64::total_cmp);
            println!(
                "{}",
                json!({
                    "pose": {"x": pose.x, "y": pose.y, "yaw_deg": pose.yaw.to_degrees()},
                    "triangles": scene.triangles.len(),
                    "mask_pixels": m.count(),
                    "mask_box": m.tight_box().map(|b| [b.x1, b.y1, b.x2, b.y2]),
                    "render_ms_median": times[times.len() / 2],
                    "render_ms_min": times[0],
                    "repeat": times.len(),
                    "threads": rayon::current_num_threads(),
                    "out": out.display().to_string(),
                })
            );
            Ok(())
        }
    }
}
