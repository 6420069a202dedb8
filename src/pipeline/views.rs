//! Camera views in, panorama out (docs/DESIGN.md (One control step) Inputs and step 1).
//!
//! A view set is the four views 0 front, 1 right, 2 back, 3 left, each an RGB
//! image of 640 x 480 (height x width). Images of another size are resized to
//! it as the reference does (`transforms.Resize([640, 480])` on a PIL image):
//! Pillow's antialiased bilinear filter, reproduced bit for bit
//! ([`U8Kernel::Pillow`]), on 8-bit RGB. Then `ToTensor`: `u8 / 255` in f32.
//! Alpha is dropped and grey is replicated, as PIL's `convert("RGB")` does.

use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::error::{Error, Result};
use crate::nn::resample_u8::{U8Kernel, resize_u8};

/// Views per observation, in panorama order.
pub const NUM_VIEWS: usize = 4;
/// View height after resizing (docs/DESIGN.md (One control step)).
pub const VIEW_HEIGHT: usize = 640;
/// View width after resizing.
pub const VIEW_WIDTH: usize = 480;
/// File extensions looked for, in this order, for view `i` of a directory.
pub const EXTENSIONS: [&str; 3] = ["jpg", "jpeg", "png"];

/// Four RGB views of 640 x 480, in panorama order.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewSet {
    views: Vec<RgbImage>,
}

/// The largest side of an image accepted as a view, in pixels (a claimed size above it is refused
/// before anything is allocated).
pub const MAX_VIEW_SIDE: u32 = 16384;
/// The most memory the decoder of one view may allocate (256 MiB: a 16384 x 5461 RGB image).
pub const MAX_VIEW_DECODE_BYTES: u64 = 256 << 20;
/// The largest view file read (64 MiB); a bigger one is refused without being read.
pub const MAX_VIEW_FILE_BYTES: u64 = 64 << 20;

/// Where a view came from, for error messages.
fn label(source: &Path) -> String {
    source.display().to_string()
}

/// Decodes one image (JPEG or PNG, any size) and brings it to 640 x 480 RGB.
/// `source` names it in errors (a path, or e.g. `view 2 (base64)`).
///
/// The decoder is bounded: a side above [`MAX_VIEW_SIDE`] or a decoded size above
/// [`MAX_VIEW_DECODE_BYTES`] is an error, found from the header before the pixels are allocated.
pub fn decode_view(bytes: &[u8], source: &Path) -> Result<RgbImage> {
    let cannot = |e: &dyn std::fmt::Display| Error::Input(format!("{}: cannot decode the image (JPEG or PNG expected): {e}", label(source)));
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes)).with_guessed_format().map_err(|e| cannot(&e))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_VIEW_SIDE);
    limits.max_image_height = Some(MAX_VIEW_SIDE);
    limits.max_alloc = Some(MAX_VIEW_DECODE_BYTES);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| match e {
        image::ImageError::Limits(_) => Error::Input(format!(
            "{}: the image is too large: {e} (at most {MAX_VIEW_SIDE} pixels a side and {} MiB decoded)",
            label(source),
            MAX_VIEW_DECODE_BYTES >> 20
        )),
        e => cannot(&e),
    })?;
    if img.width() == 0 || img.height() == 0 {
        return Err(Error::Input(format!("{}: the image is empty", label(source))));
    }
    Ok(resize_view(img.to_rgb8()))
}

/// `transforms.Resize([640, 480])` on a PIL RGB image: Pillow's bilinear filter (antialiased),
/// bit for bit; a 640 x 480 image is returned as it is.
pub fn resize_view(img: RgbImage) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if (h, w) == (VIEW_HEIGHT, VIEW_WIDTH) {
        return img;
    }
    let data = resize_u8(img.as_raw(), 3, (h, w), (VIEW_HEIGHT, VIEW_WIDTH), U8Kernel::Pillow);
    RgbImage::from_raw(VIEW_WIDTH as u32, VIEW_HEIGHT as u32, data).expect("resize_u8 returns 640 x 480 x 3 bytes")
}

/// Reads a view file: a regular file of at most [`MAX_VIEW_FILE_BYTES`] (a device, a FIFO or a
/// directory is refused without being read, so `/dev/zero` or a pipe cannot hang or fill memory).
pub fn read_view_file(path: &Path) -> Result<Vec<u8>> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let meta = file.metadata().map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::Input(format!("{}: not a regular file (a view must be a JPEG or PNG file)", path.display())));
    }
    if meta.len() > MAX_VIEW_FILE_BYTES {
        return Err(Error::Input(format!(
            "{}: {} bytes, more than the {} MiB a view file may have",
            path.display(),
            meta.len(),
            MAX_VIEW_FILE_BYTES >> 20
        )));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    // A file growing while it is read still stops at the limit.
    file.take(MAX_VIEW_FILE_BYTES + 1).read_to_end(&mut bytes).map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > MAX_VIEW_FILE_BYTES {
        return Err(Error::Input(format!("{}: more than the {} MiB a view file may have", path.display(), MAX_VIEW_FILE_BYTES >> 20)));
    }
    Ok(bytes)
}

/// The photographs `lastmeter demo` and `lastmeter bench` run on, built into the binary (the e2e
/// fixture's `goal` and `moved` view sets, 0.3 MB of PNG), so that a binary copied to another
/// machine runs them with nothing beside it.
pub fn bundled(set: &str) -> Result<ViewSet> {
    macro_rules! set {
        ($name:literal) => {
            [
                include_bytes!(concat!("../../tests/fixtures/e2e/views/", $name, "/0.png")).as_slice(),
                include_bytes!(concat!("../../tests/fixtures/e2e/views/", $name, "/1.png")).as_slice(),
                include_bytes!(concat!("../../tests/fixtures/e2e/views/", $name, "/2.png")).as_slice(),
                include_bytes!(concat!("../../tests/fixtures/e2e/views/", $name, "/3.png")).as_slice(),
            ]
        };
    }
    let files: [&[u8]; NUM_VIEWS] = match set {
        "goal" => set!("goal"),
        "moved" => set!("moved"),
        other => return Err(Error::Input(format!("no bundled view set {other:?}: expected goal or moved"))),
    };
    let views = files
        .iter()
        .enumerate()
        .map(|(i, b)| decode_view(b, Path::new(&format!("<bundled {set} view {i}>"))))
        .collect::<Result<Vec<_>>>()?;
    ViewSet::new(views)
}

/// The file of view `i` in `dir`: `i.jpg`, `i.jpeg` or `i.png` (exactly one of them).
pub fn view_path(dir: &Path, i: usize) -> Result<PathBuf> {
    let found: Vec<PathBuf> = EXTENSIONS.iter().map(|e| dir.join(format!("{i}.{e}"))).filter(|p| p.is_file()).collect();
    match found.len() {
        1 => Ok(found.into_iter().next().expect("one")),
        0 => Err(Error::Input(format!(
            "{}: view {i} is missing: expected {i}.jpg, {i}.jpeg or {i}.png (views 0 front, 1 right, 2 back, 3 left)",
            dir.display()
        ))),
        _ => Err(Error::Input(format!(
            "{}: view {i} is ambiguous: {}",
            dir.display(),
            found.iter().map(|p| p.file_name().unwrap_or_default().to_string_lossy().into_owned()).collect::<Vec<_>>().join(", ")
        ))),
    }
}

impl ViewSet {
    /// Four images, each brought to 640 x 480 ([`resize_view`]).
    pub fn new(views: Vec<RgbImage>) -> Result<Self> {
        if views.len() != NUM_VIEWS {
            return Err(Error::Input(format!("{} views given, expected {NUM_VIEWS} (front, right, back, left)", views.len())));
        }
        Ok(ViewSet { views: views.into_iter().map(resize_view).collect() })
    }

    /// Reads views `0`..`3` of a directory (`.jpg`, `.jpeg` or `.png`).
    pub fn from_dir(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        if !dir.is_dir() {
            return Err(Error::io(dir, std::io::Error::new(std::io::ErrorKind::NotFound, "not a directory of views 0..3")));
        }
        let paths = (0..NUM_VIEWS).map(|i| view_path(dir, i)).collect::<Result<Vec<_>>>()?;
        Self::from_files(&paths)
    }

    /// Reads four image files, in panorama order.
    pub fn from_files(paths: &[PathBuf]) -> Result<Self> {
        if paths.len() != NUM_VIEWS {
            return Err(Error::Input(format!("{} view files given, expected {NUM_VIEWS} (front, right, back, left)", paths.len())));
        }
        use rayon::prelude::*;
        // Decoded in parallel: four JPEGs are a good part of a step on the small models.
        let views = paths.par_iter().map(|p| read_view_file(p).and_then(|b| decode_view(&b, p))).collect::<Result<Vec<_>>>()?;
        Ok(ViewSet { views })
    }

    /// The views, 640 x 480 each.
    pub fn views(&self) -> &[RgbImage] {
        &self.views
    }

    /// View `i` as `ToTensor` gives it: `[3, 640, 480]` in `[0, 1]` (`u8 / 255` in f32).
    pub fn view_chw(&self, i: usize) -> Vec<f32> {
        let plane = VIEW_HEIGHT * VIEW_WIDTH;
        let mut out = vec![0.0f32; 3 * plane];
        for (p, px) in self.views[i].as_raw().chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[c * plane + p] = f32::from(px[c]) / 255.0;
            }
        }
        out
    }

    /// The panorama `[3, 640, 1920]` in `[0, 1]`: the views side by side.
    pub fn panorama_chw(&self) -> Vec<f32> {
        let (h, w) = (VIEW_HEIGHT, VIEW_WIDTH);
        let pw = NUM_VIEWS * w;
        let mut out = vec![0.0f32; 3 * h * pw];
        for (v, view) in self.views.iter().enumerate() {
            for (p, px) in view.as_raw().chunks_exact(3).enumerate() {
                let (y, x) = (p / w, p % w);
                for c in 0..3 {
                    out[(c * h + y) * pw + v * w + x] = f32::from(px[c]) / 255.0;
                }
            }
        }
        out
    }

    /// The panorama as an 8-bit image, 1920 x 640.
    pub fn panorama_rgb(&self) -> RgbImage {
        let (h, w) = (VIEW_HEIGHT, VIEW_WIDTH);
        let mut out = RgbImage::new((NUM_VIEWS * w) as u32, h as u32);
        for (v, view) in self.views.iter().enumerate() {
            image::imageops::replace(&mut out, view, (v * w) as i64, 0);
        }
        out
    }
}

/// Panorama height.
pub const PANORAMA_HEIGHT: usize = VIEW_HEIGHT;
/// Panorama width.
pub const PANORAMA_WIDTH: usize = NUM_VIEWS * VIEW_WIDTH;

/// Encodes an RGB image as a baseline JPEG of `quality` (1-100); `what` names it in errors.
pub fn encode_jpeg(img: &image::RgbImage, quality: u8, what: &Path) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    let (w, h) = (u16::try_from(img.width()), u16::try_from(img.height()));
    let (Ok(w), Ok(h)) = (w, h) else {
        return Err(Error::Input(format!("{}: {}x{} is too large for JPEG", what.display(), img.width(), img.height())));
    };
    jpeg_encoder::Encoder::new(&mut bytes, quality)
        .encode(img.as_raw(), w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| Error::Input(format!("{}: cannot encode JPEG: {e}", what.display())))?;
    Ok(bytes)
}
