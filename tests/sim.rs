//! The closed-loop simulator (src/sim/): scene errors, the renderer's determinism, camera order
//! and masks, the collected dataset read back with the reference's `SingleStepDataset` rules,
//! expert rollouts, and the whole loop collect -> extract -> train -> rollout on the small models.

use crate::common;

use std::path::{Path, PathBuf};

use lastmeter::pipeline::views::{PANORAMA_WIDTH, VIEW_HEIGHT, VIEW_WIDTH};
use lastmeter::sim::expert::{self, expert_action};
use lastmeter::sim::render;
use lastmeter::sim::scene::{Pose, Scene, default_scene_path};
use lastmeter::train::emb::{self, EmbDir};
use serde_json::Value;

fn lastmeter(args: &[&str]) -> (bool, String, String) {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter")).args(args).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Which views (0..3) the mask touches.
fn mask_views(m: &lastmeter::pipeline::Mask) -> [bool; 4] {
    let mut v = [false; 4];
    for y in 0..m.height() {
        for x in 0..m.width() {
            if m.get(y, x) {
                v[x / VIEW_WIDTH] = true;
            }
        }
    }
    v
}

#[test]
fn bad_scene_files_name_the_file() {
    let tmp = common::tempdir();
    let missing = tmp.path().join("nope.json");
    let e = Scene::load(&missing).unwrap_err().to_string();
    assert!(e.contains("nope.json"), "{e}");
    // (scene file, its text, the file the message must name, what it must say)
    let cases = [
        ("bad.json", "{\"target\": ", "bad.json", "invalid JSON"),
        ("typo.json", r#"{"target": {"mesh": "builtin:chair"}, "camra": {}}"#, "typo.json", "camra"),
        ("notarget.json", r#"{"prompt": "chair"}"#, "notarget.json", "target"),
        ("size.json", r#"{"target": {"mesh": "builtin:chair"}, "camera": {"width": 640, "height": 480}}"#, "size.json", "480x640"),
        ("builtin.json", r#"{"target": {"mesh": "builtin:sofa"}}"#, "builtin.json", "builtin:sofa"),
        ("noobj.json", r#"{"target": {"mesh": "missing.obj"}}"#, "missing.obj", "No such file"),
        ("badobj.json", r#"{"target": {"mesh": "bad.obj"}}"#, "bad.obj line 2", "not a number"),
        ("notex.json", r#"{"target": {"mesh": "builtin:chair", "texture": "none.jpg"}}"#, "none.jpg", "No such file"),
    ];
    std::fs::write(tmp.path().join("bad.obj"), "v 0 0 0\nv 1 x 0\nf 1 2 3\n").unwrap();
    for (name, text, file, expect) in cases {
        let p = tmp.path().join(name);
        std::fs::write(&p, text).unwrap();
        let e = Scene::load(&p).unwrap_err().to_string();
        assert!(e.contains(file) && e.contains(expect), "{name}: {e}");
    }
    // The CLI gives one line and a non-zero exit, no panic.
    let (ok, _, err) = lastmeter(&["sim", "render", "--scene", s(&tmp.path().join("bad.json")), "--out", s(&tmp.path().join("r"))]);
    assert!(!ok && err.contains("bad.json") && !err.contains("panicked"), "{err}");
    let obj = tmp.path().join("face.obj");
    std::fs::write(&obj, "v 0 0 0\nv 1 0 0\nf 1 2 7\n").unwrap();
    let e = lastmeter::sim::scene::Mesh::parse_obj(&obj, &std::fs::read_to_string(&obj).unwrap(), true).unwrap_err().to_string();
    assert!(e.contains("face.obj line 3") && e.contains("out of range"), "{e}");
}

#[test]
fn renders_are_deterministic_and_views_follow_the_camera_order() {
    let scene = Scene::load(default_scene_path()).unwrap();
    let g = scene.goal;
    let a = render::render(&scene, &g);
    let b = render::render(&scene, &g);
    for (x, y) in a.views.iter().zip(&b.views) {
        assert_eq!(x.image, y.image);
        assert_eq!(x.ids, y.ids);
        assert_eq!((x.image.width() as usize, x.image.height() as usize), (VIEW_WIDTH, VIEW_HEIGHT));
    }
    // The views are photographs' textures, not flat colour: many distinct colours.
    let distinct: std::collections::HashSet<[u8; 3]> = a.views[0].image.pixels().map(|p| p.0).collect();
    assert!(distinct.len() > 1000, "{} colours", distinct.len());
    // At the goal the chair is ahead: front view only, roughly centred.
    let m = a.target_mask();
    assert_eq!(mask_views(&m), [true, false, false, false]);
    let bx = m.tight_box().unwrap();
    let cx = f64::from(bx.x1 + bx.x2) / 2.0;
    assert!((cx - VIEW_WIDTH as f64 / 2.0).abs() < 20.0, "{bx:?}");
    // Turned left by 90°, the chair is on the right (view 1); turned around, behind (view 2); right -> left (view 3).
    for (yaw, view) in [(90.0f64, 1), (180.0, 2), (-90.0, 3)] {
        let m = render::render(&scene, &Pose { yaw: yaw.to_radians(), ..g }).target_mask();
        let v = mask_views(&m);
        assert!(v[view] && v.iter().filter(|&&t| t).count() == 1, "yaw {yaw}: {v:?}");
    }
    // Nearer, the chair is larger; the mask-only render agrees with the full one.
    let near = Pose { x: g.x + 0.3, ..g };
    let mn = render::render(&scene, &near).target_mask();
    assert!(mn.count() > m.count() && mn.count() > a.target_mask().count());
    assert_eq!(render::target_mask(&scene, &near), mn);
    assert_eq!(mn.width(), PANORAMA_WIDTH);
}

#[test]
fn user_obj_meshes_render() {
    let tmp = common::tempdir();
    // A y-up tetrahedron with texture coordinates and a quad written as one face.
    std::fs::write(
        tmp.path().join("thing.obj"),
        "# test\no thing\nv -0.3 0 -0.3\nv 0.3 0 -0.3\nv 0.3 0 0.3\nv -0.3 0 0.3\nv 0 0.8 0\nvt 0 0\nvt 1 0\nvt 0.5 1\n\
         f 1/1 2/2 3/3 4/1\nf 1/1 2/2 5/3\nf 2/1 3/2 5/3\nf 3/1 4/2 5/3\nf -2/1 -5/2 -1/3\n",
    )
    .unwrap();
    std::fs::write(tmp.path().join("scene.json"), r#"{"target": {"mesh": "thing.obj", "position": [0, 0], "color": [200, 30, 30]}}"#).unwrap();
    let scene = Scene::load(tmp.path().join("scene.json")).unwrap();
    let m = render::render(&scene, &scene.goal).target_mask();
    assert!(m.count() > 1000, "{}", m.count());
    assert_eq!(mask_views(&m), [true, false, false, false]);
}

/// Parses `actions.csv` as `numpy.loadtxt(path, delimiter=' ')` does for the reference: a 2-D
/// array of integers (one line would give a 1-D array, which the reference cannot index per step).
fn loadtxt(path: &Path) -> Vec<[usize; 3]> {
    let text = std::fs::read_to_string(path).unwrap();
    let rows: Vec<[usize; 3]> = text
        .lines()
        .map(|l| {
            let f: Vec<usize> = l.split(' ').map(|x| x.parse().unwrap_or_else(|_| panic!("{}: {l:?}", path.display()))).collect();
            assert_eq!(f.len(), 3, "{}: {l:?}", path.display());
            [f[0], f[1], f[2]]
        })
        .collect();
    assert!(rows.len() >= 2, "{}: a one-line actions.csv loads as a 1-D array", path.display());
    rows
}

fn digit_dirs(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.bytes().all(|b| b.is_ascii_digit()))
        .collect();
    v.sort();
    v
}

fn image_size(p: &Path) -> (u32, u32) {
    let img = image::open(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    (img.width(), img.height())
}

#[test]
fn collect_writes_the_reference_layout() {
    let tmp = common::tempdir();
    let data = tmp.path().join("data");
    let (ok, out, err) = lastmeter(&["sim", "collect", "--out", s(&data), "--subset", "4"]);
    assert!(ok, "{err}");
    let summary: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(summary["trajectories_total"], 4);
    assert_eq!(summary["outside_tolerance"], 0);
    let record: Value = serde_json::from_str(&std::fs::read_to_string(data.join("sim_collection.json")).unwrap()).unwrap();

    // SingleStepDataset / extract_embeddings.py: the prompt stripped, four goal views,
    // sorted all-digit trajectories, sorted all-digit steps with views 0..3, actions.csv per trajectory.
    assert_eq!(std::fs::read_to_string(data.join("target_object.txt")).unwrap().trim(), "chair");
    for i in 0..4 {
        assert_eq!(image_size(&data.join("Goal_Images").join(format!("{i}.jpg"))), (480, 640));
    }
    let trajectories = digit_dirs(&data);
    assert_eq!(trajectories, ["000", "001", "002", "003"]);
    let scene = Scene::load(default_scene_path()).unwrap();
    let all = expert::training_starts();
    let mut samples = 0;
    for (k, t) in trajectories.iter().enumerate() {
        let dir = data.join(t);
        let steps = digit_dirs(&dir);
        let actions = loadtxt(&dir.join("actions.csv"));
        assert_eq!(steps.len(), actions.len(), "{t}");
        assert_eq!(steps, (0..steps.len()).map(|i| format!("{i:02}")).collect::<Vec<_>>());
        for st in &steps {
            for i in 0..4 {
                assert_eq!(image_size(&dir.join(st).join(format!("{i}.jpg"))), (480, 640), "{t}/{st}/{i}");
            }
        }
        // The collection stops at the first stop, which is recorded.
        assert_eq!(actions.last(), Some(&[1, 1, 1]));
        assert!(actions[..actions.len() - 1].iter().all(|a| a != &[1, 1, 1]), "{t}: {actions:?}");
        // Labels are the expert's at the recorded poses, which follow from the start by the actions.
        let rec = &record["trajectories"][k];
        let start = all[rec["start_index"].as_u64().unwrap() as usize];
        assert_eq!(rec["start"]["radius"].as_f64(), Some(start.radius));
        let mut pose = start.pose(&scene.goal);
        for (s_i, a) in actions.iter().enumerate() {
            let p = &rec["poses"][s_i];
            assert!((p["x"].as_f64().unwrap() - pose.x).abs() < 1e-9, "{t}/{s_i}");
            let e = expert_action(&pose, &scene.goal);
            assert_eq!(&e.classes(), a, "{t}/{s_i}");
            pose = pose.step(e);
        }
        let n = actions.len();
        samples += n * (n - 1) / 2 + n;
    }
    // The subset is spread over the list (first start, then further in), not its first four.
    assert_eq!(record["trajectories"][1]["start_index"], 178);
    assert!(samples > 8);

    // extract (ground-truth masks) reads it, and the sample list is SingleStepDataset's count.
    let emb_dir = extract_given(&data, tmp.path());
    let ds = EmbDir::open(&emb_dir).unwrap();
    assert_eq!(emb::samples(std::slice::from_ref(&ds)).len(), samples);
    // The goal's box is the ground-truth mask's tight box.
    let gm = render::render(&scene, &scene.goal).target_mask().tight_box().unwrap();
    assert_eq!(ds.goal_box, gm.to_f32());
    // And a non-empty output directory is refused.
    let (ok, _, err) = lastmeter(&["sim", "collect", "--out", s(&data), "--subset", "1"]);
    assert!(!ok && err.contains("not empty"), "{err}");
}

/// `lastmeter extract DATA --masks given` with the e2e test models into `dir/emb`.
fn extract_given(data: &Path, dir: &Path) -> PathBuf {
    let weights = common::fixture_root("e2e").join("weights");
    let emb_dir = dir.join("emb");
    let (ok, _, err) = lastmeter(&["extract", s(data), "--weights", s(&weights), "--out", s(&emb_dir), "--masks", "given"]);
    assert!(ok, "extract: {err}");
    emb_dir
}

#[test]
fn expert_rollouts_succeed_and_report() {
    let tmp = common::tempdir();
    let out = tmp.path().join("r");
    let (ok, table, err) = lastmeter(&[
        "sim", "rollout", "--policy", "expert", "--out", s(&out), "--starts", "1:80:135;1:0:0;1:-50:-90", "--tau-com", "40",
    ]);
    assert!(ok, "{err}");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(out.join("rollouts.json")).unwrap()).unwrap();
    assert_eq!(v["episodes"], 3);
    assert_eq!(v["edge_alignment"], 3, "{table}");
    assert_eq!(v["stopped"], 3);
    for e in v["per_start"].as_array().unwrap() {
        assert!(e["translation_error_m"].as_f64().unwrap() <= 0.15, "{e}");
        // The last two actions are the two stops that ended the episode.
        let a = e["actions"].as_array().unwrap();
        assert_eq!(a[a.len() - 1], serde_json::json!([1, 1, 1]));
        assert_eq!(a[a.len() - 2], serde_json::json!([1, 1, 1]));
    }
    assert!(table.contains("total: translation 3/3"), "{table}");
    assert_eq!(image_size(&out.join("paths.png")), (6 * 120 + 40, 6 * 120 + 40));
    // A policy rollout without weights is refused with a clear message.
    let (ok, _, err) = lastmeter(&["sim", "rollout", "--out", s(&out), "--tau-com", "40"]);
    assert!(!ok && err.contains("--weights"), "{err}");
}

/// The recipe of the README on a tiny configuration: collect -> extract -> train -> rollout with
/// ground-truth perception, the trained checkpoint as WEIGHTS/decoder/.
#[test]
fn closed_loop_collect_extract_train_rollout() {
    let tmp = common::tempdir();
    let data = tmp.path().join("data");
    let (ok, _, err) = lastmeter(&["sim", "collect", "--out", s(&data), "--subset", "3"]);
    assert!(ok, "collect: {err}");
    let weights = common::fixture_root("e2e").join("weights");
    let emb_dir = extract_given(&data, tmp.path());
    let run = tmp.path().join("run");
    let (ok, _, err) = lastmeter(&[
        "train", s(&emb_dir), "--val", s(&emb_dir), "--out", s(&run), "--epochs", "5", "--lr", "1e-3", "--batch-size", "8", "--val-every", "5",
        "--init", s(&weights.join("decoder")),
    ]);
    assert!(ok, "train: {err}");
    let w = tmp.path().join("weights");
    for m in ["dinov2", "owlv2", "sam2"] {
        common::copy_dir(&weights.join(m), &w.join(m));
    }
    common::copy_dir(&run.join("weights").join("5"), &w.join("decoder"));
    let out = tmp.path().join("rollout");
    let (ok, table, err) = lastmeter(&[
        "sim", "rollout", "--weights", s(&w), "--perception", "ground-truth", "--out", s(&out), "--starts", "1:0:0;1:50:-45",
        "--max-steps", "4", "--dataset", s(&data),
    ]);
    assert!(ok, "rollout: {err}");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(out.join("rollouts.json")).unwrap()).unwrap();
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["perception"], "ground-truth");
    let tau = v["tau_com_px"].as_f64().unwrap();
    let rec: Value = serde_json::from_str(&std::fs::read_to_string(data.join("sim_collection.json")).unwrap()).unwrap();
    assert_eq!(rec["tau_com_px"].as_f64(), Some(tau));
    for e in v["per_start"].as_array().unwrap() {
        let steps = e["steps"].as_u64().unwrap() as usize;
        assert!((1..=4).contains(&steps), "{e}");
        assert_eq!(e["path"].as_array().unwrap().len(), steps + 1);
    }
    assert!(table.contains("total:"), "{table}");
    assert!(out.join("paths.png").is_file());
}

/// `sim experiment` on a tiny configuration: every stage runs once, a second run skips them all,
/// a changed setting is refused naming it, and the report holds each row.
#[test]
fn experiment_runs_resumes_and_refuses_changed_settings() {
    let tmp = common::tempdir();
    let out = tmp.path().join("exp");
    let weights = common::fixture_root("e2e").join("weights");
    let args = |epochs: &str| {
        vec![
            "sim".to_string(),
            "experiment".into(),
            "--weights".into(),
            s(&weights).into(),
            "--out".into(),
            s(&out).into(),
            "--subset".into(),
            "4".into(),
            "--val-every-nth".into(),
            "2".into(),
            "--epochs".into(),
            epochs.into(),
            "--val-every".into(),
            "1".into(),
            "--eval-starts".into(),
            "1:0:0".into(),
            "--max-steps".into(),
            "3".into(),
            "--dagger".into(),
            "1".into(),
            "--dagger-epochs".into(),
            "1".into(),
            "--dagger-starts".into(),
            "1".into(),
            "--perturb".into(),
            "light=0.5".into(),
            "--probe-deg".into(),
            "7".into(),
        ]
    };
    let run = |a: Vec<String>| lastmeter(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let (ok, stdout, err) = run(args("2"));
    assert!(ok, "experiment: {err}");
    let summary: Value = serde_json::from_str(stdout.trim()).unwrap();
    let rows: Vec<&str> = summary["rows"].as_array().unwrap().iter().map(|r| r["row"].as_str().unwrap()).collect();
    // Each learned row with the auxiliary stop and without it (`--aux-stop both`, the default).
    let expected = ["expert", "bc", "bc+light=0.5", "bc-no-aux", "bc-no-aux+light=0.5", "dagger-1", "dagger-1+light=0.5", "dagger-1-no-aux", "dagger-1-no-aux+light=0.5"];
    assert_eq!(rows, expected, "{stdout}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for part in ["## Results", "| expert | expert | default |", "## Training", "## Failures", "## Heading at the goal", "| expert | `++...........--` |", "| dagger-1 | `", "## Stages", "## Settings"] {
        assert!(report.contains(part), "report.md lacks {part:?}:\n{report}");
    }
    for f in ["train/curves.png", "rollouts/bc/paths.png", "report.json", "dagger/1/emb/goal.safetensors", "probes/bc/rollouts.json"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    // The held-out trajectories are not trained on.
    let (train, val) = (digit_dirs(&out.join("split/train")), digit_dirs(&out.join("split/val")));
    assert_eq!((train.len(), val.len()), (2, 2));
    assert!(train.iter().all(|t| !val.contains(t)));
    // One state per DAgger trajectory, labelled by the expert (lastmeter's loader reads a
    // one-line actions.csv; the reference's numpy.loadtxt would make it 1-D).
    let states = digit_dirs(&out.join("dagger/1/data"));
    assert!(!states.is_empty());
    for t in states {
        let text = std::fs::read_to_string(out.join("dagger/1/data").join(&t).join("actions.csv")).unwrap();
        assert_eq!(text.lines().count(), 1, "{t}: {text:?}");
    }
    let before = std::fs::read(out.join("manifest.json")).unwrap();

    let (ok, _, err) = run(args("2"));
    assert!(ok, "second run: {err}");
    assert!(err.contains("stage train: done earlier"), "{err}");
    assert!(!err.contains("stage train\n"), "{err}");
    let after: Value = serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    let before: Value = serde_json::from_slice(&before).unwrap();
    assert_eq!(after["stages"], before["stages"], "a skipped run changes no stage record");

    let (ok, _, err) = run(args("3"));
    assert!(!ok, "changed epochs must be refused");
    assert!(err.contains("stage `train`") && err.contains("epochs: was 2, now 3"), "{err}");
}

#[test]
fn rollout_options_are_checked() {
    let tmp = common::tempdir();
    let out = tmp.path().join("r");
    for (bad, words) in [("fog=1", "unknown perturbation"), ("light=nan", "not a finite number"), ("mask-drop=2", "out of range")] {
        let (ok, _, err) = lastmeter(&["sim", "rollout", "--policy", "expert", "--out", s(&out), "--tau-com", "40", "--perturb", bad]);
        assert!(!ok && err.contains(words), "--perturb {bad}: {err}");
    }
    let (ok, _, err) = lastmeter(&["sim", "rollout", "--policy", "expert", "--out", s(&out), "--tau-com", "nan"]);
    assert!(!ok && err.contains("--tau-com"), "{err}");
    let (ok, _, err) = lastmeter(&["sim", "rollout", "--policy", "expert", "--out", s(&out), "--tau-com", "40", "--starts", "5:0:0"]);
    assert!(!ok && err.contains("outside the room"), "{err}");
    let (ok, _, err) = lastmeter(&["sim", "render", "--out", s(&out), "--pose", "nan,0,0"]);
    assert!(!ok && err.contains("finite"), "{err}");
    // An earlier rollout is kept unless --force replaces it.
    let run = |extra: &[&str]| {
        let mut a = vec!["sim", "rollout", "--policy", "expert", "--out", s(&out), "--tau-com", "40", "--starts", "1:0:0", "--max-steps", "2"];
        a.extend_from_slice(extra);
        lastmeter(&a)
    };
    assert!(run(&[]).0);
    let before = std::fs::read(out.join("rollouts.json")).unwrap();
    let (ok, _, err) = run(&[]);
    assert!(!ok && err.contains("--force"), "{err}");
    assert_eq!(std::fs::read(out.join("rollouts.json")).unwrap(), before);
    assert!(run(&["--force"]).0);
}
