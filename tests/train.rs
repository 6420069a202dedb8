//! Training (docs/DESIGN.md (Training)) against the PyTorch reference loop
//! (`tools/fixtures/train.py`, fixtures in `tests/fixtures/train/`): the torch
//! `.pt` reader, the sample list, ReduceLROnPlateau, the loop's losses, weights
//! and accuracy counts, bit-identical resume, and `extract` -> `train` ->
//! `validate` -> `step` on the small end-to-end models and real photographs.

use crate::common;

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use lastmeter::checkpoint::TensorFile;
use lastmeter::train::emb::{self, EmbDir, GoalRef};
use lastmeter::train::scheduler::ReduceLrOnPlateau;
use lastmeter::train::trainer::{self, TrainEnd, TrainOptions};
use lastmeter::train::data::Prepared;
use lastmeter::train::{model, tokens, torch_pt};
use serde_json::Value;

fn root() -> PathBuf {
    common::fixture_root("train")
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// A float written by the fixture script as a `repr()` string (parsed exactly).
fn f64_of(v: &Value) -> f64 {
    v.as_str().unwrap_or_else(|| panic!("expected a repr string, found {v}")).parse().unwrap()
}

fn cpu() -> Device {
    lastmeter::device::parse("cpu").unwrap()
}

#[test]
fn pt_reader_reads_torch_save_files() {
    let dir = root().join("pt");
    let mut exp = TensorFile::open(dir.join("expected.safetensors")).unwrap();
    let names = exp.remaining();
    assert!(names.len() >= 10, "{names:?}");
    for name in names {
        let e = exp.take(&name, &[]).unwrap();
        let (shape, data) = torch_pt::read_f32(&dir.join(format!("{name}.pt"))).unwrap_or_else(|err| panic!("{name}: {err}"));
        assert_eq!(shape, e.shape, "{name}: shape");
        assert_eq!(data, e.to_f32().unwrap(), "{name}: values");
    }
    // A state dict is not a tensor; a truncated file is refused; both name the file.
    let err = torch_pt::read_f32(&dir.join("state_dict.pt")).unwrap_err().to_string();
    assert!(err.contains("state_dict.pt") && err.contains("dict"), "{err}");
    let tmp = common::tempdir();
    let bytes = std::fs::read(dir.join("large.pt")).unwrap();
    let cut = tmp.path().join("cut.pt");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = torch_pt::read_f32(&cut).unwrap_err().to_string();
    assert!(err.contains("cut.pt"), "{err}");
}

fn sample_rows(sets: &[EmbDir]) -> Vec<[i64; 4]> {
    emb::samples(sets)
        .iter()
        .map(|s| {
            let g = match s.goal {
                GoalRef::Step(g) => g as i64,
                GoalRef::Real => -1,
            };
            [s.dataset as i64, s.trajectory as i64, s.step as i64, g]
        })
        .collect()
}

fn expected_rows(v: &Value) -> Vec<[i64; 4]> {
    v.as_array().unwrap().iter().map(|r| {
        let r: Vec<i64> = r.as_array().unwrap().iter().map(|x| x.as_i64().unwrap()).collect();
        [r[0], r[1], r[2], r[3]]
    }).collect()
}

#[test]
fn sample_list_matches_single_step_dataset() {
    let exp = json(&root().join("loop").join("expected.json"));
    let a = EmbDir::open(root().join("emb_a")).unwrap();
    let b = EmbDir::open(root().join("emb_b")).unwrap();
    let lengths: Vec<usize> = a.trajectories.iter().chain(&b.trajectories).map(|t| t.steps()).collect();
    assert_eq!(lengths, [3, 5, 2, 4, 2], "trajectories of different lengths");
    assert_eq!(sample_rows(&[a, b]), expected_rows(&exp["train_samples"]));
    let v = EmbDir::open(root().join("emb_val")).unwrap();
    assert_eq!(sample_rows(&[v]), expected_rows(&exp["val_samples"]));
}

#[test]
fn scheduler_matches_torch() {
    let exp = json(&root().join("scheduler.json"));
    let metrics: Vec<f64> = exp["metrics"].as_array().unwrap().iter().map(f64_of).collect();
    let lrs: Vec<f64> = exp["lrs"].as_array().unwrap().iter().map(f64_of).collect();
    let mut s = ReduceLrOnPlateau::reference();
    let mut lr = f64_of(&exp["initial_lr"]);
    let got: Vec<f64> = metrics.iter().map(|&m| { lr = s.step(m, lr); lr }).collect();
    assert_eq!(got, lrs, "lr sequence");
    // The script reaches the floor: halvings 1e-4 -> 1e-7 and then no change.
    assert_eq!(*lrs.last().unwrap(), 1e-7);
    assert!(exp["distinct_lrs"].as_array().unwrap().len() >= 10);
}

/// The score matrices `train` computes once per sample on flex (each trajectory's as its
/// tokens are made, those tokens then dropped) are the bits the per-batch product of the
/// tokens gives, in the sample list's order, and a scored batch carries the batch's boxes and
/// labels.
#[test]
fn cached_score_matrices_are_the_per_batch_products() {
    let exp = json(&root().join("loop").join("expected.json"));
    let open = || -> Vec<EmbDir> { ["emb_a", "emb_b"].iter().map(|d| EmbDir::open(root().join(d)).unwrap()).collect() };
    let samples = emb::samples(&open());
    let pool = exp["config"]["pool_size"].as_u64().unwrap() as usize;
    let prep = Prepared::new(open(), pool, &cpu(), |_| {}).unwrap();
    let (scored, cached) = Prepared::scored(open(), pool, &cpu(), |_| {}).unwrap();
    assert_eq!(cached.len(), samples.len() * prep.t * prep.t);
    // Batches in another order than the samples', as a shuffled epoch takes them.
    let idx: Vec<u32> = (0..samples.len() as u32).rev().collect();
    for chunk in idx.chunks(5) {
        let b = prep.batch(&samples, chunk);
        let want = tokens::scores(&b.current, &b.goal, b.n, prep.t, prep.c);
        let (boxes, got, labels) = scored.scored_batch(&samples, &cached, chunk);
        assert!(got.iter().map(|x| x.to_bits()).eq(want.iter().map(|x| x.to_bits())), "samples {chunk:?}");
        assert_eq!((boxes, labels), (b.boxes, b.labels));
    }
}

fn loop_options(out: &Path, exp: &Value) -> TrainOptions {
    let cfg = &exp["config"];
    let mut o = TrainOptions::new(vec![root().join("emb_a"), root().join("emb_b")], root().join("emb_val"), out.to_path_buf());
    o.epochs = exp["epochs"].as_u64().unwrap() as u32;
    o.batch_size = exp["batch_size"].as_u64().unwrap() as usize;
    o.lr = exp["lr"].as_f64().unwrap(); // 1e-4: written by json as 0.0001, which parses exactly
    o.seed = exp["init_seed"].as_u64().unwrap();
    o.shuffle = false;
    o.val_every = exp["val_every"].as_u64().unwrap() as u32;
    o.pool_size = cfg["pool_size"].as_u64().unwrap() as usize;
    o.box_hidden = cfg["box_hidden"].as_u64().unwrap() as usize;
    o.hidden = cfg["hidden"].as_u64().unwrap() as usize;
    o.progress = false;
    o
}

#[test]
fn training_loop_matches_pytorch() {
    let exp = json(&root().join("loop").join("expected.json"));
    let tmp = common::tempdir();
    let run = tmp.path().join("run");
    let out = trainer::train(&loop_options(&run, &exp), &cpu()).unwrap();
    assert_eq!(out.end, TrainEnd::Finished);

    let mut expected = TensorFile::open(root().join("loop").join("expected.safetensors")).unwrap();
    let losses = expected.take("step_losses", &[]).unwrap().to_f32().unwrap();
    assert!(losses.len() >= 50, "{} steps", losses.len());
    assert_eq!(out.step_losses.len(), losses.len());
    let worst = out.step_losses.iter().zip(&losses).map(|(g, e)| ((g - e) / e).abs()).fold(0.0f32, f32::max);
    eprintln!("per-step loss: worst relative difference {worst:.3e} over {} steps", losses.len());
    assert!(worst <= 1e-5, "per-step loss differs by {worst:e} (relative)");

    let e = exp["epochs"].as_u64().unwrap();
    let mut got = TensorFile::open(run.join("weights").join(e.to_string()).join("model.safetensors")).unwrap();
    let mut worst_w = 0.0f32;
    for key in expected.remaining() {
        let w = expected.take(&key, &[]).unwrap();
        let g = got.take(&key, &w.shape).unwrap();
        let d = g.to_f32().unwrap().iter().zip(w.to_f32().unwrap()).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        worst_w = worst_w.max(d);
    }
    got.finish().unwrap();
    eprintln!("weights after {} steps: worst absolute difference {worst_w:.3e}", losses.len());
    assert!(worst_w <= 1e-4, "weights differ by {worst_w:e}");

    let rows = trainer::read_metrics(&run.join("metrics.csv")).unwrap();
    let erows = exp["epoch_rows"].as_array().unwrap();
    assert_eq!(rows.len(), erows.len());
    for (r, x) in rows.iter().zip(erows) {
        // Accuracy counts identical (and so the percentages, computed from them the same way in f64).
        let pct = |c: &str, t: &str| (x[c].as_u64().unwrap() as f64 / x[t].as_u64().unwrap() as f64) * 100.0;
        assert_eq!(r.train_accuracy, pct("correct", "total"), "epoch {}: train accuracy", r.epoch);
        assert_eq!(r.train_accuracy, f64_of(&x["train_accuracy"]), "epoch {}: train accuracy", r.epoch);
        assert_eq!(r.val_accuracy, x.get("val_accuracy").map(f64_of), "epoch {}: val accuracy", r.epoch);
        if r.val_accuracy.is_some() {
            assert_eq!(r.val_accuracy, Some(pct("val_correct", "val_total")));
        }
        assert_eq!(r.lr, f64_of(&x["lr"]), "epoch {}: lr", r.epoch);
        let l = f64_of(&x["train_loss"]);
        assert!(((r.train_loss - l) / l).abs() <= 1e-5, "epoch {}: loss {} vs {l}", r.epoch, r.train_loss);
    }
    // The inference decoder (what `step` and `validate` run) agrees with the loop's validation.
    let report = lastmeter::eval::validate(&run.join("weights").join(e.to_string()), &root().join("emb_val"), 16, &cpu()).unwrap();
    assert_eq!(Some(report.counts.accuracy()), rows.last().unwrap().val_accuracy);
    assert!(run.join("curves.png").is_file());
}

#[test]
fn train_forward_matches_score_decoder() {
    // The training module's forward and the inference decoder on one checkpoint and one input.
    let device = cpu();
    let ckpt = common::fixture_root("e2e").join("weights").join("decoder");
    let params = model::Params::from_checkpoint(&ckpt, &device).unwrap();
    let dec = lastmeter::models::decoder::ScoreDecoder::from_checkpoint(&ckpt, &device).unwrap();
    let c = params.config.embed_dim;
    let f = lastmeter::checkpoint::random_file(
        &[("e".into(), vec![3, c, 16, 16]), ("g".into(), vec![3, c, 16, 16])],
        5,
        1.0,
    );
    let mut f = f;
    let (e, g) = (f.take_f32("e", &[3, c, 16, 16]).unwrap(), f.take_f32("g", &[3, c, 16, 16]).unwrap());
    let boxes = [600.0f32, 200.0, 800.0, 460.0, 0.0, 0.0, 0.0, 0.0, 10.0, 20.0, 30.0, 40.0];
    let goal_boxes = [580.0f32, 210.0, 790.0, 450.0, 100.0, 50.0, 300.0, 200.0, 0.0, 0.0, 0.0, 0.0];
    let t = |v: &[f32], s: [usize; 4]| lastmeter::checkpoint::to_device(v.to_vec(), s, &device);
    let b = |v: &[f32]| lastmeter::checkpoint::to_device(v.to_vec(), [3, 4], &device);
    let want = dec.forward(b(&boxes), t(&e, [3, c, 16, 16]), b(&goal_boxes), t(&g, [3, c, 16, 16])).unwrap();
    let want = lastmeter::checkpoint::to_host(want.logits).unwrap().to_f32().unwrap();
    let p = params.config.pool_size;
    let scores = model::scores(model::tokens(t(&e, [3, c, 16, 16]), p), model::tokens(t(&g, [3, c, 16, 16]), p));
    let mut b8 = Vec::new();
    for i in 0..3 {
        b8.extend_from_slice(&boxes[i * 4..i * 4 + 4]);
        b8.extend_from_slice(&goal_boxes[i * 4..i * 4 + 4]);
    }
    let got = model::logits(&params.tensors, lastmeter::checkpoint::to_device(b8, [3, 8], &device), scores);
    let got = lastmeter::checkpoint::to_host(got).unwrap().to_f32().unwrap();
    assert_eq!(got.len(), want.len());
    let d = common::rel_err(&got, &want);
    assert!(d <= 1e-5, "train forward vs ScoreDecoder: {d:e}");
    // And the state dict round-trips: saved, it loads as the same decoder.
    let tmp = common::tempdir();
    params.save_checkpoint(tmp.path()).unwrap();
    let again = model::Params::from_checkpoint(tmp.path(), &device).unwrap();
    for (a, b) in params.tensors.iter().zip(&again.tensors) {
        let (a, b) = (lastmeter::checkpoint::to_host(a.clone()).unwrap(), lastmeter::checkpoint::to_host(b.clone()).unwrap());
        assert_eq!(a.to_f32(), b.to_f32());
    }
}

fn file_bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn resume_is_bit_identical() {
    let exp = json(&root().join("loop").join("expected.json"));
    let tmp = common::tempdir();
    let options = |dir: &str| {
        let mut o = loop_options(&tmp.path().join(dir), &exp);
        o.shuffle = true;
        o.seed = 3;
        o.epochs = 5;
        o.val_every = 2;
        o
    };
    let full = trainer::train(&options("full"), &cpu()).unwrap();
    assert_eq!(full.end, TrainEnd::Finished);
    // 10 batches per epoch: stop inside epoch 1, then at the end of epoch 3 (batch 30), then finish.
    let mut o = options("parts");
    o.interrupt_after = Some(7);
    assert_eq!(trainer::train(&o, &cpu()).unwrap().end, TrainEnd::Interrupted { epoch: 1, batch: 7 });
    o.resume = true;
    o.interrupt_after = Some(23);
    assert_eq!(trainer::train(&o, &cpu()).unwrap().end, TrainEnd::Interrupted { epoch: 4, batch: 0 });
    o.interrupt_after = None;
    let last = trainer::train(&o, &cpu()).unwrap();
    assert_eq!(last.end, TrainEnd::Finished);
    let csv = |d: &str| std::fs::read_to_string(tmp.path().join(d).join("metrics.csv")).unwrap();
    assert_eq!(csv("full"), csv("parts"), "metrics.csv");
    for f in ["metrics.csv", "state.safetensors", "weights/2/model.safetensors", "weights/4/model.safetensors", "weights/5/model.safetensors"] {
        assert!(file_bytes(&tmp.path().join("full").join(f)) == file_bytes(&tmp.path().join("parts").join(f)), "{f} differs");
    }
    // The shuffle changes the order: the shuffled run's losses differ from the unshuffled loop's.
    let losses = TensorFile::open(root().join("loop").join("expected.safetensors")).unwrap().take_f32("step_losses", &[60]).unwrap();
    assert_ne!(full.step_losses[..10], losses[..10]);
    // Resuming a finished run needs more epochs; a run directory is not overwritten without --resume.
    let mut again = options("parts");
    again.resume = true;
    let err = trainer::train(&again, &cpu()).unwrap_err().to_string();
    assert!(err.contains("--epochs"), "{err}");
    let err = trainer::train(&options("parts"), &cpu()).unwrap_err().to_string();
    assert!(err.contains("--resume"), "{err}");
    // Changed settings are refused on resume.
    let mut changed = options("parts");
    changed.resume = true;
    changed.epochs = 6;
    changed.batch_size = 5;
    let err = trainer::train(&changed, &cpu()).unwrap_err().to_string();
    assert!(err.contains("--batch-size"), "{err}");
}

#[test]
fn emb_errors_name_the_file_and_step() {
    let tmp = common::tempdir();
    let copy = |name: &str| {
        let dst = tmp.path().join(name);
        for entry in walk(&root().join("emb_b")) {
            let rel = entry.strip_prefix(root().join("emb_b")).unwrap();
            let to = dst.join(rel);
            std::fs::create_dir_all(to.parent().unwrap()).unwrap();
            std::fs::copy(&entry, &to).unwrap();
        }
        dst
    };
    let d = copy("extra_line");
    std::fs::write(d.join("001").join("actions.csv"), "1 1 1\n0 1 2\n2 2 2\n").unwrap();
    let err = EmbDir::open(&d).unwrap_err().to_string();
    assert!(err.contains("trajectory 001") && err.contains("3 action lines") && err.contains("2 steps"), "{err}");
    let d = copy("bad_value");
    std::fs::write(d.join("000").join("actions.csv"), "1 1 1\n0 3 2\n2 2 2\n1 1 1\n").unwrap();
    let err = EmbDir::open(&d).unwrap_err().to_string();
    assert!(err.contains("line 2") && err.contains("outside {0, 1, 2}"), "{err}");
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
    }
    out
}

fn lastmeter(args: &[&str]) -> (bool, String, String) {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter")).args(args).output().unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned());
    assert!(!err.contains("panicked") && !err.contains("internal error"), "panic: {err}");
    (o.status.success(), out, err)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The commands of docs/TRAINING.md on the bundled tiny dataset: extract, train, validate, then `step` on the result.
#[test]
fn extract_train_validate_step_end_to_end() {
    let data = common::fixture_root("train_e2e").join("dataset");
    let weights = common::fixture_root("e2e").join("weights");
    let tmp = common::tempdir();
    let emb_dir = tmp.path().join("emb");
    let (ok, out, err) = lastmeter(&["extract", s(&data), "--weights", s(&weights), "--out", s(&emb_dir)]);
    assert!(ok, "extract: {err}");
    let summary: Value = serde_json::from_str(out.trim()).unwrap();
    let ds = EmbDir::open(&emb_dir).unwrap();
    assert_eq!(summary["steps_extracted"].as_u64().unwrap() as usize, ds.steps());
    assert!(ds.trajectories.len() >= 3);
    assert!(emb_dir.join("000").join("00.jpg").is_file() && emb_dir.join("goal.jpg").is_file());
    // Extraction ran `Policy::step`: the step whose views are the goal's has the goal's box and embedding.
    let last = ds.trajectories[0].steps() - 1;
    assert_eq!(ds.trajectories[0].boxes[last], ds.goal_box);
    assert_eq!(ds.trajectories[0].embeddings.row(last), ds.goal_embedding);
    // A second run finds everything done.
    let (ok, out, err) = lastmeter(&["extract", s(&data), "--weights", s(&weights), "--out", s(&emb_dir)]);
    assert!(ok, "{err}");
    let again: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(again["trajectories_extracted"], 0);
    assert_eq!(again["trajectories_already_done"].as_u64().unwrap() as usize, ds.trajectories.len());

    let run = tmp.path().join("run");
    let (ok, out, err) = lastmeter(&[
        "train", s(&emb_dir), "--val", s(&emb_dir), "--out", s(&run), "--epochs", "30", "--lr", "1e-3", "--batch-size", "4",
        "--init", s(&weights.join("decoder")),
    ]);
    assert!(ok, "train: {err}");
    let summary: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(summary["finished"], true);
    let rows = trainer::read_metrics(&run.join("metrics.csv")).unwrap();
    assert_eq!(rows.len(), 30);
    let (first, last) = (rows[0].train_loss, rows[29].train_loss);
    eprintln!("tiny dataset: loss {first:.4} -> {last:.4}, train accuracy {} -> {}", rows[0].train_accuracy, rows[29].train_accuracy);
    assert!(last < 0.5 * first, "the training loss did not fall: {first} -> {last}");
    assert!(rows[9].val_accuracy.is_some() && rows[8].val_accuracy.is_none());

    let ckpt = run.join("weights").join("30");
    let (ok, out, err) = lastmeter(&["validate", "--decoder", s(&ckpt), s(&emb_dir)]);
    assert!(ok, "validate: {err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    let (correct, samples) = (v["correct"].as_u64().unwrap(), v["samples"].as_u64().unwrap());
    assert_eq!(Some((correct as f64 / samples as f64) * 100.0), rows[29].val_accuracy);
    assert!((v["accuracy"].as_f64().unwrap() - rows[29].val_accuracy.unwrap()).abs() < 1e-9);
    assert_eq!(v["samples"].as_u64().unwrap() as usize, emb::samples(std::slice::from_ref(&ds)).len());
    assert_eq!(v["per_head"].as_array().unwrap().len(), 3);
    let conf = v["confusion"].as_array().unwrap();
    assert_eq!(conf.len(), 3);
    let total: u64 = conf[0].as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_u64().unwrap())).sum();
    assert_eq!(total, v["samples"].as_u64().unwrap());
    assert!(err.contains("head theta"), "table on stderr: {err}");

    // `lastmeter step` runs on the trained checkpoint as WEIGHTS/decoder/.
    let w = tmp.path().join("weights");
    for m in ["dinov2", "owlv2", "sam2"] {
        common::copy_dir(&weights.join(m), &w.join(m));
    }
    common::copy_dir(&ckpt, &w.join("decoder"));
    let views = common::fixture_root("e2e").join("views");
    let (ok, out, err) = lastmeter(&[
        "step", "--weights", s(&w), "--goal", s(&views.join("goal")), "--current", s(&views.join("moved")), "--prompt", "chair",
    ]);
    assert!(ok, "step: {err}");
    let step: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(step["classes"].as_array().unwrap().len(), 3);
}

#[test]
fn extract_errors_name_trajectory_and_step() {
    let data = common::fixture_root("train_e2e").join("dataset");
    let weights = common::fixture_root("e2e").join("weights");
    let tmp = common::tempdir();
    let copy = |name: &str| {
        let dst = tmp.path().join(name);
        for f in walk(&data) {
            let to = dst.join(f.strip_prefix(&data).unwrap());
            std::fs::create_dir_all(to.parent().unwrap()).unwrap();
            std::fs::copy(&f, &to).unwrap();
        }
        dst
    };
    let out = tmp.path().join("out");
    // Missing view.
    let d = copy("missing");
    let step = d.join("001").join("01");
    let view = std::fs::read_dir(&step).unwrap().map(|e| e.unwrap().path()).find(|p| p.file_stem().unwrap() == "2").unwrap();
    std::fs::remove_file(view).unwrap();
    let (ok, _, err) = lastmeter(&["extract", s(&d), "--weights", s(&weights), "--out", s(&out)]);
    assert!(!ok && err.contains("trajectory 001, step 01") && err.contains("view 2 is missing"), "{err}");
    assert!(!out.exists(), "nothing is written before the dataset is checked");
    // Label count.
    let d = copy("labels");
    std::fs::write(d.join("000").join("actions.csv"), "1 1 1\n").unwrap();
    let (ok, _, err) = lastmeter(&["extract", s(&d), "--weights", s(&weights), "--out", s(&out)]);
    assert!(!ok && err.contains("trajectory 000") && err.contains("1 lines"), "{err}");
    // Corrupt view: found when the step is extracted.
    let d = copy("corrupt");
    let step = d.join("002").join("00");
    let view = std::fs::read_dir(&step).unwrap().map(|e| e.unwrap().path()).find(|p| p.file_stem().unwrap() == "1").unwrap();
    std::fs::write(&view, b"not an image").unwrap();
    let (ok, _, err) = lastmeter(&["extract", s(&d), "--weights", s(&weights), "--out", s(&out)]);
    assert!(!ok && err.contains("trajectory 002, step 00"), "{err}");
    // The trajectories before it are complete and are skipped on the next run.
    let done = EmbDir::open(&out).map(|_| ()).is_err();
    assert!(done, "an unfinished EMB must not load as complete");
    assert!(out.join("000").join("actions.csv").is_file() && !out.join("002").join("actions.csv").exists());
}

/// A real Ctrl-C: SIGINT to a running `lastmeter train` writes a resumable state and exits 130.
#[cfg(unix)]
#[test]
fn sigint_writes_a_resumable_state() {
    let exp = json(&root().join("loop").join("expected.json"));
    let cfg = &exp["config"];
    let tmp = common::tempdir();
    let run = tmp.path().join("run");
    let arg = |k: &str| cfg[k].as_u64().unwrap().to_string();
    let common_args = |epochs: &str| -> Vec<String> {
        let mut v: Vec<String> = vec!["train".into(), s(&root().join("emb_a")).into(), s(&root().join("emb_b")).into()];
        for (k, val) in [
            ("--val", s(&root().join("emb_val")).to_string()),
            ("--out", s(&run).to_string()),
            ("--epochs", epochs.to_string()),
            ("--batch-size", "4".into()),
            ("--pool-size", arg("pool_size")),
            ("--box-hidden", arg("box_hidden")),
            ("--hidden", arg("hidden")),
            ("--val-every", "1000".into()),
        ] {
            v.push(k.into());
            v.push(val);
        }
        v
    };
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter"))
        .args(common_args("1000000"))
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the first epoch's row, then interrupt.
    let csv = run.join("metrics.csv");
    let t = std::time::Instant::now();
    while !csv.exists() {
        assert!(t.elapsed().as_secs() < 120, "no epoch finished in 120 s");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // SAFETY: a plain kill(2) of our own child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("interrupted") && err.contains("--resume"), "{err}");
    assert!(run.join("state.safetensors").is_file());
    // "interrupted in epoch E after batch ..." or "interrupted after epoch E": finish that epoch.
    let words: Vec<&str> = err.split_whitespace().collect();
    let at = words.iter().position(|w| *w == "epoch").unwrap();
    let e: u32 = words[at + 1].trim_end_matches(':').parse().unwrap();
    let epochs = if err.contains("interrupted after epoch") { e + 1 } else { e };
    let mut args = common_args(&epochs.to_string());
    args.push("--resume".into());
    let (ok, out, err) = lastmeter(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "resume: {err}");
    let v: Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["finished"], true);
    assert_eq!(trainer::read_metrics(&csv).unwrap().len(), epochs as usize);
}

/// The same loop on wgpu (WGSL), with the wgpu bars (10x the CPU's) on losses and weights
/// (on lavapipe, 2026-12-18: per-step loss within 1.2e-6; ~90 s).
#[cfg(feature = "wgpu")]
#[test]
fn training_loop_on_wgpu_matches_pytorch() {
    let exp = json(&root().join("loop").join("expected.json"));
    let tmp = common::tempdir();
    let run = tmp.path().join("run");
    let Some(device) = common::wgpu_device() else { return };
    let out = trainer::train(&loop_options(&run, &exp), &device).unwrap();
    let mut expected = TensorFile::open(root().join("loop").join("expected.safetensors")).unwrap();
    let losses = expected.take("step_losses", &[]).unwrap().to_f32().unwrap();
    let worst = out.step_losses.iter().zip(&losses).map(|(g, e)| ((g - e) / e).abs()).fold(0.0f32, f32::max);
    eprintln!("wgpu per-step loss: worst relative difference {worst:.3e}");
    assert!(worst <= 1e-4, "wgpu per-step loss differs by {worst:e}");
    let e = exp["epochs"].as_u64().unwrap();
    let mut got = TensorFile::open(run.join("weights").join(e.to_string()).join("model.safetensors")).unwrap();
    for key in expected.remaining() {
        let w = expected.take(&key, &[]).unwrap();
        let g = got.take(&key, &w.shape).unwrap();
        let d = g.to_f32().unwrap().iter().zip(w.to_f32().unwrap()).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(d <= 1e-3, "wgpu {key}: {d:e}");
    }
}
