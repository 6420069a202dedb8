//! Spot's front-camera stitching, as the reference renders it (docs/SPOT.md (Front stitching)).
//!
//! The reference (`BenTzuHsien/SpotStack`, `image/stitching_camera.py` with the shaders
//! `image/assets/shader_{vert,frag}.glsl`) builds its front view with OpenGL: the two front
//! fisheye cameras (`frontleft_fisheye_image`, `frontright_fisheye_image`) are projected onto a
//! plane 2 m in front of a virtual camera between them and rendered from that camera, 1080 x 720,
//! 110 degrees of vertical field of view. Each output pixel blends the two cameras' bilinear
//! samples, each weighted by how far inside its image the point falls
//! (`pow(0.999 * n.x * n.y + 0.001, 10)`, `n = 1 - |2 uv - 1|`); where neither camera sees the
//! plane the pixel is black. This module computes the same image on the CPU, pixel by pixel,
//! with no GPU:
//!
//! - the SDK's pose algebra as `bosdyn.client.math_helpers` does it (no renormalisation of
//!   quaternions, so a slightly non-unit one gives the reference's result, not a "fixed" one);
//! - the virtual camera (`gluLookAt` + `gluPerspective`), and for each pixel centre the point of
//!   the plane on its ray, which is what the GPU's perspective-correct interpolation of the
//!   vertex shader's outputs gives the fragment shader;
//! - each camera's `MVP` (`K / size` times `sensor_T_vision`), the fragment shader's weights,
//!   `GL_LINEAR` sampling with the default `GL_REPEAT` wrap (texel centres at `(i + 0.5) / W`),
//!   and the framebuffer's `round(255 c)`.
//!
//! Where it matches: `tools/stitch_oracle.py` states every fact with the reference's file and
//! line, and renders the fixtures in `tests/fixtures/stitch/` independently in numpy;
//! `tests/stitch.rs` checks this module against them to one grey level (measured: docs/SPOT.md).
//! Where it cannot: the reference runs in float32 on a GPU whose bilinear filter may quantise its
//! weights (commonly to 1/256), so a real rendering can differ from both by about one grey level
//! at high-contrast edges; this module computes in f64 with exact weights. Images whose row of
//! bytes is not a multiple of 4 (`GL_UNPACK_ALIGNMENT` is left at 4) would be read skewed by the
//! reference; here they are read correctly (Spot's 640-wide images are not affected).
//!
//! [`reference_views`] also reproduces what the reference's `ImageFetcher.get_four_images` returns
//! around the stitch: `[front stitched, left, back, right rotated 180 degrees]`.

use std::path::{Path, PathBuf};

use base64::Engine;
use image::{DynamicImage, RgbImage};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::pipeline::views::EXTENSIONS;
use crate::vec3::{V3, add, cross, dot, scale, sub};

/// Output width of the stitched front view (`StitchingCamera.FRONT_IMAGE_WIDTH`).
pub const FRONT_WIDTH: u32 = 1080;
/// Output height of the stitched front view (`StitchingCamera.FRONT_IMAGE_HEIGHT`).
pub const FRONT_HEIGHT: u32 = 720;
/// Distance of the projection plane from the virtual eye, metres (`RECT_STITCHING_DISTANCE_METERS`).
pub const PLANE_DISTANCE_M: f64 = 2.0;
/// Vertical field of view of the virtual camera (`gluPerspective(110, ...)`).
pub const FOVY_DEGREES: f64 = 110.0;
/// Near clipping distance of the virtual camera, metres.
pub const Z_NEAR: f64 = 0.1;
/// Far clipping distance of the virtual camera, metres.
pub const Z_FAR: f64 = 50.0;
/// Half the side of the square drawn as the projection plane, metres (`rect_sz_meters = 7`).
pub const QUAD_HALF_SIZE_M: f64 = 7.0;
/// Pixels the plane does not cover: `glClearColor(0, 0, 255, 0)`, clamped to 1 by GL, so blue.
/// Never seen in practice: the 14 m square always fills the frame at 2 m.
pub const CLEAR_COLOR: [u8; 3] = [0, 0, 255];
/// Plane pixels neither camera sees: the shader's `backColor`, a uniform the reference never
/// sets, so zero: black.
pub const BACK_COLOR: [u8; 3] = [0, 0, 0];
/// The shader's `blendingMinimum` (the score at an image's border, before the power).
pub const BLENDING_MINIMUM: f64 = 0.001;
/// The shader's `blendingPower`.
pub const BLENDING_POWER: f64 = 10.0;
/// How far a quaternion's norm may be from 1. The SDK's own poses are unit to about 1e-7; a
/// wrong field order or a zero quaternion is far outside this.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// The SDK's image source names.
pub const FRONT_LEFT: &str = "frontleft_fisheye_image";
/// See [`FRONT_LEFT`].
pub const FRONT_RIGHT: &str = "frontright_fisheye_image";
/// See [`FRONT_LEFT`].
pub const LEFT: &str = "left_fisheye_image";
/// See [`FRONT_LEFT`].
pub const BACK: &str = "back_fisheye_image";
/// See [`FRONT_LEFT`].
pub const RIGHT: &str = "right_fisheye_image";

/// A position, as the SDK's `geometry_pb2.Vec3`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vec3 {
    /// x (metres).
    pub x: f64,
    /// y (metres).
    pub y: f64,
    /// z (metres).
    pub z: f64,
}

/// A rotation, as the SDK's `geometry_pb2.Quaternion` (`w` the real part).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Quaternion {
    /// Real part.
    pub w: f64,
    /// i.
    pub x: f64,
    /// j.
    pub y: f64,
    /// k.
    pub z: f64,
}

/// A rigid transform `a_T_b`, as the SDK's `geometry_pb2.SE3Pose`: maps points of frame b into a.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Se3Pose {
    /// Origin of b in a.
    pub position: Vec3,
    /// Rotation of b in a.
    pub rotation: Quaternion,
}

/// Pinhole intrinsics in pixels, as `ImageSource.pinhole.intrinsics`: `fx, fy` =
/// `focal_length.{x,y}`, `cx, cy` = `principal_point.{x,y}`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Focal length along image x.
    pub fx: f64,
    /// Focal length along image y (down).
    pub fy: f64,
    /// Principal point, x.
    pub cx: f64,
    /// Principal point, y.
    pub cy: f64,
}

/// What one `ImageResponse` of the Spot SDK holds for one camera, in JSON.
///
/// ```json
/// {
///   "name": "frontleft_fisheye_image",
///   "image": "frontleft.jpg",
///   "width": 640, "height": 480,
///   "intrinsics": {"fx": 330.1, "fy": 329.6, "cx": 318.7, "cy": 241.3},
///   "body_T_image_sensor": {"position": {"x": 0.415, "y": 0.037, "z": -0.023},
///                           "rotation": {"w": 0.5, "x": -0.5, "y": 0.5, "z": -0.5}},
///   "vision_T_body": {"position": {"x": 0, "y": 0, "z": 0},
///                     "rotation": {"w": 1, "x": 0, "y": 0, "z": 0}}
/// }
/// ```
///
/// `name` is `source.name`; `image` a JPEG or PNG file, relative to the JSON file's folder (or
/// `image_base64`, its bytes inline; exactly one of the two when read by
/// [`CameraImage::from_json_file`]); `width`/`height` are `source.cols`/`source.rows`, which must be
/// the decoded image's size; `body_T_image_sensor` is
/// `get_a_tform_b(shot.transforms_snapshot, "body", shot.frame_name_image_sensor)` and
/// `vision_T_body` is `get_vision_tform_body(shot.transforms_snapshot)`, both from this response's
/// own snapshot. Unknown fields are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraModel {
    /// The image source's name (`source.name`), e.g. [`FRONT_LEFT`].
    pub name: String,
    /// The image file, relative to the JSON file's folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<String>,
    /// The image file's bytes, base64 (standard alphabet, padded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_base64: Option<String>,
    /// `source.cols`.
    pub width: u32,
    /// `source.rows`.
    pub height: u32,
    /// `source.pinhole.intrinsics`.
    pub intrinsics: Intrinsics,
    /// The camera's sensor frame in the body frame.
    #[serde(rename = "body_T_image_sensor")]
    pub body_t_image_sensor: Se3Pose,
    /// The body in the vision (odometry) frame when this image was taken.
    #[serde(rename = "vision_T_body")]
    pub vision_t_body: Se3Pose,
}

impl CameraModel {
    /// Checks every number: finite, positive focal lengths and sizes, unit-ish quaternions. The
    /// error names `source` and the first bad field.
    pub fn validate(&self, source: &Path) -> Result<()> {
        let bad = |field: &str, msg: String| Error::config(source, field, msg);
        if self.name.is_empty() {
            return Err(bad("name", "empty (an image source name such as `frontleft_fisheye_image` expected)".into()));
        }
        if self.width == 0 || self.height == 0 {
            let field = if self.width == 0 { "width" } else { "height" };
            return Err(bad(field, "0 (a positive number of pixels expected)".into()));
        }
        let i = &self.intrinsics;
        for (field, v, positive) in
            [("intrinsics.fx", i.fx, true), ("intrinsics.fy", i.fy, true), ("intrinsics.cx", i.cx, false), ("intrinsics.cy", i.cy, false)]
        {
            if !v.is_finite() || (positive && v <= 0.0) {
                return Err(bad(field, format!("{v} (a {}finite number of pixels expected)", if positive { "positive " } else { "" })));
            }
        }
        for (name, pose) in [("body_T_image_sensor", &self.body_t_image_sensor), ("vision_T_body", &self.vision_t_body)] {
            let p = pose.position;
            for (axis, v) in [("x", p.x), ("y", p.y), ("z", p.z)] {
                if !v.is_finite() {
                    return Err(bad(&format!("{name}.position.{axis}"), format!("{v} (a finite number of metres expected)")));
                }
            }
            let q = pose.rotation;
            for (axis, v) in [("w", q.w), ("x", q.x), ("y", q.y), ("z", q.z)] {
                if !v.is_finite() {
                    return Err(bad(&format!("{name}.rotation.{axis}"), format!("{v} (a finite number expected)")));
                }
            }
            let norm = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
            if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                return Err(bad(
                    &format!("{name}.rotation"),
                    format!("quaternion (w {}, x {}, y {}, z {}) has norm {norm}, expected 1 (within {QUATERNION_NORM_TOLERANCE})", q.w, q.x, q.y, q.z),
                ));
            }
        }
        Ok(())
    }
}

/// One camera's image with its model, checked: the texture the reference uploads.
#[derive(Debug, Clone)]
pub struct CameraImage {
    model: CameraModel,
    /// RGB; a greyscale image is replicated to three channels, as `GL_LUMINANCE` samples.
    texture: RgbImage,
}

impl CameraImage {
    /// A camera from its model and decoded image. Validates the model ([`CameraModel::validate`])
    /// and that the image is `width x height`. Greyscale is replicated (the reference uploads it as
    /// `GL_LUMINANCE`), alpha dropped. `source` names the camera in errors.
    pub fn new(model: CameraModel, image: DynamicImage, source: &Path) -> Result<Self> {
        model.validate(source)?;
        if (image.width(), image.height()) != (model.width, model.height) {
            let field = if image.width() != model.width { "width" } else { "height" };
            return Err(Error::config(
                source,
                field,
                format!(
                    "the model says {} x {} (width x height), the image is {} x {}",
                    model.width,
                    model.height,
                    image.width(),
                    image.height()
                ),
            ));
        }
        Ok(CameraImage { model, texture: image.to_rgb8() })
    }

    /// Parses a camera's JSON ([`CameraModel`]) and decodes its image: `image` is read relative to
    /// `base_dir`, or `image_base64` decoded. `source` names the JSON in errors.
    pub fn from_json_slice(json: &[u8], base_dir: &Path, source: &Path) -> Result<Self> {
        let model: CameraModel = serde_json::from_slice(json).map_err(|e| Error::Json { path: source.to_path_buf(), source: e })?;
        let (bytes, label) = match (&model.image, &model.image_base64) {
            (Some(file), None) => {
                let path = base_dir.join(file);
                (crate::pipeline::views::read_view_file(&path)?, path)
            }
            (None, Some(b64)) => {
                let bytes = base64::engine::general_purpose::STANDARD
                    .decode(b64.trim())
                    .map_err(|e| Error::config(source, "image_base64", format!("not valid base64: {e}")))?;
                (bytes, PathBuf::from(format!("{} (image_base64)", source.display())))
            }
            (Some(_), Some(_)) => return Err(Error::config(source, "image", "both `image` and `image_base64` given, expected one")),
            (None, None) => return Err(Error::config(source, "image", "missing: give `image` (a file) or `image_base64`")),
        };
        let image = crate::pipeline::views::decode_image(&bytes, &label)?;
        Self::new(model, image, source)
    }

    /// Reads a camera's JSON file ([`CameraModel`]); `image` is relative to the file's folder.
    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let json = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_json_slice(&json, path.parent().unwrap_or(Path::new(".")), path)
    }

    /// The model.
    pub fn model(&self) -> &CameraModel {
        &self.model
    }

    /// The image, RGB.
    pub fn image(&self) -> &RgbImage {
        &self.texture
    }
}

// --- The SDK's pose algebra (bosdyn.client.math_helpers), on [w, x, y, z] and [x, y, z] ---------
// Written out as the SDK does it rather than with a unit-quaternion library: the SDK never
// renormalises, and `to_matrix` uses the `1 - 2(y^2 + z^2)` form, which for a slightly non-unit
// quaternion differs from the rotation `q p q*` gives. Matching the reference means both.

type Q = [f64; 4];

/// Hamilton product `a b`.
fn q_mul(a: Q, b: Q) -> Q {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// `Quat.inverse`: the conjugate (exact only for unit quaternions, as in the SDK).
fn q_conj(q: Q) -> Q {
    [q[0], -q[1], -q[2], -q[3]]
}

/// `Quat.transform_point`: `q (0, p) q*`.
fn q_rotate(q: Q, p: V3) -> V3 {
    let r = q_mul(q, q_mul([0.0, p[0], p[1], p[2]], q_conj(q)));
    [r[1], r[2], r[3]]
}

/// `Quat.to_matrix`.
fn q_matrix(q: Q) -> [[f64; 3]; 3] {
    let [w, x, y, z] = q;
    [
        [1.0 - 2.0 * y * y - 2.0 * z * z, 2.0 * x * y - 2.0 * z * w, 2.0 * x * z + 2.0 * y * w],
        [2.0 * x * y + 2.0 * z * w, 1.0 - 2.0 * x * x - 2.0 * z * z, 2.0 * y * z - 2.0 * x * w],
        [2.0 * x * z - 2.0 * y * w, 2.0 * y * z + 2.0 * x * w, 1.0 - 2.0 * x * x - 2.0 * y * y],
    ]
}

#[derive(Clone, Copy)]
struct Pose {
    p: V3,
    q: Q,
}

impl Pose {
    fn from_se3(s: &Se3Pose) -> Self {
        Pose { p: [s.position.x, s.position.y, s.position.z], q: [s.rotation.w, s.rotation.x, s.rotation.y, s.rotation.z] }
    }

    /// `SE3Pose.mult`.
    fn mul(&self, b: &Pose) -> Pose {
        let r = q_rotate(self.q, b.p);
        Pose { p: [self.p[0] + r[0], self.p[1] + r[1], self.p[2] + r[2]], q: q_mul(self.q, b.q) }
    }

    /// `SE3Pose.inverse`.
    fn inverse(&self) -> Pose {
        let qi = q_conj(self.q);
        let r = q_rotate(qi, self.p);
        Pose { p: [-r[0], -r[1], -r[2]], q: qi }
    }

    /// `SE3Pose.to_matrix`, the top three rows.
    fn matrix(&self) -> [[f64; 4]; 3] {
        let r = q_matrix(self.q);
        [
            [r[0][0], r[0][1], r[0][2], self.p[0]],
            [r[1][0], r[1][1], r[1][2], self.p[1]],
            [r[2][0], r[2][1], r[2][2], self.p[2]],
        ]
    }
}

/// `normalize` of the reference: an error on a zero vector (it raises ValueError there).
fn normalize(v: V3, what: &str) -> Result<V3> {
    let n = dot(v, v).sqrt();
    if n == 0.0 || !n.is_finite() {
        return Err(Error::Input(format!("front stitching: {what} has length {n}; the cameras' poses give no virtual camera")));
    }
    Ok([v[0] / n, v[1] / n, v[2] / n])
}

/// Rotation part of a 3x4 matrix times `v` (a direction, w = 0).
fn rotate(m: &[[f64; 4]; 3], v: V3) -> V3 {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

/// `m` times `(v, 1)`.
fn transform(m: &[[f64; 4]; 3], v: V3) -> V3 {
    add(rotate(m, v), [m[0][3], m[1][3], m[2][3]])
}

/// One camera as the fragment shader sees it: `MVP` (3 rows used: the 4th is (0, 0, 0, 1)) and
/// its texture.
struct Projector<'a> {
    mvp: [[f64; 4]; 3],
    texture: &'a RgbImage,
}

impl<'a> Projector<'a> {
    /// `ImagePreppedForOpenGL.MVP`: `K4 . (vision_T_body * body_T_image_sensor).inverse()`, with
    /// `K4` the identity but for `fx/cols, cx/cols` in row 0 and `fy/rows, cy/rows` in row 1.
    fn new(cam: &'a CameraImage) -> Self {
        let m = &cam.model;
        let sensor_t_vo = Pose::from_se3(&m.vision_t_body).mul(&Pose::from_se3(&m.body_t_image_sensor)).inverse().matrix();
        let (w, h) = (m.width as f64, m.height as f64);
        let i = &m.intrinsics;
        let k = [[i.fx / w, 0.0, i.cx / w], [0.0, i.fy / h, i.cy / h], [0.0, 0.0, 1.0]];
        let mut mvp = [[0.0; 4]; 3];
        for (r, row) in mvp.iter_mut().enumerate() {
            for (c, cell) in row.iter_mut().enumerate() {
                *cell = k[r][0] * sensor_t_vo[0][c] + k[r][1] * sensor_t_vo[1][c] + k[r][2] * sensor_t_vo[2][c];
            }
        }
        Projector { mvp, texture: &cam.texture }
    }

    /// The shader's `calculateImageLocation` + `calculateScore` + `texture()`: weight and RGB in
    /// [0, 1] of the vision point `p`.
    fn sample(&self, p: V3) -> (f64, [f64; 3]) {
        let q = transform(&self.mvp, p);
        // Behind the camera: weight 0, and the shader still samples at (0, 0) (times 0 below).
        let (weight, s, t) = if q[2] > 0.0 {
            let (s, t) = (q[0] / q[2], q[1] / q[2]);
            (score(s, t), s, t)
        } else {
            (0.0, 0.0, 0.0)
        };
        (weight, sample_linear_repeat(self.texture, s, t))
    }
}

/// The fragment shader's `calculateScore`: 0 outside `[0, 1]^2`, else
/// `pow(mix(n.x n.y, 1, blendingMinimum), blendingPower)` with `n = 1 - |2 uv - 1|`.
fn score(s: f64, t: f64) -> f64 {
    let nx = 1.0 - (s * 2.0 - 1.0).abs();
    let ny = 1.0 - (t * 2.0 - 1.0).abs();
    if nx.min(ny) < 0.0 {
        return 0.0;
    }
    // powf, not powi: the same libm pow as the oracle's numpy, so ties round the same way.
    ((nx * ny) * (1.0 - BLENDING_MINIMUM) + BLENDING_MINIMUM).powf(BLENDING_POWER)
}

/// `GL_LINEAR` with `GL_REPEAT` (the default wrap: the reference never sets one) at normalised
/// coordinates: texel `(i, j)`'s centre is at `((i + 0.5) / W, (j + 0.5) / H)`, `t = 0` the
/// image's first (top) row, and taps past an edge wrap to the opposite one.
fn sample_linear_repeat(tex: &RgbImage, s: f64, t: f64) -> [f64; 3] {
    let (w, h) = (tex.width() as i64, tex.height() as i64);
    let x = s * w as f64 - 0.5;
    let y = t * h as f64 - 0.5;
    let (x0, y0) = (x.floor(), y.floor());
    let (ax, ay) = (x - x0, y - y0);
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (xa, xb) = (x0.rem_euclid(w) as u32, (x0 + 1).rem_euclid(w) as u32);
    let (ya, yb) = (y0.rem_euclid(h) as u32, (y0 + 1).rem_euclid(h) as u32);
    let texel = |x: u32, y: u32, c: usize| tex.get_pixel(x, y)[c] as f64 / 255.0;
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let top = texel(xa, ya, c) * (1.0 - ax) + texel(xb, ya, c) * ax;
        let bot = texel(xa, yb, c) * (1.0 - ax) + texel(xb, yb, c) * ax;
        *o = top * (1.0 - ay) + bot * ay;
    }
    out
}

/// The virtual camera and the drawn plane, in the vision frame.
struct VirtualCamera {
    eye: V3,
    forward: V3,
    side: V3,
    up: V3,
    plane_point: V3,
    normal: V3,
    quad_left: V3,
    quad_up: V3,
}

impl VirtualCamera {
    /// `StitchingCamera.stitch_images` up to the draw call.
    fn new(left: &CameraModel, right: &CameraModel) -> Result<Self> {
        let (r, l) = (Pose::from_se3(&right.body_t_image_sensor), Pose::from_se3(&left.body_t_image_sensor));
        // The eye is the SUM of the two camera positions (not their midpoint) and looks along the
        // sum of the two optical axes, both with y zeroed: the reference's construction.
        let mut eye_b = add(r.p, l.p);
        let mut axis_b = add(q_rotate(r.q, [0.0, 0.0, 1.0]), q_rotate(l.q, [0.0, 0.0, 1.0]));
        eye_b[1] = 0.0;
        axis_b[1] = 0.0;
        let axis_b = normalize(axis_b, "the sum of the front cameras' optical axes (y zeroed)")?;
        let plane_b = add(eye_b, scale(axis_b, PLANE_DISTANCE_M));
        // Only the right image's vision_T_body places the virtual camera.
        let vo_t_body = Pose::from_se3(&right.vision_t_body).matrix();
        let plane_point = transform(&vo_t_body, plane_b);
        let normal = rotate(&vo_t_body, axis_b);
        let eye = transform(&vo_t_body, eye_b);
        let up_v = rotate(&vo_t_body, [0.0, 0.0, 1.0]);
        // gluLookAt(eye, plane_point, up).
        let forward = normalize(sub(plane_point, eye), "the virtual camera's view direction")?;
        let side = normalize(cross(forward, up_v), "the virtual camera's side vector (view direction along body z)")?;
        let up = cross(side, forward);
        // _draw_geometry: the square's axes, from the VISION frame's z.
        let quad_left = normalize(cross([0.0, 0.0, 1.0], normal), "the plane's left axis (plane normal along vision z)")?;
        let quad_up = normalize(cross(normal, quad_left), "the plane's up axis")?;
        Ok(VirtualCamera { eye, forward, side, up, plane_point, normal, quad_left, quad_up })
    }
}

/// The reference's stitched front view of the two front fisheye cameras: 1080 x 720 RGB.
///
/// `front_left` must be [`FRONT_LEFT`] and `front_right` [`FRONT_RIGHT`] (by `name`): the
/// construction is not symmetric (the right image's `vision_T_body` places the virtual camera),
/// and swapped cameras would give a plausible but wrong image.
pub fn stitch_front(front_left: &CameraImage, front_right: &CameraImage) -> Result<RgbImage> {
    stitch_front_sized(front_left, front_right, FRONT_WIDTH, FRONT_HEIGHT)
}

/// [`stitch_front`] into a `width x height` framebuffer (aspect `width / height`, the same 110
/// degrees vertically): the reference's math at another size, for small tests and previews.
pub fn stitch_front_sized(front_left: &CameraImage, front_right: &CameraImage, width: u32, height: u32) -> Result<RgbImage> {
    for (cam, want, role) in [(front_left, FRONT_LEFT, "front_left"), (front_right, FRONT_RIGHT, "front_right")] {
        if cam.model.name != want {
            return Err(Error::Input(format!("front stitching: {role} is camera `{}`, expected `{want}`", cam.model.name)));
        }
    }
    if width == 0 || height == 0 {
        return Err(Error::Input(format!("front stitching: output size {width} x {height}, expected a positive size")));
    }
    let cam = VirtualCamera::new(&front_left.model, &front_right.model)?;
    // image1 of the shader is front_right, image2 front_left; their order matters only to rounding.
    let cameras = [Projector::new(front_right), Projector::new(front_left)];
    let cot = 1.0 / (FOVY_DEGREES.to_radians() / 2.0).tan();
    let aspect = width as f64 / height as f64;
    let (w, h) = (width as usize, height as usize);
    let mut out = vec![0u8; w * h * 3];
    out.par_chunks_mut(w * 3).enumerate().for_each(|(row, line)| {
        // Output row 0 is the top of the window: GL's bottom-up rows are flipped (numpy.flipud).
        let gy = (1.0 - (2.0 * row as f64 + 1.0) / h as f64) / cot;
        for (col, px) in line.chunks_exact_mut(3).enumerate() {
            let gx = ((2.0 * col as f64 + 1.0) / w as f64 - 1.0) * (aspect / cot);
            px.copy_from_slice(&shade(&cam, &cameras, gx, gy));
        }
    });
    Ok(RgbImage::from_raw(width, height, out).expect("width * height * 3 bytes"))
}

/// One pixel: the ray through the pixel centre (camera-space direction `(gx, gy, -1)`), its point
/// on the plane, then the fragment shader.
fn shade(cam: &VirtualCamera, cameras: &[Projector; 2], gx: f64, gy: f64) -> [u8; 3] {
    let d = add(add(cam.forward, scale(cam.side, gx)), scale(cam.up, gy));
    let t = dot(sub(cam.plane_point, cam.eye), cam.normal) / dot(d, cam.normal);
    let p = add(cam.eye, scale(d, t));
    let rel = sub(p, cam.plane_point);
    // The view depth along `forward` is t (d . forward = 1 up to rounding), clipped to near/far.
    let depth = t * dot(d, cam.forward);
    let covered = dot(rel, cam.quad_left).abs() <= QUAD_HALF_SIZE_M
        && dot(rel, cam.quad_up).abs() <= QUAD_HALF_SIZE_M
        && (Z_NEAR..=Z_FAR).contains(&depth);
    if !covered {
        return CLEAR_COLOR;
    }
    let (w1, c1) = cameras[0].sample(p);
    let (w2, c2) = cameras[1].sample(p);
    let total = w1 + w2;
    if total == 0.0 {
        return BACK_COLOR;
    }
    let (k1, k2) = (w1 / total, w2 / total);
    // The framebuffer's UNORM8 conversion: round to nearest of the clamped value times 255.
    std::array::from_fn(|c| ((c1[c] * k1 + c2[c] * k2).clamp(0.0, 1.0) * 255.0 + 0.5).floor() as u8)
}

/// The four views of `ImageFetcher(robot, use_front_stitching=True).get_images()`, in its order:
/// `[front stitched (1080 x 720), left, back, right rotated 180 degrees]` (its `SOURCE_NUMBER`
/// minus one: left 2, back 3, right 4; front stitched at 0).
///
/// Sizes are left as they are, as the reference returns them; its model transform (a resize to
/// 640 x 480) is what [`ViewSet::new`](crate::pipeline::ViewSet::new) applies. Note the order: the
/// reference's index 1 is the LEFT camera and 3 the RIGHT one.
pub fn reference_views(front_left: &CameraImage, front_right: &CameraImage, left: &RgbImage, back: &RgbImage, right: &RgbImage) -> Result<Vec<RgbImage>> {
    let front = stitch_front(front_left, front_right)?;
    // `ImageFetcher.ROTATION_ANGLE`: left 0, back 0, right 180 degrees (the front cameras' -78
    // and -102 apply only to its five-image path). PIL's rotate(0) is a copy and rotate(180) an
    // exact flip of both axes (its fast paths), so no resampling is involved.
    Ok(vec![front, left.clone(), back.clone(), image::imageops::rotate180(right)])
}

/// The five cameras of one capture, as a directory: `frontleft_fisheye_image.json` and
/// `frontright_fisheye_image.json` (the JSON form of [`CameraModel`], each with its image), and
/// the side cameras' images `left_fisheye_image`, `back_fisheye_image`, `right_fisheye_image`
/// (`.png`, `.jpg` or `.jpeg`; the reference uses only their pixels). Returns
/// [`reference_views`]: the four views in the order the reference collects them.
pub fn views_from_camera_dir(dir: &Path) -> Result<Vec<RgbImage>> {
    if !dir.is_dir() {
        return Err(Error::Input(format!("cameras {}: no such directory", dir.display())));
    }
    let front = |name: &str| CameraImage::from_json_file(dir.join(format!("{name}.json")));
    let (front_left, front_right) = (front(FRONT_LEFT)?, front(FRONT_RIGHT)?);
    let side = |name: &str| -> Result<RgbImage> {
        let path = EXTENSIONS.iter().map(|ext| dir.join(format!("{name}.{ext}"))).find(|p| p.is_file()).ok_or_else(|| {
            Error::Input(format!("cameras {}: {name}.{} is missing", dir.display(), EXTENSIONS.join(", .")))
        })?;
        // As the camera gave it: the resize to the pipeline's view size is `ViewSet::new`'s.
        Ok(crate::pipeline::views::decode_image(&crate::pipeline::views::read_view_file(&path)?, &path)?.to_rgb8())
    };
    reference_views(&front_left, &front_right, &side(LEFT)?, &side(BACK)?, &side(RIGHT)?)
}

/// JPEG quality of views written by [`write_capture_views`]: Pillow's default, what the
/// reference's collector gets from `image.save(path)`.
pub const VIEW_JPEG_QUALITY: u8 = 75;

/// The four views of a capture directory ([`views_from_camera_dir`]) as `out/0.jpg`..`3.jpg`
/// at their native sizes, each written to a temporary name and renamed: the reference's
/// collection layout, which `lastmeter extract` reads. An existing view is an error unless
/// `force`; `out` is created and may hold other files (the capture itself).
pub fn write_capture_views(cameras: &Path, out: &Path, quality: u8, force: bool) -> Result<()> {
    let paths: Vec<PathBuf> = (0..4).map(|i| out.join(format!("{i}.jpg"))).collect();
    if !force && let Some(p) = paths.iter().find(|p| p.exists()) {
        return Err(Error::Input(format!("{}: already written (--force replaces it)", p.display())));
    }
    let views = views_from_camera_dir(cameras)?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    for (view, path) in views.iter().zip(&paths) {
        crate::output::write_atomic(path, &crate::pipeline::views::encode_jpeg(view, quality, path)?)?;
    }
    Ok(())
}

/// What [`write_dataset_views`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DatasetViews {
    /// Captures whose views were written.
    pub written: usize,
    /// Captures that already held their four views.
    pub skipped: usize,
}

/// The captures of a dataset recorded on the robot (`tools/spot_collect.py`):
/// `DATASET/Goal_Images/cameras/` and every `DATASET/NNN/SS/cameras/` (digits), each capture's
/// views written beside it ([`write_capture_views`]), in parallel. A capture directory that
/// already holds its four views is skipped unless `force`, so an interrupted run resumes; the
/// first bad capture is the error, naming its directory.
pub fn write_dataset_views(dataset: &Path, quality: u8, force: bool) -> Result<DatasetViews> {
    use rayon::prelude::*;
    let digits = |p: &Path| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
    let subdirs = |dir: &Path| -> Result<Vec<PathBuf>> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir() && digits(p)).collect();
        v.sort();
        Ok(v)
    };
    let goal = dataset.join("Goal_Images");
    if !goal.join("cameras").is_dir() {
        return Err(Error::Input(format!("{}: no Goal_Images/cameras/ (a dataset recorded on the robot holds the goal capture there)", dataset.display())));
    }
    let mut steps = vec![goal];
    for t in subdirs(dataset)? {
        steps.extend(subdirs(&t)?.into_iter().filter(|s| s.join("cameras").is_dir()));
    }
    let done = |dir: &Path| (0..4).all(|i| dir.join(format!("{i}.jpg")).is_file());
    let todo: Vec<&PathBuf> = steps.iter().filter(|d| force || !done(d)).collect();
    todo.par_iter().try_for_each(|dir| write_capture_views(&dir.join("cameras"), dir, quality, true))?;
    Ok(DatasetViews { written: todo.len(), skipped: steps.len() - todo.len() })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> CameraModel {
        let identity = Se3Pose { position: Vec3 { x: 0.0, y: 0.0, z: 0.0 }, rotation: Quaternion { w: 1.0, x: 0.0, y: 0.0, z: 0.0 } };
        CameraModel {
            name: FRONT_LEFT.into(),
            image: None,
            image_base64: None,
            width: 4,
            height: 2,
            intrinsics: Intrinsics { fx: 2.0, fy: 2.0, cx: 2.0, cy: 1.0 },
            body_t_image_sensor: identity,
            vision_t_body: identity,
        }
    }

    #[test]
    fn validation_names_the_field() {
        let mut m = model();
        m.intrinsics.fy = -1.0;
        let e = m.validate(Path::new("cam.json")).unwrap_err().to_string();
        assert!(e.contains("intrinsics.fy"), "{e}");
        let mut m = model();
        m.vision_t_body.rotation.w = 0.5;
        let e = m.validate(Path::new("cam.json")).unwrap_err().to_string();
        assert!(e.contains("vision_T_body.rotation"), "{e}");
        let e = CameraImage::new(model(), DynamicImage::new_rgb8(5, 2), Path::new("cam.json")).unwrap_err().to_string();
        assert!(e.contains("`width`") && e.contains("5 x 2"), "{e}");
        let e = serde_json::from_str::<CameraModel>(r#"{"name":"a","width":1,"height":1,"bogus":1}"#).unwrap_err().to_string();
        assert!(e.contains("bogus"), "{e}");
    }

    #[test]
    fn repeat_wrap_and_texel_centres() {
        // 2 x 1 texture: black, white. At s = 0.25 the first texel's centre; at s = 0 half way
        // between the last (wrapped) and the first.
        let tex = RgbImage::from_raw(2, 1, vec![0, 0, 0, 255, 255, 255]).unwrap();
        assert_eq!(sample_linear_repeat(&tex, 0.25, 0.5), [0.0; 3]);
        assert_eq!(sample_linear_repeat(&tex, 0.75, 0.5), [1.0; 3]);
        assert_eq!(sample_linear_repeat(&tex, 0.0, 0.5), [0.5; 3]);
        assert_eq!(sample_linear_repeat(&tex, 1.0, 0.5), [0.5; 3]);
    }

    #[test]
    fn score_border_and_centre() {
        assert!((score(0.5, 0.5) - 1.0).abs() < 1e-15);
        assert_eq!(score(-1e-9, 0.5), 0.0);
        assert!((score(0.0, 0.5) - 1e-30).abs() < 1e-40);
    }
}
