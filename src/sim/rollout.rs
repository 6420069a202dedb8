//! `lastmeter sim rollout`: closed-loop episodes from the paper's evaluation starts, scored as
//! SPEC.md §4 does.
//!
//! Per start: the robot is placed at the start pose; each step renders the four views (JPEG
//! round trip, as recorded images are), the driver picks an action, the base moves by it. The
//! driver is the real [`Policy`] (its goal set once from the goal pose's views; the auxiliary
//! stop; 2 consecutive stops end the episode) or the expert. With `--perception ground-truth`
//! the renderer's target mask replaces OWLv2 + SAM2 ([`Policy::step_with_mask`]); DINOv2 and the
//! decoder still run. `--max-steps` stands for the 100 s limit: an episode that has not stopped
//! by then is a failure.
//!
//! Metrics, from the final pose (in the goal frame) and the final observation's ground-truth
//! mask (whatever the perception, so they measure the pose, not the detector):
//! - translation success: stopped, and within 0.3 m of the goal;
//! - edge alignment: translation success and |yaw error| <= 8°;
//! - object alignment: translation success and d_CoM <= tau_CoM (centre of mass of the target's
//!   mask in the final vs the goal panorama; tau_CoM from the training trajectories' final
//!   observations: `--tau-com`, else the collection record of `--dataset`, else computed here
//!   from the expert's trajectories from all 715 training starts).

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;
use serde_json::{Value, json};

use super::collect::{self, RECORD_FILE, com_distance, jpeg_bytes};
use super::expert::{self, Start};
use super::render;
use super::scene::{Pose, Scene};
use crate::error::{Error, Result};
use crate::pipeline::views::decode_view;
use crate::pipeline::{Episode, Mask, Policy, PolicyConfig, ViewSet};

/// Translation success radius, metres (SPEC.md §4).
pub const TRANSLATION_TOLERANCE_M: f64 = 0.3;
/// Edge alignment yaw tolerance, degrees (the paper; the released rollout code uses < 0.15 rad).
pub const YAW_TOLERANCE_DEG: f64 = 8.0;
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

/// Who drives.
#[derive(Debug, Clone)]
pub enum Driver {
    /// The expert of SPEC.md §3 (knows the pose).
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
}

/// One episode's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    /// The start.
    pub start: Start,
    /// Steps taken (policy calls).
    pub steps: usize,
    /// Ended by 2 consecutive stops within the limit.
    pub stopped: bool,
    /// Final pose in the goal frame: x, y (m), yaw (deg).
    pub final_error: [f64; 3],
    /// Distance to the goal, metres.
    pub translation_error_m: f64,
    /// |yaw error|, degrees.
    pub yaw_error_deg: f64,
    /// d_CoM of the final observation, panorama pixels (`None`: the target is not visible).
    pub d_com_px: Option<f64>,
    /// Stopped within 0.3 m.
    pub translation_success: bool,
    /// And |yaw| <= 8°.
    pub edge_alignment: bool,
    /// And d_CoM <= tau_CoM.
    pub object_alignment: bool,
    /// Poses visited (world frame), the start first, the final pose last.
    pub path: Vec<Pose>,
    /// Actions taken, classes `[x, y, theta]`.
    pub actions: Vec<[usize; 3]>,
}

/// Views the policy sees: the render through JPEG, as collected datasets store them.
fn observed_views(r: &render::Render) -> Result<ViewSet> {
    let views = r
        .views
        .iter()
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

fn tau_from_dataset(dir: &Path) -> Result<f64> {
    let p = dir.join(RECORD_FILE);
    let text = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| Error::Json { path: p.clone(), source: e })?;
    v["tau_com_px"].as_f64().ok_or_else(|| Error::Input(format!("{}: no number `tau_com_px`", p.display())))
}

/// Runs every episode; writes `rollouts.json`, `table.txt` and `paths.png` to `out`; returns the JSON.
pub fn rollout(opts: &RolloutOptions, device: &burn::tensor::Device) -> Result<Value> {
    let started = Instant::now();
    let scene = Scene::load(&opts.scene)?;
    if opts.max_steps == 0 {
        return Err(Error::Input("--max-steps 0: expected at least 1".into()));
    }
    let tau = match (opts.tau_com, &opts.dataset) {
        (Some(t), _) => t,
        (None, Some(d)) => tau_from_dataset(d)?,
        (None, None) => {
            eprintln!("sim rollout: computing tau_CoM from the expert's 715 training trajectories (pass --tau-com or --dataset to skip)");
            tau_com_from_training(&scene)?
        }
    };
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::io(&opts.out, e))?;
    let goal = scene.goal;
    let goal_render = render::render(&scene, &goal);
    let goal_mask = goal_render.target_mask();

    let mut policy = match &opts.driver {
        Driver::Expert => None,
        Driver::Policy { weights, perception, config } => {
            let mut p = Policy::load(weights, device, *config)?;
            let gv = observed_views(&goal_render)?;
            let g = match perception {
                Perception::GroundTruth => p.set_goal_with_mask(&gv, scene.prompt(), &goal_mask)?,
                Perception::Models => p.set_goal(&gv, scene.prompt())?,
            };
            if g.observation.detection.is_none() {
                eprintln!("sim rollout: warning: nothing detected in the goal views");
            }
            Some((p, *perception))
        }
    };

    let (mut render_s, mut renders, mut policy_s) = (0.0f64, 0usize, 0.0f64);
    let mut episodes = Vec::new();
    for (k, start) in opts.starts.iter().enumerate() {
        let mut pose = start.pose(&goal);
        let mut path = vec![pose];
        let mut actions = Vec::new();
        let mut episode = Episode::new(2, None);
        if let Some((p, _)) = policy.as_mut() {
            p.reset();
        }
        let mut stopped = false;
        let mut last_mask: Option<Mask> = None;
        for _ in 0..opts.max_steps {
            let t = Instant::now();
            let r = render::render(&scene, &pose);
            render_s += t.elapsed().as_secs_f64();
            renders += 1;
            let mask = r.target_mask();
            let t = Instant::now();
            let (action, done) = match policy.as_mut() {
                None => {
                    let a = expert::expert_action(&pose, &goal);
                    (a, episode.observe(a, std::time::Duration::ZERO).is_done())
                }
                Some((p, perception)) => {
                    let views = observed_views(&r)?;
                    let o = match perception {
                        Perception::GroundTruth => p.step_with_mask(&views, &mask)?,
                        Perception::Models => p.step(&views)?,
                    };
                    (o.action, o.episode.is_done())
                }
            };
            policy_s += t.elapsed().as_secs_f64();
            actions.push(action.classes());
            pose = pose.step(action);
            path.push(pose);
            last_mask = Some(mask);
            if done {
                stopped = true;
                break;
            }
        }
        // The final observation: the last one seen when the episode stopped (a stop does not
        // move), else a fresh one at the pose the last action reached.
        let final_mask = match (stopped, last_mask) {
            (true, Some(m)) => m,
            _ => render::target_mask(&scene, &pose),
        };
        let e = pose.relative_to(&goal);
        let trans = e.x.hypot(e.y);
        let yaw = e.yaw.abs().to_degrees();
        let d_com = com_distance(&final_mask, &goal_mask);
        let translation_success = stopped && trans <= TRANSLATION_TOLERANCE_M;
        let ep = EpisodeResult {
            start: *start,
            steps: actions.len(),
            stopped,
            final_error: [e.x, e.y, e.yaw.to_degrees()],
            translation_error_m: trans,
            yaw_error_deg: yaw,
            d_com_px: d_com,
            translation_success,
            edge_alignment: translation_success && yaw <= YAW_TOLERANCE_DEG,
            object_alignment: translation_success && d_com.is_some_and(|d| d <= tau),
            path,
            actions,
        };
        eprintln!(
            "sim rollout: {}/{} r {} angle {} heading {}: {} steps, {}, error {:.3} m {:.1}°, edge {}, object {}",
            k + 1,
            opts.starts.len(),
            start.radius,
            start.angle_deg,
            start.heading_deg,
            ep.steps,
            if ep.stopped { "stopped" } else { "step limit" },
            trans,
            yaw,
            ep.edge_alignment,
            ep.object_alignment
        );
        episodes.push(ep);
    }

    let n = episodes.len().max(1) as f64;
    let count = |f: fn(&EpisodeResult) -> bool| episodes.iter().filter(|&e| f(e)).count();
    let (ts, ea, oa, st) = (count(|e| e.translation_success), count(|e| e.edge_alignment), count(|e| e.object_alignment), count(|e| e.stopped));
    let mean = |f: fn(&EpisodeResult) -> f64| episodes.iter().map(f).sum::<f64>() / n;
    let (driver, perception, weights) = match &opts.driver {
        Driver::Expert => ("expert", Value::Null, Value::Null),
        Driver::Policy { weights, perception, .. } => (
            "policy",
            json!(match perception {
                Perception::Models => "models",
                Perception::GroundTruth => "ground-truth",
            }),
            json!(weights.display().to_string()),
        ),
    };
    let steps_total: usize = episodes.iter().map(|e| e.steps).sum();
    let summary = json!({
        "scene": scene.path.display().to_string(),
        "driver": driver,
        "perception": perception,
        "weights": weights,
        "max_steps": opts.max_steps,
        "tau_com_px": tau,
        "episodes": episodes.len(),
        "translation_success": ts,
        "edge_alignment": ea,
        "object_alignment": oa,
        "stopped": st,
        "translation_success_rate": ts as f64 / n,
        "edge_alignment_rate": ea as f64 / n,
        "object_alignment_rate": oa as f64 / n,
        "mean_steps": mean(|e| e.steps as f64),
        "mean_translation_error_m": mean(|e| e.translation_error_m),
        "mean_yaw_error_deg": mean(|e| e.yaw_error_deg),
        "render_ms_per_step": if renders > 0 { render_s * 1e3 / renders as f64 } else { 0.0 },
        "driver_ms_per_step": if steps_total > 0 { policy_s * 1e3 / steps_total as f64 } else { 0.0 },
        "seconds": started.elapsed().as_secs_f64(),
    });
    let table = table(&episodes, &summary);
    let mut full = summary.clone();
    full["per_start"] = serde_json::to_value(&episodes).expect("json");
    crate::train::write_atomic(&opts.out.join("rollouts.json"), serde_json::to_string_pretty(&full).expect("json").as_bytes())?;
    crate::train::write_atomic(&opts.out.join("table.txt"), table.as_bytes())?;
    super::plot::paths_png(&opts.out.join("paths.png"), &scene, &episodes)?;
    print!("{table}");
    Ok(summary)
}

/// The per-start table and the totals.
fn table(episodes: &[EpisodeResult], s: &Value) -> String {
    let mut t = String::from("radius  angle  heading  steps  stopped  err_m   yaw_deg  d_com_px  trans  edge  object\n");
    let yn = |b: bool| if b { "yes" } else { "no" };
    for e in episodes {
        t.push_str(&format!(
            "{:>6.2} {:>6.0} {:>8.0} {:>6} {:>8} {:>6.3} {:>9.1} {:>9} {:>6} {:>5} {:>7}\n",
            e.start.radius,
            e.start.angle_deg,
            e.start.heading_deg,
            e.steps,
            yn(e.stopped),
            e.translation_error_m,
            e.yaw_error_deg,
            e.d_com_px.map_or("-".to_string(), |d| format!("{d:.1}")),
            yn(e.translation_success),
            yn(e.edge_alignment),
            yn(e.object_alignment)
        ));
    }
    let n = episodes.len();
    let pct = |k: &str| format!("{}/{n} ({:.1}%)", s[k], s[&format!("{k}_rate")].as_f64().unwrap_or(0.0) * 100.0);
    t.push_str(&format!(
        "total: translation {}, edge alignment {}, object alignment {} (tau_CoM {:.1} px), stopped {}/{n}, mean steps {:.1}\n",
        pct("translation_success"),
        pct("edge_alignment"),
        pct("object_alignment"),
        s["tau_com_px"].as_f64().unwrap_or(f64::NAN),
        s["stopped"],
        s["mean_steps"].as_f64().unwrap_or(0.0)
    ));
    t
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
        if f.len() != 3 || f.iter().any(|x| !x.is_finite()) {
            return Err(Error::Input(format!("--starts: {item:?}: expected RADIUS:ANGLE:HEADING (metres, degrees, degrees)")));
        }
        v.push(Start { radius: f[0], angle_deg: f[1], heading_deg: f[2] });
    }
    if v.is_empty() {
        return Err(Error::Input(format!("--starts {s:?}: no starts (eval, train, or R:A:H;R:A:H)")));
    }
    Ok(v)
}
