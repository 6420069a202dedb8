//! The scene file (JSON) and what it builds: a textured room, the target object, distractors,
//! the cameras and the goal pose.
//!
//! A scene is one JSON file plus the assets it names (paths relative to the file). Two scenes
//! are inside the binary, so the simulator runs without the source tree: `builtin:default`
//! (`assets/sim/default/`, the default [`default_scene_path`]) and `builtin:lab`
//! (`assets/sim/lab/`). Every field but `target`
//! has a default, so `{"target": {"mesh": "builtin:chair"}}` is a complete scene; unknown fields
//! are errors (a typo must not silently fall back to a default).
//!
//! Coordinates: metres, world frame with z up, the floor at z = 0; yaw counter-clockwise from +x.
//! The robot frame is x forward, y left (docs/DESIGN.md (One control step)). Meshes: `builtin:chair` (seat, back, four
//! legs; its front faces +x, so the seat is sat on from +x), `builtin:table`, `builtin:box` (a unit
//! cube, sized by `scale`), or the path of an OBJ file (`v`, `vt`, `f`; y-up by default; placed
//! with its lowest point on the floor and its footprint centred on `position`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::pipeline::views::{VIEW_HEIGHT, VIEW_WIDTH};

/// The `--scene` of the bundled default scene.
pub const DEFAULT_SCENE: &str = "builtin:default";

/// The bundled scenes: name, then each file (the scene file first) and its bytes.
type BundledScene = (&'static str, &'static [(&'static str, &'static [u8])]);

macro_rules! bundled {
    ($dir:literal: $($file:literal),* $(,)?) => {
        &[$(($file, include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/sim/", $dir, "/", $file)) as &[u8])),*]
    };
}

const BUNDLED: [BundledScene; 2] = [
    ("default", bundled!("default": "scene.json", "floor.jpg", "wall_astronaut.jpg", "wall_cat.jpg", "wall_coffee.jpg", "wall_rocket.jpg")),
    (
        "lab",
        bundled!("lab": "scene.json", "chair.obj", "chair_wood.jpg", "floor_planks.jpg", "wall_brick.jpg", "wall_panels.jpg", "wall_poster.jpg", "wall_stripes.jpg"),
    ),
];

/// `builtin:default`: the bundled default scene (inside the binary).
pub fn default_scene_path() -> PathBuf {
    PathBuf::from(DEFAULT_SCENE)
}

/// Where a scene's files come from: a directory, or the binary.
#[derive(Debug, Clone)]
enum Source {
    Dir(PathBuf),
    Bundled(&'static [(&'static str, &'static [u8])]),
}

impl Source {
    /// The source of a `--scene` value, and the scene file's name in it.
    fn of(path: &Path) -> Result<(Source, String)> {
        let s = path.to_string_lossy();
        if let Some(name) = s.strip_prefix("builtin:") {
            let names: Vec<String> = BUNDLED.iter().map(|(n, _)| format!("builtin:{n}")).collect();
            let files = BUNDLED.iter().find(|(n, _)| *n == name).map(|(_, f)| *f).ok_or_else(|| {
                Error::Input(format!("--scene {s}: no such bundled scene (bundled: {}; or the path of a scene file)", names.join(", ")))
            })?;
            return Ok((Source::Bundled(files), files[0].0.to_string()));
        }
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let file = path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
        Ok((Source::Dir(dir), file))
    }

    /// A file's bytes; `label` names it in errors.
    fn read(&self, name: &str, label: &Path) -> Result<Vec<u8>> {
        match self {
            Source::Dir(d) => std::fs::read(d.join(name)).map_err(|e| Error::io(label, e)),
            Source::Bundled(files) => files
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, b)| b.to_vec())
                .ok_or_else(|| Error::io(label, std::io::Error::new(std::io::ErrorKind::NotFound, "not a file of this bundled scene"))),
        }
    }

    /// How errors name `name`: its path, or `builtin:SCENE/NAME`.
    fn label(&self, scene: &Path, name: &str) -> PathBuf {
        match self {
            Source::Dir(d) => d.join(name),
            Source::Bundled(_) => PathBuf::from(format!("{}/{name}", scene.display())),
        }
    }
}

/// The file as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneFile {
    /// The target object's name, written to `target_object.txt` (default "chair").
    #[serde(default = "default_prompt")]
    pub prompt: String,
    /// The room.
    #[serde(default)]
    pub room: RoomSpec,
    /// The four body cameras (one intrinsics for all).
    #[serde(default)]
    pub camera: CameraSpec,
    /// The light.
    #[serde(default)]
    pub light: LightSpec,
    /// The goal pose of the robot base.
    #[serde(default)]
    pub goal: PoseSpec,
    /// The target object.
    pub target: ObjectSpec,
    /// Other objects.
    #[serde(default)]
    pub distractors: Vec<ObjectSpec>,
}

fn default_prompt() -> String {
    "chair".into()
}

/// A rectangular room: floor, four walls, a ceiling.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoomSpec {
    /// Floor corner with the smallest x and y.
    pub min: [f64; 2],
    /// Floor corner with the largest x and y.
    pub max: [f64; 2],
    /// Wall height.
    pub height: f64,
    /// Floor photograph (`None`: a plain grey floor).
    pub floor_texture: Option<String>,
    /// Metres one copy of the floor photograph spans (its width).
    pub floor_tile_m: f64,
    /// Wall photographs, used in turn for the walls at -y, +x, +y, -x (empty: plain walls).
    pub wall_textures: Vec<String>,
    /// Metres one copy of a wall photograph spans (its width).
    pub wall_tile_m: f64,
    /// Floor colour (multiplies the texture), RGB 0..255.
    pub floor_color: [u8; 3],
    /// Wall colour (multiplies the texture).
    pub wall_color: [u8; 3],
    /// Ceiling colour.
    pub ceiling_color: [u8; 3],
}

impl Default for RoomSpec {
    fn default() -> Self {
        RoomSpec {
            min: [-3.5, -3.0],
            max: [2.5, 3.0],
            height: 2.6,
            floor_texture: None,
            floor_tile_m: 1.0,
            wall_textures: Vec::new(),
            wall_tile_m: 1.5,
            floor_color: [170, 170, 170],
            wall_color: [220, 220, 220],
            ceiling_color: [235, 235, 235],
        }
    }
}

/// Intrinsics and mounting of the four body cameras: 0 front (yaw 0 in the robot frame),
/// 1 right (-90°), 2 back (180°), 3 left (+90°), all at the robot's centre.
///
/// Defaults: 480 x 640 (width x height, the pipeline's portrait views), fx = fy = 240, centre
/// (240, 320): a 90° horizontal field of view, so the four views together see all around;
/// mounted 0.6 m above the floor, pitched 15° down.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSpec {
    /// Image width (must be 480: the pipeline's view width).
    pub width: usize,
    /// Image height (must be 640).
    pub height: usize,
    /// Focal length in pixels, x.
    pub fx: f64,
    /// Focal length in pixels, y.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Height of the cameras above the floor, metres.
    pub mount_height: f64,
    /// Pitch, degrees (negative: looking down).
    pub pitch_deg: f64,
    /// Near clipping distance, metres.
    pub near: f64,
}

impl Default for CameraSpec {
    fn default() -> Self {
        CameraSpec { width: VIEW_WIDTH, height: VIEW_HEIGHT, fx: 240.0, fy: 240.0, cx: 240.0, cy: 320.0, mount_height: 0.6, pitch_deg: -15.0, near: 0.05 }
    }
}

/// One directional light plus ambient.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LightSpec {
    /// Direction towards the light (normalised when used).
    pub direction: [f64; 3],
    /// Ambient share.
    pub ambient: f64,
    /// Diffuse share.
    pub diffuse: f64,
}

impl Default for LightSpec {
    fn default() -> Self {
        LightSpec { direction: [0.4, 0.25, 1.0], ambient: 0.45, diffuse: 0.55 }
    }
}

/// A pose on the floor.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PoseSpec {
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Degrees, counter-clockwise from +x.
    pub yaw_deg: f64,
}

impl Default for PoseSpec {
    fn default() -> Self {
        PoseSpec { x: -1.0, y: 0.0, yaw_deg: 0.0 }
    }
}

/// An object: a mesh placed on the floor.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    /// `builtin:chair`, `builtin:table`, `builtin:box`, or an OBJ file (relative to the scene file).
    pub mesh: String,
    /// Floor position of the footprint's centre.
    #[serde(default)]
    pub position: [f64; 2],
    /// Yaw, degrees.
    #[serde(default)]
    pub yaw_deg: f64,
    /// Scale per axis (x, y, z) after the up-axis conversion.
    #[serde(default = "unit_scale")]
    pub scale: [f64; 3],
    /// Colour, RGB 0..255 (multiplies the texture).
    #[serde(default = "grey")]
    pub color: [u8; 3],
    /// An image mapped by the mesh's texture coordinates.
    #[serde(default)]
    pub texture: Option<String>,
    /// OBJ files only: which axis is up in the file, "y" (the usual export) or "z".
    #[serde(default = "y_up")]
    pub up: String,
}

fn unit_scale() -> [f64; 3] {
    [1.0; 3]
}
fn grey() -> [u8; 3] {
    [150, 150, 150]
}
fn y_up() -> String {
    "y".into()
}

/// An RGB texture, f32 in [0, 1], sampled bilinearly with wrap-around.
#[derive(Debug, Clone)]
pub struct Texture {
    /// Width in texels.
    pub width: usize,
    /// Height in texels.
    pub height: usize,
    /// Row-major RGB.
    pub data: Vec<[f32; 3]>,
}

impl Texture {
    /// Loads a JPEG or PNG.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::decode(&bytes, path)
    }

    /// Decodes a JPEG or PNG; `path` names it in errors.
    pub fn decode(bytes: &[u8], path: &Path) -> Result<Self> {
        let img = crate::pipeline::views::decode_image(bytes, path).map_err(|e| Error::Input(format!("texture {e}")))?.to_rgb8();
        if img.width() == 0 || img.height() == 0 {
            return Err(Error::Input(format!("{}: the texture is empty", path.display())));
        }
        let data = img.pixels().map(|p| [f32::from(p[0]) / 255.0, f32::from(p[1]) / 255.0, f32::from(p[2]) / 255.0]).collect();
        Ok(Texture { width: img.width() as usize, height: img.height() as usize, data })
    }

    /// Bilinear sample at texture coordinates (u right, v down; 1 = one copy), wrapping.
    ///
    /// Integer arithmetic for the wrap and the floor: `f32::rem_euclid` and `floor` are libm
    /// calls on baseline x86-64 (no SSE4.1 `roundps`), and were a fifth of a render's time.
    #[inline]
    pub fn sample(&self, u: f32, v: f32) -> [f32; 3] {
        /// `(floor(t), t - floor(t))` for |t| < 2^31, without a libm call.
        #[inline(always)]
        fn split(t: f32) -> (i64, f32) {
            let i = t as i64; // towards zero
            let i = if (i as f32) > t { i - 1 } else { i };
            (i, t - i as f32)
        }
        let (w, h) = (self.width as i64, self.height as i64);
        // Texel space of one copy; far-away copies (|u| in the millions) wrap first.
        let fold = |t: f32| if t.abs() < 1.0e6 { t } else { t - (t as i64) as f32 };
        let (xi, fx) = split(fold(u) * self.width as f32 - 0.5);
        let (yi, fy) = split(fold(v) * self.height as f32 - 0.5);
        let (xa, xb) = (xi.rem_euclid(w) as usize, (xi + 1).rem_euclid(w) as usize);
        let (ya, yb) = (yi.rem_euclid(h) as usize, (yi + 1).rem_euclid(h) as usize);
        let t = |x: usize, y: usize| self.data[y * self.width + x];
        let (a, b, c, d) = (t(xa, ya), t(xb, ya), t(xa, yb), t(xb, yb));
        let mut out = [0.0; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bot = c[k] + (d[k] - c[k]) * fx;
            out[k] = top + (bot - top) * fy;
        }
        out
    }
}

/// What a surface looks like.
#[derive(Debug, Clone)]
pub struct Material {
    /// RGB in [0, 1].
    pub color: [f32; 3],
    /// Multiplied with the colour when present.
    pub texture: Option<Arc<Texture>>,
    /// Lighting applies (false for nothing yet; kept for emissive surfaces).
    pub lit: bool,
}

/// A triangle in world coordinates.
#[derive(Debug, Clone)]
pub struct Triangle {
    /// Vertices, metres.
    pub p: [[f64; 3]; 3],
    /// Texture coordinates.
    pub uv: [[f32; 2]; 3],
    /// Index into [`Scene::materials`].
    pub material: usize,
    /// 0 room, 1 the target, 2.. distractors.
    pub object: u8,
}

/// Object id of the target in the renderer's id buffer.
pub const TARGET_ID: u8 = 1;

/// A robot pose on the floor: metres and radians.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Radians, counter-clockwise from +x.
    pub yaw: f64,
}

/// An object's footprint: an oriented rectangle on the floor.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Obstacle {
    /// Centre, world frame (m).
    pub center: [f64; 2],
    /// Half extents along the object's own x and y (m).
    pub half: [f64; 2],
    /// The object's yaw (rad).
    pub yaw: f64,
    /// Its id in the renderer's buffer (1 = the target).
    pub object: u8,
}

/// A loaded scene: triangles and materials in world coordinates, cameras, goal.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The scene file.
    pub path: PathBuf,
    /// As written.
    pub spec: SceneFile,
    /// Every triangle.
    pub triangles: Vec<Triangle>,
    /// Their materials.
    pub materials: Vec<Material>,
    /// The goal pose.
    pub goal: Pose,
    /// Floor footprints of the objects (x1, y1, x2, y2, object id), for the top-down plot.
    pub footprints: Vec<([f64; 4], u8)>,
    /// The objects' oriented footprints, for collisions (the target first).
    pub obstacles: Vec<Obstacle>,
}

fn rgb(c: [u8; 3]) -> [f32; 3] {
    [f32::from(c[0]) / 255.0, f32::from(c[1]) / 255.0, f32::from(c[2]) / 255.0]
}

/// A mesh triangle: its vertices and their texture coordinates.
pub type MeshTriangle = ([[f64; 3]; 3], [[f32; 2]; 3]);

/// A mesh in its own frame: triangles with texture coordinates and a part index
/// (builtin meshes colour legs darker than the seat).
#[derive(Debug, Clone, Default)]
pub struct Mesh {
    /// Triangles: vertices and texture coordinates.
    pub tris: Vec<MeshTriangle>,
    /// Per triangle: 0 main, 1 secondary part (drawn at 60% brightness).
    pub part: Vec<u8>,
}

impl Mesh {
    /// An axis-aligned box `lo..hi`, each face mapped to the whole texture.
    pub fn push_box(&mut self, lo: [f64; 3], hi: [f64; 3], part: u8) {
        let c = |i: usize| [if i & 1 == 0 { lo[0] } else { hi[0] }, if i & 2 == 0 { lo[1] } else { hi[1] }, if i & 4 == 0 { lo[2] } else { hi[2] }];
        // Faces as corner indices (bit 0 x, bit 1 y, bit 2 z), each a quad a-b-c-d.
        const FACES: [[usize; 4]; 6] = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]];
        for f in FACES {
            let uv = [[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]];
            self.tris.push(([c(f[0]), c(f[1]), c(f[2])], [uv[0], uv[1], uv[2]]));
            self.tris.push(([c(f[0]), c(f[2]), c(f[3])], [uv[0], uv[2], uv[3]]));
            self.part.extend([part, part]);
        }
    }

    /// A chair: 0.45 m square seat at 0.45 m, four legs, a back at -x up to 0.92 m; front faces +x.
    pub fn chair() -> Self {
        let mut m = Mesh::default();
        let (s, t) = (0.225, 0.035);
        m.push_box([-s, -s, 0.42], [s, s, 0.47], 0);
        m.push_box([-s, -s, 0.47], [-s + 0.04, s, 0.92], 0);
        for (x, y) in [(-s, -s), (-s, s - t), (s - t, -s), (s - t, s - t)] {
            m.push_box([x, y, 0.0], [x + t, y + t, 0.42], 1);
        }
        m
    }

    /// A table: 0.8 x 0.6 m top at 0.72 m, four legs.
    pub fn table() -> Self {
        let mut m = Mesh::default();
        let (a, b, t) = (0.4, 0.3, 0.05);
        m.push_box([-a, -b, 0.69], [a, b, 0.74], 0);
        for (x, y) in [(-a, -b), (-a, b - t), (a - t, -b), (a - t, b - t)] {
            m.push_box([x, y, 0.0], [x + t, y + t, 0.69], 1);
        }
        m
    }

    /// A unit cube standing on the floor: -0.5..0.5 in x and y, 0..1 in z.
    pub fn unit_box() -> Self {
        let mut m = Mesh::default();
        m.push_box([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0], 0);
        m
    }

    /// Parses an OBJ file: `v x y z`, `vt u v`, `f` with `i`, `i/t`, `i/t/n` or `i//n` corners
    /// (1-based, negative = from the end), polygons fanned into triangles. Other statements are
    /// ignored. Errors name the file and line.
    pub fn parse_obj(path: &Path, text: &str, y_up: bool) -> Result<Self> {
        let (mut v, mut vt): (Vec<[f64; 3]>, Vec<[f32; 2]>) = (Vec::new(), Vec::new());
        let mut m = Mesh::default();
        for (ln, line) in text.lines().enumerate() {
            let bad = |msg: String| Error::Input(format!("{} line {}: {msg}", path.display(), ln + 1));
            let line = line.split('#').next().unwrap_or("").trim();
            let mut it = line.split_whitespace();
            let Some(kind) = it.next() else { continue };
            let nums = |it: std::str::SplitWhitespace, n: usize| -> Result<Vec<f64>> {
                let vals: Vec<f64> = it.take(n).map(|s| s.parse::<f64>().map_err(|_| bad(format!("{s:?} is not a number")))).collect::<Result<_>>()?;
                if vals.len() < n || vals.iter().any(|x| !x.is_finite()) {
                    return Err(bad(format!("expected {n} finite numbers after `{kind}`")));
                }
                Ok(vals)
            };
            match kind {
                "v" => {
                    let p = nums(it, 3)?;
                    v.push(if y_up { [p[0], -p[2], p[1]] } else { [p[0], p[1], p[2]] });
                }
                "vt" => {
                    let t = nums(it, 2)?;
                    // OBJ's v runs up the image; ours runs down.
                    vt.push([t[0] as f32, 1.0 - t[1] as f32]);
                }
                "f" => {
                    let mut corners = Vec::new();
                    for c in it {
                        let mut parts = c.split('/');
                        let idx = |s: Option<&str>, n: usize, what: &str| -> Result<Option<usize>> {
                            match s {
                                None | Some("") => Ok(None),
                                Some(s) => {
                                    let i: i64 = s.parse().map_err(|_| bad(format!("face corner {c:?}: {s:?} is not an index")))?;
                                    let r = if i > 0 { i - 1 } else { n as i64 + i };
                                    if i == 0 || r < 0 || r >= n as i64 {
                                        return Err(bad(format!("face corner {c:?}: {what} index {i} out of range (1..={n})")));
                                    }
                                    Ok(Some(r as usize))
                                }
                            }
                        };
                        let vi = idx(parts.next(), v.len(), "vertex")?.ok_or_else(|| bad(format!("face corner {c:?} has no vertex index")))?;
                        let ti = idx(parts.next(), vt.len(), "texture")?;
                        corners.push((vi, ti));
                    }
                    if corners.len() < 3 {
                        return Err(bad(format!("a face needs at least 3 corners, found {}", corners.len())));
                    }
                    let uv = |t: Option<usize>| t.map_or([0.0, 0.0], |t| vt[t]);
                    for k in 1..corners.len() - 1 {
                        let (a, b, c) = (corners[0], corners[k], corners[k + 1]);
                        m.tris.push(([v[a.0], v[b.0], v[c.0]], [uv(a.1), uv(b.1), uv(c.1)]));
                        m.part.push(0);
                    }
                }
                _ => {}
            }
        }
        if m.tris.is_empty() {
            return Err(Error::Input(format!("{}: no faces (`f` lines): not a usable OBJ mesh", path.display())));
        }
        // Stand it on the floor, footprint centred on the origin.
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for (p, _) in &m.tris {
            for q in p {
                for k in 0..3 {
                    lo[k] = lo[k].min(q[k]);
                    hi[k] = hi[k].max(q[k]);
                }
            }
        }
        let shift = [-(lo[0] + hi[0]) / 2.0, -(lo[1] + hi[1]) / 2.0, -lo[2]];
        for (p, _) in &mut m.tris {
            for q in p.iter_mut() {
                for k in 0..3 {
                    q[k] += shift[k];
                }
            }
        }
        Ok(m)
    }
}

impl Scene {
    /// Whether `(x, y)` lies strictly inside the room's walls.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let r = &self.spec.room;
        r.min[0] < x && x < r.max[0] && r.min[1] < y && y < r.max[1]
    }

    /// Reads and builds a scene file; every error names the file it is about.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let (source, file) = Source::of(&path)?;
        let bytes = source.read(&file, &path)?;
        let spec: SceneFile = serde_json::from_slice(&bytes).map_err(|e| Error::Json { path: path.clone(), source: e })?;
        Self::build_from(path, spec, source)
    }

    /// Builds a scene from its parsed file; `path` resolves the assets and names errors.
    pub fn build(path: PathBuf, spec: SceneFile) -> Result<Self> {
        let source = Source::of(&path)?.0;
        Self::build_from(path, spec, source)
    }

    /// The scene file and every asset it names, with their bytes (what the scene is made of).
    pub fn files(&self) -> Result<Vec<(String, Vec<u8>)>> {
        let (source, file) = Source::of(&self.path)?;
        let spec = &self.spec;
        let mut names: Vec<String> = spec.room.floor_texture.iter().chain(&spec.room.wall_textures).cloned().collect();
        for o in std::iter::once(&spec.target).chain(&spec.distractors) {
            if !o.mesh.starts_with("builtin:") {
                names.push(o.mesh.clone());
            }
            names.extend(o.texture.clone());
        }
        names.sort();
        names.dedup();
        let mut out = vec![(file.clone(), source.read(&file, &self.path)?)];
        for n in names {
            let label = source.label(&self.path, &n);
            out.push((n.clone(), source.read(&n, &label)?));
        }
        Ok(out)
    }

    fn build_from(path: PathBuf, spec: SceneFile, source: Source) -> Result<Self> {
        let bad = |field: &str, msg: String| Error::config(&path, field, msg);
        let c = &spec.camera;
        if (c.width, c.height) != (VIEW_WIDTH, VIEW_HEIGHT) {
            return Err(bad("camera", format!("{}x{} (width x height), but the pipeline's views are {VIEW_WIDTH}x{VIEW_HEIGHT}", c.width, c.height)));
        }
        if !(c.fx > 0.0 && c.fy > 0.0 && c.near > 0.0 && c.mount_height.is_finite()) {
            return Err(bad("camera", "fx, fy and near must be positive".into()));
        }
        let r = &spec.room;
        if !(r.max[0] > r.min[0] && r.max[1] > r.min[1] && r.height > 0.0 && r.floor_tile_m > 0.0 && r.wall_tile_m > 0.0) {
            return Err(bad("room", "needs max > min, a positive height and positive tile sizes".into()));
        }
        if spec.prompt.trim().is_empty() {
            return Err(bad("prompt", "is empty".into()));
        }
        let texture = |name: &str| -> Result<Arc<Texture>> {
            let label = source.label(&path, name);
            Ok(Arc::new(Texture::decode(&source.read(name, &label)?, &label)?))
        };
        let mut materials = Vec::new();
        let mut triangles = Vec::new();
        let add_material = |m: Material, materials: &mut Vec<Material>| {
            materials.push(m);
            materials.len() - 1
        };

        // Room: floor, ceiling, walls (texture coordinates in tiles).
        let floor_tex = r.floor_texture.as_deref().map(texture).transpose()?;
        let aspect = |t: &Option<Arc<Texture>>| t.as_ref().map_or(1.0, |t| t.height as f64 / t.width as f64);
        let (fw, fh) = (r.floor_tile_m, r.floor_tile_m * aspect(&floor_tex));
        let floor = add_material(Material { color: rgb(r.floor_color), texture: floor_tex, lit: true }, &mut materials);
        let ceiling = add_material(Material { color: rgb(r.ceiling_color), texture: None, lit: true }, &mut materials);
        let (x0, y0, x1, y1, h) = (r.min[0], r.min[1], r.max[0], r.max[1], r.height);
        let quad = |tris: &mut Vec<Triangle>, p: [[f64; 3]; 4], uv: [[f32; 2]; 4], material: usize| {
            tris.push(Triangle { p: [p[0], p[1], p[2]], uv: [uv[0], uv[1], uv[2]], material, object: 0 });
            tris.push(Triangle { p: [p[0], p[2], p[3]], uv: [uv[0], uv[2], uv[3]], material, object: 0 });
        };
        let fuv = |x: f64, y: f64| [(x / fw) as f32, (-y / fh) as f32];
        quad(&mut triangles, [[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]], [fuv(x0, y0), fuv(x1, y0), fuv(x1, y1), fuv(x0, y1)], floor);
        quad(&mut triangles, [[x0, y0, h], [x1, y0, h], [x1, y1, h], [x0, y1, h]], [[0.0; 2]; 4], ceiling);
        let walls = [([x0, y0], [x1, y0]), ([x1, y0], [x1, y1]), ([x1, y1], [x0, y1]), ([x0, y1], [x0, y0])];
        for (i, (a, b)) in walls.iter().enumerate() {
            let tex = if r.wall_textures.is_empty() { None } else { Some(texture(&r.wall_textures[i % r.wall_textures.len()])?) };
            let (tw, th) = (r.wall_tile_m, r.wall_tile_m * aspect(&tex));
            let m = add_material(Material { color: rgb(r.wall_color), texture: tex, lit: true }, &mut materials);
            let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            let (u1, v1) = ((len / tw) as f32, (h / th) as f32);
            quad(&mut triangles, [[a[0], a[1], 0.0], [b[0], b[1], 0.0], [b[0], b[1], h], [a[0], a[1], h]], [[0.0, v1], [u1, v1], [u1, 0.0], [0.0, 0.0]], m);
        }

        // Objects.
        let mut footprints = Vec::new();
        let mut obstacles = Vec::new();
        let objects = std::iter::once(&spec.target).chain(&spec.distractors);
        for (k, o) in objects.enumerate() {
            let field = if k == 0 { "target".to_string() } else { format!("distractors[{}]", k - 1) };
            let id = u8::try_from(k + 1).map_err(|_| bad("distractors", "at most 254 objects".into()))?;
            let mesh = match o.mesh.as_str() {
                "builtin:chair" => Mesh::chair(),
                "builtin:table" => Mesh::table(),
                "builtin:box" => Mesh::unit_box(),
                s if s.starts_with("builtin:") => {
                    return Err(bad(&field, format!("unknown mesh {s:?}: builtin:chair, builtin:table, builtin:box or an OBJ file")));
                }
                file => {
                    let p = source.label(&path, file);
                    let y_up = match o.up.as_str() {
                        "y" => true,
                        "z" => false,
                        u => return Err(bad(&field, format!("up is {u:?}, expected \"y\" or \"z\""))),
                    };
                    let bytes = source.read(file, &p)?;
                    let text = String::from_utf8(bytes).map_err(|_| Error::Input(format!("{}: not a text (OBJ) file", p.display())))?;
                    Mesh::parse_obj(&p, &text, y_up)?
                }
            };
            // Not `<= 0.0`: a NaN scale must fail too.
            #[allow(clippy::neg_cmp_op_on_partial_ord)]
            if o.scale.iter().any(|s| !(*s > 0.0)) {
                return Err(bad(&field, format!("scale {:?} must be positive", o.scale)));
            }
            let tex = o.texture.as_deref().map(texture).transpose()?;
            let base = rgb(o.color);
            let dark = base.map(|v| v * 0.6);
            let main = add_material(Material { color: base, texture: tex.clone(), lit: true }, &mut materials);
            let second = add_material(Material { color: dark, texture: tex, lit: true }, &mut materials);
            let (s, cy) = (o.yaw_deg.to_radians().sin(), o.yaw_deg.to_radians().cos());
            let place = |q: [f64; 3]| {
                let (x, y, z) = (q[0] * o.scale[0], q[1] * o.scale[1], q[2] * o.scale[2]);
                [o.position[0] + cy * x - s * y, o.position[1] + s * x + cy * y, z]
            };
            let mut fp = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
            // The footprint in the object's own frame (scaled, not yet turned).
            let mut own = fp;
            for (p, _) in &mesh.tris {
                for q in p {
                    let (x, y) = (q[0] * o.scale[0], q[1] * o.scale[1]);
                    own = [own[0].min(x), own[1].min(y), own[2].max(x), own[3].max(y)];
                }
            }
            let (lx, ly) = ((own[0] + own[2]) / 2.0, (own[1] + own[3]) / 2.0);
            obstacles.push(Obstacle {
                center: [o.position[0] + cy * lx - s * ly, o.position[1] + s * lx + cy * ly],
                half: [(own[2] - own[0]) / 2.0, (own[3] - own[1]) / 2.0],
                yaw: o.yaw_deg.to_radians(),
                object: id,
            });
            for ((p, uv), part) in mesh.tris.iter().zip(&mesh.part) {
                let p = p.map(place);
                for q in &p {
                    fp = [fp[0].min(q[0]), fp[1].min(q[1]), fp[2].max(q[0]), fp[3].max(q[1])];
                }
                triangles.push(Triangle { p, uv: *uv, material: if *part == 0 { main } else { second }, object: id });
            }
            footprints.push((fp, id));
        }
        let g = spec.goal;
        let goal = Pose { x: g.x, y: g.y, yaw: g.yaw_deg.to_radians() };
        let scene = Scene { path: path.clone(), spec, triangles, materials, goal, footprints, obstacles };
        // Where things stand must mean something: inside the room.
        let room = &scene.spec.room;
        let objects = std::iter::once(("target".to_string(), &scene.spec.target)).chain(scene.spec.distractors.iter().enumerate().map(|(k, o)| (format!("distractors[{k}]"), o)));
        for (field, o) in objects {
            if !scene.contains(o.position[0], o.position[1]) {
                return Err(bad(&field, format!("position {:?} is outside the room ({:?} .. {:?})", o.position, room.min, room.max)));
            }
        }
        if !scene.contains(g.x, g.y) {
            return Err(bad("goal", format!("({}, {}) is outside the room ({:?} .. {:?})", g.x, g.y, room.min, room.max)));
        }
        Ok(scene)
    }

    /// The prompt (`target_object.txt`).
    pub fn prompt(&self) -> &str {
        self.spec.prompt.trim()
    }
}
