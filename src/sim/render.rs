//! A small CPU rasterizer: the four body-camera views of a robot pose, and the target's
//! ground-truth mask in panorama pixels.
//!
//! Per view: triangles to camera space, clipped against the near plane (the floor and walls
//! reach behind every camera), projected with the pinhole intrinsics, filled with edge
//! functions at pixel centres, a z-buffer on 1/z, texture coordinates interpolated
//! perspective-correctly (u/z, v/z, 1/z), bilinear texturing, flat Lambert lighting (two-sided,
//! so a wall is lit from the side the camera sees). Everything is f32/f64 arithmetic in a fixed
//! order, so a pose always gives the same pixels: the simulator is deterministic. The four views
//! are independent and render on rayon's pool.

use image::RgbImage;
use rayon::prelude::*;

use super::scene::{Pose, Scene, TARGET_ID};
use crate::error::Result;
use crate::pipeline::Mask;
use crate::vec3::{cross, dot, sub};
use crate::pipeline::views::{NUM_VIEWS, PANORAMA_HEIGHT, PANORAMA_WIDTH, VIEW_HEIGHT, VIEW_WIDTH, ViewSet};

/// Yaw of camera `i` in the robot frame: 0 front, 1 right, 2 back, 3 left (docs/DESIGN.md (One control step)'s view order).
pub const CAMERA_YAW_DEG: [f64; NUM_VIEWS] = [0.0, -90.0, 180.0, 90.0];

/// Colour where nothing was drawn (never visible inside a closed room).
const BACKGROUND: [u8; 3] = [128, 128, 128];

/// One rendered view.
#[derive(Debug, Clone)]
pub struct View {
    /// RGB, 480 x 640.
    pub image: RgbImage,
    /// Object id per pixel (0 room, 1 target, 2.. distractors), row-major.
    pub ids: Vec<u8>,
}

/// The four views of a pose.
#[derive(Debug, Clone)]
pub struct Render {
    /// Views 0..3.
    pub views: Vec<View>,
}

impl Render {
    /// The views as the pipeline takes them.
    pub fn view_set(&self) -> Result<ViewSet> {
        ViewSet::new(self.views.iter().map(|v| v.image.clone()).collect())
    }

    /// The target's mask on the panorama (640 x 1920: the views side by side).
    pub fn target_mask(&self) -> Mask {
        Mask::from_fn(PANORAMA_HEIGHT, PANORAMA_WIDTH, |y, x| self.views[x / VIEW_WIDTH].ids[y * VIEW_WIDTH + x % VIEW_WIDTH] == TARGET_ID)
    }
}

/// A camera: position, orthonormal axes (right, down, forward), intrinsics.
struct Camera {
    pos: [f64; 3],
    right: [f64; 3],
    down: [f64; 3],
    fwd: [f64; 3],
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    near: f64,
}

fn normalize(a: [f64; 3]) -> [f64; 3] {
    let n = dot(a, a).sqrt();
    if n > 0.0 { [a[0] / n, a[1] / n, a[2] / n] } else { a }
}

impl Camera {
    fn new(scene: &Scene, pose: &Pose, view: usize) -> Self {
        let c = &scene.spec.camera;
        let yaw = pose.yaw + CAMERA_YAW_DEG[view].to_radians();
        let pitch = c.pitch_deg.to_radians();
        let fwd = [yaw.cos() * pitch.cos(), yaw.sin() * pitch.cos(), pitch.sin()];
        let right = [yaw.sin(), -yaw.cos(), 0.0];
        let down = cross(fwd, right);
        Camera { pos: [pose.x, pose.y, c.mount_height], right, down, fwd, fx: c.fx, fy: c.fy, cx: c.cx, cy: c.cy, near: c.near }
    }

    /// World point to camera space (x right, y down, z forward).
    fn to_cam(&self, p: [f64; 3]) -> [f64; 3] {
        let d = sub(p, self.pos);
        [dot(d, self.right), dot(d, self.down), dot(d, self.fwd)]
    }
}

/// A clipped vertex: camera-space position and texture coordinates.
#[derive(Clone, Copy)]
struct Vert {
    c: [f64; 3],
    uv: [f32; 2],
}

/// Sutherland-Hodgman against z >= near: a triangle becomes 0, 3 or 4 vertices.
fn clip_near(v: [Vert; 3], near: f64, out: &mut Vec<Vert>) {
    out.clear();
    for i in 0..3 {
        let (a, b) = (v[i], v[(i + 1) % 3]);
        let (ia, ib) = (a.c[2] >= near, b.c[2] >= near);
        if ia {
            out.push(a);
        }
        if ia != ib {
            let t = (near - a.c[2]) / (b.c[2] - a.c[2]);
            let lerp = |x: f64, y: f64| x + (y - x) * t;
            let c = [lerp(a.c[0], b.c[0]), lerp(a.c[1], b.c[1]), near];
            let tf = t as f32;
            let uv = [a.uv[0] + (b.uv[0] - a.uv[0]) * tf, a.uv[1] + (b.uv[1] - a.uv[1]) * tf];
            out.push(Vert { c, uv });
        }
    }
}

/// Renders one view of `pose`.
pub fn render_view(scene: &Scene, pose: &Pose, view: usize) -> View {
    render_view_with(scene, pose, view, true)
}

/// One view; with `colour` false only the id buffer is filled (the image stays black), which
/// is all a mask needs.
fn render_view_with(scene: &Scene, pose: &Pose, view: usize, colour: bool) -> View {
    let (w, h) = (VIEW_WIDTH, VIEW_HEIGHT);
    let cam = Camera::new(scene, pose, view);
    let light = normalize(scene.spec.light.direction);
    let (ambient, diffuse) = (scene.spec.light.ambient as f32, scene.spec.light.diffuse as f32);
    let mut color = vec![[0.0f32; 3]; w * h];
    let mut depth = vec![0.0f32; w * h]; // 1/z; 0 = nothing drawn
    let mut ids = vec![0u8; w * h];
    let mut drawn = vec![false; w * h];
    let mut poly = Vec::with_capacity(4);
    for tri in &scene.triangles {
        let v = [0, 1, 2].map(|i| Vert { c: cam.to_cam(tri.p[i]), uv: tri.uv[i] });
        if v.iter().all(|v| v.c[2] < cam.near) {
            continue;
        }
        clip_near(v, cam.near, &mut poly);
        if poly.len() < 3 {
            continue;
        }
        // Flat, two-sided Lambert: the normal turned towards the camera.
        let mut n = normalize(cross(sub(tri.p[1], tri.p[0]), sub(tri.p[2], tri.p[0])));
        if dot(n, sub(cam.pos, tri.p[0])) < 0.0 {
            n = [-n[0], -n[1], -n[2]];
        }
        let mat = &scene.materials[tri.material];
        let shade = if mat.lit { ambient + diffuse * dot(n, light).max(0.0) as f32 } else { 1.0 };
        // Projected vertices: screen x, y, 1/z, u/z, v/z.
        let proj: Vec<[f64; 5]> = poly
            .iter()
            .map(|p| {
                let iz = 1.0 / p.c[2];
                [cam.fx * p.c[0] * iz + cam.cx, cam.fy * p.c[1] * iz + cam.cy, iz, f64::from(p.uv[0]) * iz, f64::from(p.uv[1]) * iz]
            })
            .collect();
        for k in 1..proj.len() - 1 {
            raster(&proj[0], &proj[k], &proj[k + 1], w, h, &mut |i, iz, uz, vz| {
                let izf = iz as f32;
                if izf <= depth[i] {
                    return;
                }
                depth[i] = izf;
                ids[i] = tri.object;
                drawn[i] = true;
                if !colour {
                    return;
                }
                let base = match &mat.texture {
                    Some(t) => {
                        let texel = t.sample((uz / iz) as f32, (vz / iz) as f32);
                        [texel[0] * mat.color[0], texel[1] * mat.color[1], texel[2] * mat.color[2]]
                    }
                    None => mat.color,
                };
                color[i] = base.map(|c| c * shade);
            });
        }
    }
    let mut image = RgbImage::new(w as u32, h as u32);
    if !colour {
        return View { image, ids };
    }
    for (i, px) in image.pixels_mut().enumerate() {
        px.0 = if drawn[i] { color[i].map(|c| (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8) } else { BACKGROUND };
    }
    View { image, ids }
}

/// Fills a screen triangle: `f(pixel index, 1/z, u/z, v/z)` at every pixel centre inside it
/// (edges inclusive; a shared edge drawn twice is harmless with the depth test).
fn raster(a: &[f64; 5], b: &[f64; 5], c: &[f64; 5], w: usize, h: usize, f: &mut impl FnMut(usize, f64, f64, f64)) {
    let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    if !area.is_finite() || area.abs() < 1e-12 {
        return;
    }
    let minx = a[0].min(b[0]).min(c[0]).floor().max(0.0);
    let maxx = a[0].max(b[0]).max(c[0]).ceil().min(w as f64 - 1.0);
    let miny = a[1].min(b[1]).min(c[1]).floor().max(0.0);
    let maxy = a[1].max(b[1]).max(c[1]).ceil().min(h as f64 - 1.0);
    if minx > maxx || miny > maxy {
        return;
    }
    let inv = 1.0 / area;
    // Barycentric weights are affine in screen space: step them per pixel.
    let e = |p: &[f64; 5], q: &[f64; 5], x: f64, y: f64| (q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0]);
    let (x0, y0) = (minx as usize, miny as usize);
    let (x1, y1) = (maxx as usize, maxy as usize);
    // d/dx and d/dy of each edge function.
    let dx = [-(c[1] - b[1]), -(a[1] - c[1]), -(b[1] - a[1])];
    let dy = [c[0] - b[0], a[0] - c[0], b[0] - a[0]];
    let (px0, py0) = (x0 as f64 + 0.5, y0 as f64 + 0.5);
    let mut row = [e(b, c, px0, py0), e(c, a, px0, py0), e(a, b, px0, py0)];
    for y in y0..=y1 {
        let mut wgt = row;
        for x in x0..=x1 {
            let (l0, l1, l2) = (wgt[0] * inv, wgt[1] * inv, wgt[2] * inv);
            if l0 >= 0.0 && l1 >= 0.0 && l2 >= 0.0 {
                let iz = l0 * a[2] + l1 * b[2] + l2 * c[2];
                let uz = l0 * a[3] + l1 * b[3] + l2 * c[3];
                let vz = l0 * a[4] + l1 * b[4] + l2 * c[4];
                f(y * w + x, iz, uz, vz);
            }
            for k in 0..3 {
                wgt[k] += dx[k];
            }
        }
        for k in 0..3 {
            row[k] += dy[k];
        }
    }
}

/// Renders the four views of `pose` (in parallel; the result does not depend on the thread count).
pub fn render(scene: &Scene, pose: &Pose) -> Render {
    let views = (0..NUM_VIEWS).into_par_iter().map(|v| render_view(scene, pose, v)).collect();
    Render { views }
}

/// The target's ground-truth mask at `pose` without shading the views (for tau_CoM over many poses).
pub fn target_mask(scene: &Scene, pose: &Pose) -> Mask {
    let views = (0..NUM_VIEWS).into_par_iter().map(|v| render_view_with(scene, pose, v, false)).collect();
    Render { views }.target_mask()
}
