//! The expert of docs/DESIGN.md (Training) and the paper's start poses.
//!
//! As the reference's `experiment/trajectory_collector.py` computes it: the robot's pose in the
//! goal frame `(x, y, yaw)` (what Spot's localisation reports as the pose relative to the goal
//! waypoint), its position rotated into the robot frame, `e_x = cos(yaw) x + sin(yaw) y`,
//! `e_y = -sin(yaw) x + cos(yaw) y`, `e_yaw = yaw`; per axis, error > 0.1 -> class 0 (move
//! negative), < -0.1 -> class 2, else 1 (metres and radians). An action moves the base by
//! ±0.2 m / ±0.2 rad in its own frame (Spot's body-frame displacement command).
//!
//! Start poses in the goal frame: `x = -r cos(angle)`, `y = r sin(angle)`, `yaw = heading`.

use serde::{Deserialize, Serialize};

use super::scene::Pose;
use crate::pipeline::{Action, Direction};

/// The expert's per-axis threshold (the reference's `DISCRETIZED_TOLERANCE`), metres / radians.
pub const TOLERANCE: f64 = 0.1;

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI { r + t } else { r }
}

impl Pose {
    /// This pose in `frame`'s coordinates.
    pub fn relative_to(&self, frame: &Pose) -> Pose {
        let (dx, dy) = (self.x - frame.x, self.y - frame.y);
        let (s, c) = frame.yaw.sin_cos();
        Pose { x: c * dx + s * dy, y: -s * dx + c * dy, yaw: wrap_angle(self.yaw - frame.yaw) }
    }

    /// The world pose of `local`, given in this pose's frame.
    pub fn compose(&self, local: &Pose) -> Pose {
        let (s, c) = self.yaw.sin_cos();
        Pose { x: self.x + c * local.x - s * local.y, y: self.y + s * local.x + c * local.y, yaw: wrap_angle(self.yaw + local.yaw) }
    }

    /// The pose after executing `action` (a displacement in the robot's own frame; stop stays).
    pub fn step(&self, action: Action) -> Pose {
        let d = action.displacement();
        self.compose(&Pose { x: d.x_m, y: d.y_m, yaw: d.theta_rad })
    }
}

/// The expert's error `(e_x, e_y, e_yaw)`: the robot's offset from the goal in the robot frame, and its yaw offset.
pub fn pose_error(robot: &Pose, goal: &Pose) -> [f64; 3] {
    let p = robot.relative_to(goal);
    let (s, c) = p.yaw.sin_cos();
    [c * p.x + s * p.y, -s * p.x + c * p.y, p.yaw]
}

/// The expert's action at `robot` for `goal`.
pub fn expert_action(robot: &Pose, goal: &Pose) -> Action {
    let e = pose_error(robot, goal);
    let d = |v: f64| {
        if v > TOLERANCE {
            Direction::Negative
        } else if v < -TOLERANCE {
            Direction::Positive
        } else {
            Direction::Zero
        }
    };
    Action { x: d(e[0]), y: d(e[1]), theta: d(e[2]) }
}

/// A start: radial distance, approach angle and heading, relative to the goal pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Start {
    /// Metres.
    pub radius: f64,
    /// Degrees.
    pub angle_deg: f64,
    /// Degrees.
    pub heading_deg: f64,
}

impl Start {
    /// The world pose of this start for `goal`.
    pub fn pose(&self, goal: &Pose) -> Pose {
        let a = self.angle_deg.to_radians();
        goal.compose(&Pose { x: -self.radius * a.cos(), y: self.radius * a.sin(), yaw: self.heading_deg.to_radians() })
    }
}

/// Every combination, radius outermost, then angle, then heading (the reference's loop order).
fn grid(radii: &[f64], angles: &[f64], headings: &[f64]) -> Vec<Start> {
    let mut v = Vec::new();
    for &radius in radii {
        for &angle_deg in angles {
            for &heading_deg in headings {
                v.push(Start { radius, angle_deg, heading_deg });
            }
        }
    }
    v
}

/// The paper's 715 training starts: radii {0.3, 0.45, 0.6, 0.9, 1.2} m, approach angles
/// -90°..90° by 15°, headings -150°..150° by 30°.
pub fn training_starts() -> Vec<Start> {
    let angles: Vec<f64> = (-6..=6).map(|i| f64::from(i) * 15.0).collect();
    let headings: Vec<f64> = (-5..=5).map(|i| f64::from(i) * 30.0).collect();
    grid(&[0.3, 0.45, 0.6, 0.9, 1.2], &angles, &headings)
}

/// The paper's 49 evaluation starts: radius 1.0 m, approach angles [80, 50, 25, 0, -25, -50, -80]°,
/// headings [135, 90, 45, 0, -45, -90, -135]°.
pub fn evaluation_starts() -> Vec<Start> {
    let v = [80.0, 50.0, 25.0, 0.0, -25.0, -50.0, -80.0];
    let h = [135.0, 90.0, 45.0, 0.0, -45.0, -90.0, -135.0];
    grid(&[1.0], &v, &h)
}

/// `n` of `all`, evenly spread over the list (all of it when `n >= all.len()`), keeping
/// their indices: `--subset` keeps the spread of radii, angles and headings.
pub fn subset<T: Copy>(all: &[T], n: usize) -> Vec<(usize, T)> {
    if n >= all.len() {
        return all.iter().copied().enumerate().collect();
    }
    (0..n).map(|i| i * all.len() / n).map(|k| (k, all[k])).collect()
}

/// The expert's trajectory from `start` to its first stop (included), at most `max_steps` poses.
/// `None` when it does not stop within that many steps.
pub fn expert_trajectory(start: &Pose, goal: &Pose, max_steps: usize) -> Option<Vec<(Pose, Action)>> {
    let mut pose = *start;
    let mut out = Vec::new();
    for _ in 0..max_steps {
        let a = expert_action(&pose, goal);
        out.push((pose, a));
        if a.is_stop() {
            return Some(out);
        }
        pose = pose.step(a);
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn start_counts_and_layout() {
        assert_eq!(training_starts().len(), 715);
        assert_eq!(evaluation_starts().len(), 49);
        let g = Pose { x: -0.9, y: 0.0, yaw: 0.0 };
        // Approach angle 0: straight behind the goal, facing the same way.
        let p = Start { radius: 1.0, angle_deg: 0.0, heading_deg: 0.0 }.pose(&g);
        assert!((p.x + 1.9).abs() < 1e-12 && p.y.abs() < 1e-12);
        assert_eq!(expert_action(&p, &g).classes(), [2, 1, 1], "behind the goal: move forward");
        let p = Start { radius: 1.0, angle_deg: 90.0, heading_deg: 0.0 }.pose(&g);
        assert_eq!(expert_action(&p, &g).classes(), [1, 0, 1], "left of the goal: move right");
        let p = Pose { yaw: 0.5, ..g };
        assert_eq!(expert_action(&p, &g).classes(), [1, 1, 0], "turned left: turn right");
    }

    #[test]
    fn expert_reaches_tolerance_from_every_training_start() {
        let g = Pose { x: 0.3, y: -0.2, yaw: 0.7 };
        for s in training_starts() {
            let t = expert_trajectory(&s.pose(&g), &g, 100).unwrap_or_else(|| panic!("{s:?}: no stop in 100 steps"));
            let last = t.last().unwrap().0.relative_to(&g);
            assert!(t.len() >= 2, "{s:?}");
            assert!(last.x.hypot(last.y) <= 0.2 && last.yaw.abs() <= 6f64.to_radians(), "{s:?}: ends at {last:?}");
        }
    }
}
