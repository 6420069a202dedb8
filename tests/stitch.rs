//! `pipeline::stitch` against `tools/stitch_oracle.py`: the reference's front-camera stitching
//! (SpotStack's OpenGL render) restated in numpy, on seeded synthetic cameras and images
//! (`tests/fixtures/stitch/`, rewritten by `python tools/stitch_oracle.py`).

use std::path::Path;

use image::{GenericImageView, RgbImage};

use crate::common;

use lastmeter::pipeline::stitch::{self, CameraImage, FRONT_LEFT, FRONT_RIGHT};

fn load_png(path: &Path) -> RgbImage {
    image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8()
}

/// Worst absolute difference over all channels, and how many channel values differ at all.
fn compare(got: &RgbImage, want: &RgbImage) -> (u8, usize) {
    assert_eq!(got.dimensions(), want.dimensions());
    let mut worst = 0u8;
    let mut differing = 0usize;
    for (a, b) in got.as_raw().iter().zip(want.as_raw()) {
        let d = a.abs_diff(*b);
        worst = worst.max(d);
        differing += (d != 0) as usize;
    }
    (worst, differing)
}

#[test]
fn front_stitch_matches_oracle() {
    let root = common::fixture_root("stitch");
    let mut cases = 0;
    for name in ["spot_like", "mixed"] {
        let dir = root.join(name);
        let left = CameraImage::from_json_file(dir.join(format!("{FRONT_LEFT}.json"))).unwrap();
        let right = CameraImage::from_json_file(dir.join(format!("{FRONT_RIGHT}.json"))).unwrap();
        let want = load_png(&dir.join("stitched.png"));
        let got = if want.dimensions() == (stitch::FRONT_WIDTH, stitch::FRONT_HEIGHT) {
            stitch::stitch_front(&left, &right).unwrap()
        } else {
            stitch::stitch_front_sized(&left, &right, want.width(), want.height()).unwrap()
        };
        let (worst, differing) = compare(&got, &want);
        let total = got.as_raw().len();
        eprintln!("{name}: {}x{}: worst |diff| {worst} grey level(s), {differing} of {total} channel values differ", got.width(), got.height());
        // Both sides compute the same float64 formulas (in an order that differs only inside
        // dot products and numpy's matmul), so values agree to ~1e-15 before the final
        // round(255 c); a value within that of a .5 tie can round either way: 1 grey level, and
        // only for a handful of values. Anything more is a real difference (a half-texel shift
        // changes hundreds of thousands of values by many levels).
        assert!(worst <= 1, "{name}: worst |diff| {worst} > 1 grey level");
        assert!(differing * 10_000 <= total, "{name}: {differing} of {total} values differ (more than 0.01% of ties)");
        cases += 1;
    }
    assert_eq!(cases, 2);
}

#[test]
fn fixture_has_uncovered_and_full_size_regions() {
    // The fixtures exercise what they are meant to: the full 1080 x 720 output, and black where
    // neither camera sees the plane (checked from the oracle's own counts).
    let root = common::fixture_root("stitch");
    for name in ["spot_like", "mixed"] {
        let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(root.join(name).join("case.json")).unwrap()).unwrap();
        assert!(meta["black"].as_u64().unwrap() > 1000, "{name}: {meta}");
    }
    let full = load_png(&root.join("spot_like").join("stitched.png"));
    assert_eq!(full.dimensions(), (1080, 720));
}

#[test]
fn reference_views_order_and_rotations() {
    let root = common::fixture_root("stitch");
    let dir = root.join("spot_like");
    let left = CameraImage::from_json_file(dir.join(format!("{FRONT_LEFT}.json"))).unwrap();
    let right = CameraImage::from_json_file(dir.join(format!("{FRONT_RIGHT}.json"))).unwrap();
    let views_dir = root.join("views");
    let src = |n: &str| load_png(&views_dir.join(format!("{n}.png")));
    let expected = |n: &str| load_png(&views_dir.join(format!("{n}.expected.png")));
    let views = stitch::reference_views(&left, &right, &src(stitch::LEFT), &src(stitch::BACK), &src(stitch::RIGHT)).unwrap();
    assert_eq!(views.len(), 4);
    assert_eq!(views[0], stitch::stitch_front(&left, &right).unwrap());
    // PIL's own Image.rotate output, byte for byte.
    assert_eq!(views[1], expected(stitch::LEFT));
    assert_eq!(views[2], expected(stitch::BACK));
    assert_eq!(views[3], expected(stitch::RIGHT));
    assert_ne!(views[3], src(stitch::RIGHT));
}

#[test]
fn camera_json_errors_name_the_field() {
    let dir = common::fixture_root("stitch").join("spot_like");
    let json = std::fs::read_to_string(dir.join(format!("{FRONT_LEFT}.json"))).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["intrinsics"]["fx"] = serde_json::json!(0.0);
    let e = CameraImage::from_json_slice(v.to_string().as_bytes(), &dir, Path::new("left.json")).unwrap_err().to_string();
    assert!(e.contains("left.json") && e.contains("intrinsics.fx"), "{e}");

    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["width"] = serde_json::json!(641);
    let e = CameraImage::from_json_slice(v.to_string().as_bytes(), &dir, Path::new("left.json")).unwrap_err().to_string();
    assert!(e.contains("`width`") && e.contains("641 x 480"), "{e}");

    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["vision_T_body"]["rotation"] = serde_json::json!({"w": 0.0, "x": 0.0, "y": 0.0, "z": 0.0});
    let e = CameraImage::from_json_slice(v.to_string().as_bytes(), &dir, Path::new("left.json")).unwrap_err().to_string();
    assert!(e.contains("vision_T_body.rotation"), "{e}");

    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    v["focal"] = serde_json::json!(1);
    let e = CameraImage::from_json_slice(v.to_string().as_bytes(), &dir, Path::new("left.json")).unwrap_err().to_string();
    assert!(e.contains("unknown field") && e.contains("focal"), "{e}");

    // Inline bytes work as the file does.
    use base64::Engine;
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let bytes = std::fs::read(dir.join(v["image"].as_str().unwrap())).unwrap();
    v.as_object_mut().unwrap().remove("image");
    v["image_base64"] = serde_json::json!(base64::engine::general_purpose::STANDARD.encode(bytes));
    let inline = CameraImage::from_json_slice(v.to_string().as_bytes(), Path::new("/nonexistent"), Path::new("left.json")).unwrap();
    let file = CameraImage::from_json_file(dir.join(format!("{FRONT_LEFT}.json"))).unwrap();
    assert_eq!(inline.image(), file.image());

    // Swapped cameras are refused, not stitched into a plausible wrong image.
    let right = CameraImage::from_json_file(dir.join(format!("{FRONT_RIGHT}.json"))).unwrap();
    let e = stitch::stitch_front(&right, &file).unwrap_err().to_string();
    assert!(e.contains("front_left") && e.contains(FRONT_RIGHT), "{e}");
}

/// A capture directory in `parent`: the `spot_like` front pair and the side images.
fn capture(parent: &Path) -> std::path::PathBuf {
    let root = common::fixture_root("stitch");
    let dir = parent.join("capture");
    common::copy_dir(&root.join("spot_like"), &dir);
    for name in [stitch::LEFT, stitch::BACK, stitch::RIGHT] {
        std::fs::copy(root.join("views").join(format!("{name}.png")), dir.join(format!("{name}.png"))).unwrap();
    }
    dir
}

/// A camera directory (the two front cameras' JSON + images, the side images) gives the
/// reference's four views; `serve` takes the same directory as `"cameras"`.
#[test]
fn camera_dir_gives_reference_views_and_serve_reads_it() {
    let root = common::fixture_root("stitch");
    let tmp = common::tempdir();
    let dir = capture(tmp.path());
    let views = stitch::views_from_camera_dir(&dir).unwrap();
    let want = [
        load_png(&root.join("spot_like").join("stitched.png")),
        load_png(&root.join("views").join(format!("{}.expected.png", stitch::LEFT))),
        load_png(&root.join("views").join(format!("{}.expected.png", stitch::BACK))),
        load_png(&root.join("views").join(format!("{}.expected.png", stitch::RIGHT))),
    ];
    for (i, (got, want)) in views.iter().zip(&want).enumerate() {
        assert_eq!(compare(got, want), (0, 0), "view {i}");
    }
    let req = serde_json::json!({"cmd": "step", "cameras": dir.to_str().unwrap()});
    assert!(lastmeter::serve::parse_request(&req).is_ok());
    // A missing side image and both fields at once are errors that say what to fix.
    std::fs::remove_file(dir.join(format!("{}.png", stitch::BACK))).unwrap();
    let e = stitch::views_from_camera_dir(&dir).unwrap_err().to_string();
    assert!(e.contains("back_fisheye_image.jpg, .jpeg, .png is missing"), "{e}");
    let both = serde_json::json!({"cmd": "step", "cameras": dir.to_str().unwrap(), "views": "x"});
    let e = lastmeter::serve::parse_request(&both).err().unwrap().to_string();
    assert!(e.contains("not both"), "{e}");
}

/// `lastmeter step --cameras` stitches both captures itself; a view directory given as a
/// capture is one error naming the missing camera file.
#[test]
fn step_cli_takes_camera_captures() {
    let tmp = common::tempdir();
    let capture = capture(tmp.path());
    let weights = common::fixture_root("e2e").join("weights");
    let run = |goal: &Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter"))
            .args(["step", "--cameras", "--prompt", "chair", "--weights"])
            .arg(&weights)
            .arg("--goal")
            .arg(goal)
            .arg("--current")
            .arg(&capture)
            .output()
            .unwrap()
    };
    let o = run(&capture);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(json["action"].is_object(), "{json}");
    let views = tmp.path().join("views");
    std::fs::create_dir(&views).unwrap();
    let o = run(&views);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("frontleft_fisheye_image.json") && err.lines().count() == 1, "{err}");
}

/// `lastmeter views` writes a capture's four views as the reference's 0..3.jpg (native sizes,
/// the stitched front first), refuses to overwrite them without --force, and does every capture
/// of a robot dataset, skipping those already done.
#[test]
fn views_cli_writes_capture_and_dataset_views() {
    let tmp = common::tempdir();
    let cap = capture(tmp.path());
    let run = |args: &[&std::ffi::OsStr]| std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter")).arg("views").args(args).output().unwrap();
    let out = tmp.path().join("step");
    let o = run(&["--cameras".as_ref(), cap.as_os_str(), "--out".as_ref(), out.as_os_str()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want = stitch::views_from_camera_dir(&cap).unwrap();
    for (i, w) in want.iter().enumerate() {
        let path = out.join(format!("{i}.jpg"));
        assert_eq!(image::open(&path).unwrap().dimensions(), w.dimensions(), "view {i}");
        // The stitched view itself, through JPEG at quality 75.
        let want = lastmeter::pipeline::views::encode_jpeg(w, stitch::VIEW_JPEG_QUALITY, &path).unwrap();
        assert!(std::fs::read(&path).unwrap() == want, "view {i}: not the stitched view's JPEG");
    }
    let o = run(&["--cameras".as_ref(), cap.as_os_str(), "--out".as_ref(), out.as_os_str()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("0.jpg: already written") && err.lines().count() == 1, "{err}");
    assert!(run(&["--cameras".as_ref(), cap.as_os_str(), "--out".as_ref(), out.as_os_str(), "--force".as_ref()]).status.success());

    let ds = tmp.path().join("dataset");
    for step in ["Goal_Images", "000/00", "000/01"] {
        common::copy_dir(&cap, &ds.join(step).join("cameras"));
    }
    let o = run(&["--dataset".as_ref(), ds.as_os_str()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let json: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((json["written"].as_u64(), json["skipped"].as_u64()), (Some(3), Some(0)), "{json}");
    assert!(ds.join("000/01/3.jpg").is_file() && ds.join("Goal_Images/0.jpg").is_file());
    let o = run(&["--dataset".as_ref(), ds.as_os_str()]);
    let json: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((json["written"].as_u64(), json["skipped"].as_u64()), (Some(0), Some(3)), "{json}");
    // A broken capture is one line naming it.
    std::fs::remove_file(ds.join("000/01/cameras").join(format!("{FRONT_RIGHT}.json"))).unwrap();
    let o = run(&["--dataset".as_ref(), ds.as_os_str(), "--force".as_ref()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("000/01/cameras") && err.lines().count() == 1, "{err}");
}
