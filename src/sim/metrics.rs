//! One episode's outcome and docs/DESIGN.md (Evaluation)'s metrics over many: what `sim rollout` writes and
//! `sim experiment` tabulates (a leaf module: the rollout, the plot and the report read it).
//!
//! - translation success: stopped (2 consecutive stops within the step limit), no collision,
//!   and within 0.3 m of the goal;
//! - edge alignment: translation success and |yaw error| <= 8°;
//! - object alignment: translation success and d_CoM <= tau_CoM.

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::collision::Hit;
use super::expert::Start;
use super::scene::Pose;

/// Translation success radius, metres (docs/DESIGN.md (Evaluation)).
pub const TRANSLATION_TOLERANCE_M: f64 = 0.3;
/// Edge alignment yaw tolerance, degrees (the paper; the released rollout code uses < 0.15 rad).
pub const YAW_TOLERANCE_DEG: f64 = 8.0;

/// One episode's outcome.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// The start.
    pub start: Start,
    /// Steps taken (policy calls).
    pub steps: usize,
    /// Ended by 2 consecutive stops within the limit.
    pub stopped: bool,
    /// What the robot's footprint ran into, which ended the episode as a failure.
    pub collision: Option<Hit>,
    /// Final pose in the goal frame: x, y (m), yaw (deg).
    pub final_error: [f64; 3],
    /// Distance to the goal, metres.
    pub translation_error_m: f64,
    /// |yaw error|, degrees.
    pub yaw_error_deg: f64,
    /// d_CoM of the final observation, panorama pixels (`None`: the target is not visible).
    pub d_com_px: Option<f64>,
    /// Stopped within 0.3 m, no collision.
    pub translation_success: bool,
    /// And |yaw| <= 8°.
    pub edge_alignment: bool,
    /// And d_CoM <= tau_CoM.
    pub object_alignment: bool,
    /// Poses visited (world frame), the start first, the final pose last.
    pub path: Vec<Pose>,
    /// Actions taken, classes `[x, y, theta]`.
    pub actions: Vec<[usize; 3]>,
    /// The steps at which the auxiliary stop fired (the action is then stop, whatever the
    /// decoder said).
    #[serde(default)]
    pub aux_stops: Vec<usize>,
}

impl EpisodeResult {
    /// Scores an episode that ended at `final_pose` (goal frame error `err`).
    #[allow(clippy::too_many_arguments)]
    pub fn score(start: Start, path: Vec<Pose>, actions: Vec<[usize; 3]>, stopped: bool, collision: Option<Hit>, err: Pose, d_com: Option<f64>, tau: f64) -> Self {
        let trans = err.x.hypot(err.y);
        let yaw = err.yaw.abs().to_degrees();
        let translation_success = stopped && collision.is_none() && trans <= TRANSLATION_TOLERANCE_M;
        EpisodeResult {
            start,
            steps: actions.len(),
            stopped,
            collision,
            final_error: [err.x, err.y, err.yaw.to_degrees()],
            translation_error_m: trans,
            yaw_error_deg: yaw,
            d_com_px: d_com,
            translation_success,
            edge_alignment: translation_success && yaw <= YAW_TOLERANCE_DEG,
            object_alignment: translation_success && d_com.is_some_and(|d| d <= tau),
            path,
            actions,
            aux_stops: Vec::new(),
        }
    }

    /// ", by the auxiliary stop" when it fired at the episode's last step.
    fn stopped_by(&self) -> &'static str {
        if self.stopped && self.steps > 0 && self.aux_stops.contains(&(self.steps - 1)) { ", by the auxiliary stop" } else { "" }
    }

    /// Why the episode failed: a cause (`collision`, `no stop`, `position`, `heading`,
    /// `object`) and a few words; `None` when edge and object alignment are both met.
    pub fn failure(&self) -> Option<(&'static str, String)> {
        if let Some(h) = self.collision {
            return Some(("collision", format!("collided with {h}")));
        }
        if !self.stopped {
            return Some(("no stop", "did not stop within the step limit".into()));
        }
        if !self.translation_success {
            return Some(("position", format!("stopped {:.2} m from the goal{}", self.translation_error_m, self.stopped_by())));
        }
        if !self.edge_alignment {
            return Some(("heading", format!("stopped {:.1}° off the goal's heading{}", self.yaw_error_deg, self.stopped_by())));
        }
        if !self.object_alignment {
            return Some(("object", format!("target's centre {} px from the goal view's", self.d_com_px.map_or("-".into(), |d| format!("{d:.0}")))));
        }
        None
    }
}

/// The totals of a set of episodes (the JSON `sim rollout` prints and the report's rows).
pub fn totals(episodes: &[EpisodeResult], tau: f64) -> Value {
    let n = episodes.len().max(1) as f64;
    let count = |f: fn(&EpisodeResult) -> bool| episodes.iter().filter(|&e| f(e)).count();
    let (ts, ea, oa, st, co) = (
        count(|e| e.translation_success),
        count(|e| e.edge_alignment),
        count(|e| e.object_alignment),
        count(|e| e.stopped),
        count(|e| e.collision.is_some()),
    );
    let mean = |f: fn(&EpisodeResult) -> f64| episodes.iter().map(f).sum::<f64>() / n;
    json!({
        "tau_com_px": tau,
        "episodes": episodes.len(),
        "translation_success": ts,
        "edge_alignment": ea,
        "object_alignment": oa,
        "stopped": st,
        "collisions": co,
        "translation_success_rate": ts as f64 / n,
        "edge_alignment_rate": ea as f64 / n,
        "object_alignment_rate": oa as f64 / n,
        "mean_steps": mean(|e| e.steps as f64),
        "mean_translation_error_m": mean(|e| e.translation_error_m),
        "mean_yaw_error_deg": mean(|e| e.yaw_error_deg),
    })
}

/// The per-start table and the totals line.
pub fn table(episodes: &[EpisodeResult], s: &Value) -> String {
    let mut t = String::from("radius  angle  heading  steps  stopped  err_m   yaw_deg  d_com_px  trans  edge  object  collision\n");
    let yn = |b: bool| if b { "yes" } else { "no" };
    for e in episodes {
        t.push_str(&format!(
            "{:>6.2} {:>6.0} {:>8.0} {:>6} {:>8} {:>6.3} {:>9.1} {:>9} {:>6} {:>5} {:>7}  {}\n",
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
            yn(e.object_alignment),
            e.collision.map_or("-".to_string(), |h| h.to_string()),
        ));
    }
    let n = episodes.len();
    let pct = |k: &str| format!("{}/{n} ({:.1}%)", s[k], s[&format!("{k}_rate")].as_f64().unwrap_or(0.0) * 100.0);
    t.push_str(&format!(
        "total: translation {}, edge alignment {}, object alignment {} (tau_CoM {:.1} px), stopped {}/{n}, collisions {}, mean steps {:.1}\n",
        pct("translation_success"),
        pct("edge_alignment"),
        pct("object_alignment"),
        s["tau_com_px"].as_f64().unwrap_or(f64::NAN),
        s["stopped"],
        s["collisions"],
        s["mean_steps"].as_f64().unwrap_or(0.0)
    ));
    t
}
