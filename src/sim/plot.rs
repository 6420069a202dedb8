//! The top-down PNG of a rollout: room, objects, the goal pose with its 0.3 m circle, and
//! every episode's path (a dot at the start, a short heading tick at the end: green when the
//! episode met edge alignment, red when not, black when it collided).

use std::path::Path;

use image::{Rgb, RgbImage};

use super::metrics::EpisodeResult;
use super::scene::{Scene, TARGET_ID};
use crate::error::{Error, Result};

/// Pixels per metre.
const SCALE: f64 = 120.0;
const MARGIN: f64 = 20.0;

struct Canvas {
    img: RgbImage,
    x0: f64,
    y1: f64,
}

impl Canvas {
    /// World (x, y) to pixel (column, row); +y is up in the picture.
    fn px(&self, x: f64, y: f64) -> (f64, f64) {
        (MARGIN + (x - self.x0) * SCALE, MARGIN + (self.y1 - y) * SCALE)
    }

    fn dot(&mut self, x: f64, y: f64, r: i64, c: Rgb<u8>) {
        let (cx, cy) = self.px(x, y);
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= r * r {
                    self.put(cx as i64 + dx, cy as i64 + dy, c);
                }
            }
        }
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    /// A line in world coordinates, `thick` pixels wide.
    fn line(&mut self, a: (f64, f64), b: (f64, f64), c: Rgb<u8>, thick: i64) {
        let (p, q) = (self.px(a.0, a.1), self.px(b.0, b.1));
        let n = ((q.0 - p.0).abs().max((q.1 - p.1).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (p.0 + (q.0 - p.0) * t, p.1 + (q.1 - p.1) * t);
            for d in 0..thick {
                self.put(x as i64 + d - thick / 2, y as i64, c);
                self.put(x as i64, y as i64 + d - thick / 2, c);
            }
        }
    }
}

/// A distinct colour per episode (hue around the circle).
fn hue(i: usize, n: usize) -> Rgb<u8> {
    let h = i as f64 / n.max(1) as f64 * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as usize {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    let f = |v: f64| (v * 180.0 + 30.0) as u8;
    Rgb([f(r), f(g), f(b)])
}

/// Writes the PNG.
pub fn paths_png(path: &Path, scene: &Scene, episodes: &[EpisodeResult]) -> Result<()> {
    let r = &scene.spec.room;
    let (w, h) = ((r.max[0] - r.min[0]) * SCALE + 2.0 * MARGIN, (r.max[1] - r.min[1]) * SCALE + 2.0 * MARGIN);
    let mut c = Canvas { img: RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255])), x0: r.min[0], y1: r.max[1] };
    // Floor and walls.
    let corners = [(r.min[0], r.min[1]), (r.max[0], r.min[1]), (r.max[0], r.max[1]), (r.min[0], r.max[1])];
    for i in 0..4 {
        c.line(corners[i], corners[(i + 1) % 4], Rgb([60, 60, 60]), 3);
    }
    // Objects: their floor footprints.
    for (fp, id) in &scene.footprints {
        let col = if *id == TARGET_ID { Rgb([60, 170, 80]) } else { Rgb([170, 170, 170]) };
        let (p, q) = (c.px(fp[0], fp[3]), c.px(fp[2], fp[1]));
        for y in p.1 as i64..=q.1 as i64 {
            for x in p.0 as i64..=q.0 as i64 {
                c.put(x, y, col);
            }
        }
    }
    // Goal: the 0.3 m success circle and its heading.
    let g = scene.goal;
    for k in 0..360 {
        let a = f64::from(k).to_radians();
        let (x, y) = (g.x + 0.3 * a.cos(), g.y + 0.3 * a.sin());
        let (px, py) = c.px(x, y);
        c.put(px as i64, py as i64, Rgb([200, 0, 0]));
    }
    c.line((g.x, g.y), (g.x + 0.25 * g.yaw.cos(), g.y + 0.25 * g.yaw.sin()), Rgb([200, 0, 0]), 3);
    for (i, e) in episodes.iter().enumerate() {
        let col = hue(i, episodes.len());
        for s in e.path.windows(2) {
            c.line((s[0].x, s[0].y), (s[1].x, s[1].y), col, 2);
        }
        let (a, z) = (e.path[0], *e.path.last().expect("a pose"));
        c.dot(a.x, a.y, 3, col);
        let end = match (e.collision, e.edge_alignment) {
            (Some(_), _) => Rgb([0, 0, 0]),
            (None, true) => Rgb([0, 150, 0]),
            (None, false) => Rgb([220, 0, 0]),
        };
        c.dot(z.x, z.y, 2, end);
        c.line((z.x, z.y), (z.x + 0.12 * z.yaw.cos(), z.y + 0.12 * z.yaw.sin()), end, 2);
    }
    c.img.save_with_format(path, image::ImageFormat::Png).map_err(|e| Error::Input(format!("{}: cannot write PNG: {e}", path.display())))
}
