//! `lastmeter sim rollout`: closed-loop episodes from the paper's evaluation starts, scored as
//! docs/DESIGN.md (Evaluation) does.
//!
//! Per start: the robot is placed at the start pose; each step renders the four views (JPEG
//! round trip, as recorded images are), the driver picks an action, the base moves by it. The
//! driver is the real [`Policy`] (its goal set once from the goal pose's views; the auxiliary
//! stop; 2 consecutive stops end the episode) or the expert. With `--perception ground-truth`
//! the renderer's target mask replaces OWLv2 + SAM2 ([`Policy::step_with_mask`]); DINOv2 and the
//! decoder still run. `--max-steps` stands for the 100 s limit: an episode that has not stopped
//! by then is a failure.
//!
//! Every motion is checked for collisions of Spot's footprint with the walls and the objects
//! ([`super::collision`]); a collision ends the episode as a failure (`--no-collisions` turns
//! the check off). `--perturb` adds the paper's failure causes ([`super::perturb`]).
//!
//! Metrics ([`super::metrics`]), from the final pose (in the goal frame) and the final
//! observation's ground-truth mask (whatever the perception, so they measure the pose, not the
//! detector); tau_CoM from the training trajectories' final observations: `--tau-com`, else the
//! collection record of `--dataset`, else computed here from the expert's trajectories from all
//! 715 training starts.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::{Value, json};

use super::collect::{self, RECORD_FILE, com_distance, jpeg_bytes};
use super::collision::{self, Hit};
use super::expert::{self, Start};
use super::metrics::{self, EpisodeResult};
use super::perturb::Perturbation;
use super::render::{self, Render};
use super::scene::{Pose, Scene};
use crate::error::{Error, Result};
use crate::pipeline::views::decode_view;
use crate::pipeline::{Action, Episode, Mask, Policy, PolicyConfig, ViewSet};

pub use super::metrics::{TRANSLATION_TOLERANCE_M, YAW_TOLERANCE_DEG};

/// Default step limit standing for the 100 s limit (about 3.3 s per step on the robot: inference,
/// the displacement command and the reference's 1 s pause).
pub const DEFAULT_MAX_STEPS: usize = 30;

/// Where the target's mask comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Perception {
    /// OWLv2 + SAM2, as deployed.
    Models,
    /// The renderer's ground-truth mask (box = its tight box).
    GroundTruth,
}

impl Perception {
    /// `models` or `ground-truth`.
    pub fn name(self) -> &'static str {
        match self {
            Perception::Models => "models",
            Perception::GroundTruth => "ground-truth",
        }
    }
}

/// Where the policy's mask comes from (the `--perception` option).
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum PerceptionKind {
    /// OWLv2 + SAM2.
    Models,
    /// The renderer's target mask (box = its tight box); DINOv2 and the decoder still run.
    GroundTruth,
}

/// Who drives.
#[derive(Debug, Clone)]
pub enum Driver {
    /// The expert of docs/DESIGN.md (Training) (knows the pose).
    Expert,
    /// The learned policy of a weights directory.
    Policy {
        /// `WEIGHTS/{dinov2,owlv2,sam2,decoder}`.
        weights: PathBuf,
        /// Mask source.
        perception: Perception,
        /// The rules around the models.
        config: PolicyConfig,
    },
}

/// Options of `sim rollout`.
#[derive(Debug, Clone)]
pub struct RolloutOptions {
    /// The scene file.
    pub scene: PathBuf,
    /// Output directory: rollouts.json, table.txt, paths.png.
    pub out: PathBuf,
    /// Who drives.
    pub driver: Driver,
    /// Starts (default: the 49 evaluation starts).
    pub starts: Vec<Start>,
    /// Steps per episode at most.
    pub max_steps: usize,
    /// tau_CoM in panorama pixels, if known.
    pub tau_com: Option<f64>,
    /// A collected dataset whose record gives tau_CoM.
    pub dataset: Option<PathBuf>,
    /// What the policy's observations suffer.
    pub perturb: Perturbation,
    /// Seed of the perturbations' draws.
    pub seed: u64,
    /// Collisions end episodes (the default).
    pub collisions: bool,
    /// Draw a progress bar (on a terminal).
    pub progress: bool,
    /// Replace an earlier rollout in `out` (otherwise a non-empty `out` is refused).
    pub force: bool,
}

/// Views the policy sees: the render through JPEG, as collected datasets store them.
fn observed_views(r: &Render) -> Result<ViewSet> {
    use rayon::prelude::*;
    let views = r
        .views
        .par_iter()
        .enumerate()
        .map(|(i, v)| {
            let name = PathBuf::from(format!("<rendered view {i}>"));
            decode_view(&jpeg_bytes(&v.image, &name)?, &name)
        })
        .collect::<Result<Vec<_>>>()?;
    ViewSet::new(views)
}

/// tau_CoM of the expert's trajectories from all 715 training starts (ground-truth masks).
pub fn tau_com_from_training(scene: &Scene) -> Result<f64> {
    let goal = scene.goal;
    let gm = render::target_mask(scene, &goal);
    let mut tau: Option<f64> = None;
    for s in expert::training_starts() {
        let t = expert::expert_trajectory(&s.pose(&goal), &goal, collect::MAX_EXPERT_STEPS)
            .ok_or_else(|| Error::Input(format!("{s:?}: the expert did not stop")))?;
        let m = render::target_mask(scene, &t.last().expect("a step").0);
        if let Some(d) = com_distance(&m, &gm) {
            tau = Some(tau.map_or(d, |t| t.max(d)));
        }
    }
    tau.ok_or_else(|| Error::Input(format!("{}: the target is never visible at the end of a training trajectory", scene.path.display())))
}

/// tau_CoM from a `sim collect` dataset's record.
pub fn tau_from_dataset(dir: &Path) -> Result<f64> {
    let p = dir.join(RECORD_FILE);
    let text = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| Error::Json { path: p.clone(), source: e })?;
    v["tau_com_px"].as_f64().ok_or_else(|| Error::Input(format!("{}: no number `tau_com_px`", p.display())))
}

/// A driver ready to run episodes: the expert, or a policy with its goal set.
pub enum Pilot {
    /// The expert.
    Expert,
    /// A loaded policy and its mask source.
    Policy(Box<Policy>, Perception),
}

impl Pilot {
    /// Loads `driver` for `scene` (a policy's goal from the goal pose's views, under the scene's own light).
    pub fn load(driver: &Driver, scene: &Scene, device: &burn::tensor::Device) -> Result<Self> {
        match driver {
            Driver::Expert => Ok(Pilot::Expert),
            Driver::Policy { weights, perception, config } => {
                let mut p = Policy::load(weights, device, *config)?;
                let goal_render = render::render(scene, &scene.goal);
                let gv = observed_views(&goal_render)?;
                let g = match perception {
                    Perception::GroundTruth => p.set_goal_with_mask(&gv, scene.prompt(), &goal_render.target_mask())?,
                    Perception::Models => p.set_goal(&gv, scene.prompt())?,
                };
                if g.observation.detection.is_none() {
                    eprintln!("sim rollout: warning: nothing detected in the goal views");
                }
                Ok(Pilot::Policy(Box::new(p), *perception))
            }
        }
    }
}

/// A state an episode visits, as a recorder (DAgger's collection) sees it.
pub struct Visit<'a> {
    /// The render at the pose, under the scene's light (what a collection records).
    pub render: &'a Render,
    /// The pose (world frame).
    pub pose: Pose,
    /// The expert's action there.
    pub expert: Action,
    /// Step index in the episode.
    pub step: usize,
}

/// The fixed parts of a set of episodes in one scene.
pub struct Course<'a> {
    /// The scene.
    pub scene: &'a Scene,
    /// The scene the current views are rendered in (a dimmed light), when it differs.
    pub observed: Option<Scene>,
    /// The goal's ground-truth mask.
    pub goal_mask: Mask,
    /// tau_CoM.
    pub tau: f64,
    /// Step limit.
    pub max_steps: usize,
    /// Perturbations of the policy's observations.
    pub perturb: Perturbation,
    /// Seed of their draws.
    pub seed: u64,
    /// Whether collisions end episodes.
    pub collisions: bool,
}

impl<'a> Course<'a> {
    /// The course of `scene` with these settings.
    pub fn new(scene: &'a Scene, tau: f64, max_steps: usize, perturb: Perturbation, seed: u64, collisions: bool) -> Result<Self> {
        if max_steps == 0 {
            return Err(Error::Input("--max-steps 0: expected at least 1".into()));
        }
        Ok(Course { scene, observed: perturb.observed_scene(scene), goal_mask: render::target_mask(scene, &scene.goal), tau, max_steps, perturb, seed, collisions })
    }

    /// Runs one episode from `start` (number `index` of the set, for the perturbations' draws),
    /// calling `visit` at every state before the driver acts.
    pub fn episode(&self, pilot: &mut Pilot, index: usize, start: &Start, visit: &mut dyn FnMut(Visit) -> Result<()>) -> Result<EpisodeResult> {
        let (scene, goal) = (self.scene, self.scene.goal);
        check_start(scene, start)?;
        let mut pose = start.pose(&goal);
        let mut path = vec![pose];
        let mut actions = Vec::new();
        let mut episode = Episode::new(2, None);
        if let Pilot::Policy(p, _) = pilot {
            p.reset();
        }
        let (mut stopped, mut collision) = (false, None::<Hit>);
        if self.collisions {
            collision = collision::hit_at(scene, &pose);
        }
        let mut last_mask: Option<Mask> = None;
        let mut aux_stops = Vec::new();
        for step in 0..self.max_steps {
            if collision.is_some() {
                break;
            }
            let r = render::render(scene, &pose);
            let mask = r.target_mask();
            let expert_action = expert::expert_action(&pose, &goal);
            visit(Visit { render: &r, pose, expert: expert_action, step })?;
            let (action, done) = match pilot {
                Pilot::Expert => (expert_action, episode.observe(expert_action, std::time::Duration::ZERO).is_done()),
                Pilot::Policy(p, perception) => {
                    let seen = match &self.observed {
                        Some(dim) => render::render(dim, &pose),
                        None => r,
                    };
                    let views = observed_views(&seen)?;
                    let o = match perception {
                        Perception::GroundTruth => p.step_with_mask(&views, &self.perturb.mask(&mask, self.seed, index, step))?,
                        Perception::Models => p.step(&views)?,
                    };
                    if o.aux_stop() {
                        aux_stops.push(step);
                    }
                    (o.action, o.episode.is_done())
                }
            };
            actions.push(action.classes());
            let next = pose.step(action);
            if self.collisions {
                collision = collision::hit_along(scene, &pose, &next);
            }
            pose = next;
            path.push(pose);
            last_mask = Some(mask);
            if done && collision.is_none() {
                stopped = true;
                break;
            }
        }
        // The final observation: the last one seen when the episode stopped (a stop does not
        // move), else a fresh one at the pose the last action reached.
        let final_mask = match (stopped, last_mask) {
            (true, Some(m)) => m,
            _ => render::target_mask(scene, &pose),
        };
        let d_com = com_distance(&final_mask, &self.goal_mask);
        let mut result = EpisodeResult::score(*start, path, actions, stopped, collision, pose.relative_to(&goal), d_com, self.tau);
        result.aux_stops = aux_stops;
        Ok(result)
    }
}

/// Refuses a start outside the room.
pub fn check_start(scene: &Scene, start: &Start) -> Result<()> {
    let p = start.pose(&scene.goal);
    if scene.contains(p.x, p.y) {
        return Ok(());
    }
    let r = &scene.spec.room;
    Err(Error::Input(format!(
        "start {}:{}:{} (radius:angle:heading): at ({:.2}, {:.2}), outside the room ({:?} .. {:?})",
        start.radius, start.angle_deg, start.heading_deg, p.x, p.y, r.min, r.max
    )))
}

/// tau_CoM for `opts`: given, from the dataset's record, or computed.
fn tau_for(opts: &RolloutOptions, scene: &Scene) -> Result<f64> {
    match (opts.tau_com, &opts.dataset) {
        (Some(t), _) if t.is_finite() && t > 0.0 => Ok(t),
        (Some(t), _) => Err(Error::Input(format!("--tau-com {t}: expected a positive number of pixels"))),
        (None, Some(d)) => tau_from_dataset(d),
        (None, None) => {
            eprintln!("sim rollout: computing tau_CoM from the expert's 715 training trajectories (pass --tau-com or --dataset to skip)");
            tau_com_from_training(scene)
        }
    }
}

/// Runs every episode; writes `rollouts.json`, `table.txt` and `paths.png` to `out`; returns
/// the totals' JSON and the table.
pub fn rollout(opts: &RolloutOptions, device: &burn::tensor::Device) -> Result<(Value, String)> {
    let started = Instant::now();
    let scene = Scene::load(&opts.scene)?;
    if opts.perturb.touches_mask() && matches!(opts.driver, Driver::Policy { perception: Perception::Models, .. }) {
        return Err(Error::Input("--perturb mask-drop / box-jitter perturb the ground-truth mask: use them with --perception ground-truth".into()));
    }
    let mut inputs: Vec<(&str, &Path)> = vec![("scene", &scene.path)];
    if let Driver::Policy { weights, .. } = &opts.driver {
        inputs.push(("weights directory", weights));
    }
    if let Some(d) = &opts.dataset {
        inputs.push(("--dataset", d));
    }
    crate::output::check_apart("--out", &opts.out, &inputs)?;
    if !crate::output::is_empty_dir("--out", &opts.out)? && !opts.force {
        return Err(Error::Input(format!("--out {}: not empty (an earlier rollout?); choose another directory or pass --force to replace it", opts.out.display())));
    }
    for st in &opts.starts {
        check_start(&scene, st)?;
    }
    let tau = tau_for(opts, &scene)?;
    let course = Course::new(&scene, tau, opts.max_steps, opts.perturb, opts.seed, opts.collisions)?;
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::io(&opts.out, e))?;
    let mut pilot = Pilot::load(&opts.driver, &scene, device)?;

    let pb = crate::progress::items(opts.starts.len(), opts.progress, "sim rollout");
    let (mut steps_total, mut render_s) = (0usize, 0.0f64);
    let mut episodes = Vec::new();
    for (k, start) in opts.starts.iter().enumerate() {
        let t = Instant::now();
        let ep = course.episode(&mut pilot, k, start, &mut |_| Ok(()))?;
        render_s += t.elapsed().as_secs_f64();
        steps_total += ep.steps;
        crate::progress::say(
            &pb,
            format!(
                "sim rollout: {}/{} r {} angle {} heading {}: {} steps, {}, error {:.3} m {:.1}°, edge {}, object {}",
                k + 1,
                opts.starts.len(),
                start.radius,
                start.angle_deg,
                start.heading_deg,
                ep.steps,
                match (ep.collision, ep.stopped) {
                    (Some(h), _) => format!("collided with {h}"),
                    (None, true) => "stopped".into(),
                    (None, false) => "step limit".into(),
                },
                ep.translation_error_m,
                ep.yaw_error_deg,
                ep.edge_alignment,
                ep.object_alignment
            ),
        );
        pb.inc(1);
        episodes.push(ep);
    }
    pb.finish_and_clear();

    let (driver, perception, weights, segment) = match &opts.driver {
        Driver::Expert => ("expert", Value::Null, Value::Null, Value::Null),
        Driver::Policy { weights, perception, config } => {
            let segment = match (perception, config.segment) {
                (Perception::GroundTruth, _) => Value::Null,
                (Perception::Models, crate::pipeline::Segment::Detect) => json!("detect"),
                (Perception::Models, crate::pipeline::Segment::Track { redetect_every }) => json!({"track": {"redetect_every": redetect_every}}),
            };
            ("policy", json!(perception.name()), json!(weights.display().to_string()), segment)
        }
    };
    let mut summary = json!({
        "scene": scene.path.display().to_string(),
        "driver": driver,
        "perception": perception,
        "segment": segment,
        "weights": weights,
        "max_steps": opts.max_steps,
        "perturb": opts.perturb.label(),
        "collisions_checked": opts.collisions,
    });
    let totals = metrics::totals(&episodes, tau);
    for (k, v) in totals.as_object().expect("object") {
        summary[k] = v.clone();
    }
    summary["ms_per_step"] = json!(if steps_total > 0 { render_s * 1e3 / steps_total as f64 } else { 0.0 });
    summary["seconds"] = json!(started.elapsed().as_secs_f64());
    let table = metrics::table(&episodes, &summary);
    let mut full = summary.clone();
    full["per_start"] = serde_json::to_value(&episodes).expect("json");
    crate::output::write_atomic(&opts.out.join("rollouts.json"), serde_json::to_string_pretty(&full).expect("json").as_bytes())?;
    crate::output::write_atomic(&opts.out.join("table.txt"), table.as_bytes())?;
    super::plot::paths_png(&opts.out.join("paths.png"), &scene, &episodes)?;
    Ok((summary, table))
}

/// Parses `--starts`: `eval` (the 49), `train` (the 715), or `R:A:H;R:A:H;...` (metres, degrees).
pub fn parse_starts(s: &str) -> Result<Vec<Start>> {
    match s {
        "eval" => return Ok(expert::evaluation_starts()),
        "train" => return Ok(expert::training_starts()),
        _ => {}
    }
    let mut v = Vec::new();
    for item in s.split(';').map(str::trim).filter(|i| !i.is_empty()) {
        let f: Vec<f64> = item
            .split(':')
            .map(|x| x.trim().parse::<f64>().map_err(|_| Error::Input(format!("--starts: {item:?}: {x:?} is not a number (RADIUS:ANGLE:HEADING)"))))
            .collect::<Result<_>>()?;
        if f.len() != 3 || f.iter().any(|x| !x.is_finite()) || f[0] < 0.0 {
            return Err(Error::Input(format!("--starts: {item:?}: expected RADIUS:ANGLE:HEADING (metres >= 0, degrees, degrees)")));
        }
        v.push(Start { radius: f[0], angle_deg: f[1], heading_deg: f[2] });
    }
    if v.is_empty() {
        return Err(Error::Input(format!("--starts {s:?}: no starts (eval, train, or R:A:H;R:A:H)")));
    }
    Ok(v)
}
