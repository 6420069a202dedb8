//! `lastmeter sim experiment --scene S --weights W --out DIR`: the paper's experiment in the
//! simulator, in one command.
//!
//! Stages, in order, each recorded in `DIR/manifest.json`:
//! 1. `collect`: the expert from the training starts (the paper's 715) -> `DIR/data/`;
//! 2. `extract`: boxes and object embeddings of every step -> `DIR/emb/` (ground-truth masks by
//!    default, `--perception models` for OWLv2 + SAM2);
//! 3. `split`: every `--val-every-nth` trajectory (by start) held out -> `DIR/split/{train,val}/`
//!    (links into `DIR/emb/`);
//! 4. `train`: the paper's recipe (ScoreMlp5 at the released size, Adam lr 1e-4, batch 32,
//!    ReduceLROnPlateau, validation every 10 epochs on the held-out trajectories) -> `DIR/train/`;
//!    the checkpoint with the best validation accuracy is the policy;
//! 5. `rollout:*`: the 49 evaluation starts, the expert and the learned policy, with collisions,
//!    under each `--perturb`, and on each `--eval-scene` -> `DIR/rollouts/NAME/`;
//! 6. `--dagger K` rounds: the learned policy driven from the training starts, every state it
//!    visits labelled by the expert (each a one-step trajectory, so only its real-goal sample is
//!    made: a pseudo-goal from the learner's own path would not match the expert's label) ->
//!    `DIR/dagger/R/`, the decoder trained further on everything so far, rolled out again.
//!
//! 7. `probe:*`: each trained decoder's first action at the goal position turned -20°..20° (where
//!    its heading decision lies against the expert's) -> `DIR/probes/NAME/`.
//!
//! Then `DIR/report.md` (the table, each stage's wall time, the machine, the settings, the
//! failures and what they show, the heading probes), `DIR/report.json` (everything), the curves and path PNGs.
//!
//! A stage that finished with the same settings and inputs is skipped; one interrupted resumes
//! (collection and extraction per trajectory, training from its state file). A stage recorded
//! with other settings or inputs (a changed scene or weights file, other epochs, ...) is an
//! error naming each difference: results are never mixed. New stages (more DAgger rounds,
//! another perturbation or scene) are added to an existing directory.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Args;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

use super::collect;
use super::expert::{self, Start};
use super::metrics::EpisodeResult;
use super::perturb::Perturbation;
use super::rollout::{self, Course, Driver, Perception, Pilot};
use super::scene::{self, Scene};
use crate::error::{Error, Result};
use crate::pipeline::PolicyConfig;
use crate::train::extract::{self, ExtractOptions, Undetected};
use crate::train::trainer::{self, TrainOptions};
use crate::output::write_atomic;

/// A heading probe's start heading (degrees) and the decoder's first action there (classes).
type FirstAction = (i32, [usize; 3]);

/// Starts with their index among the 715 training starts.
type IndexedStarts = Vec<(usize, Start)>;

/// `lastmeter sim experiment`.
#[derive(Args, Debug, Clone)]
pub struct ExperimentArgs {
    /// The scene demonstrations are collected and the policy is trained in.
    #[arg(long, default_value_os_t = scene::default_scene_path())]
    pub scene: PathBuf,
    /// Weights directory: dinov2/ (the features), owlv2/, sam2/, decoder/ (its embed_dim must match dinov2's width).
    #[arg(long)]
    pub weights: PathBuf,
    /// Experiment directory (created; an existing one is resumed).
    #[arg(long)]
    pub out: PathBuf,
    /// Where the target masks come from, in extraction and rollouts.
    #[arg(long, value_enum, default_value = "ground-truth")]
    pub perception: rollout::PerceptionKind,
    /// Only N of the 715 training starts, spread evenly (default: all).
    #[arg(long, value_parser = crate::checked::count)]
    pub subset: Option<usize>,
    /// Hold out every N-th trajectory (by start) for validation.
    #[arg(long, default_value_t = 10, value_parser = crate::checked::count)]
    pub val_every_nth: usize,
    /// Training epochs.
    #[arg(long, default_value_t = 150, value_parser = crate::checked::count_u32)]
    pub epochs: u32,
    /// Batch size, learning rate, seed, validation interval, decoder size.
    #[command(flatten)]
    pub recipe: crate::train::cli::Recipe,
    /// DAgger rounds after behavioural cloning.
    #[arg(long, default_value_t = 0)]
    pub dagger: usize,
    /// Epochs of each DAgger round's training (from the previous round's decoder; default: --epochs / 3).
    #[arg(long, value_parser = crate::checked::count_u32)]
    pub dagger_epochs: Option<u32>,
    /// Training starts a DAgger round drives from, spread evenly over the training split (default: all).
    #[arg(long, value_parser = crate::checked::count)]
    pub dagger_starts: Option<usize>,
    /// More scenes to roll the trained policies out in (generalisation rows).
    #[arg(long)]
    pub eval_scene: Vec<PathBuf>,
    /// Perturbations of the rollouts, one row each: mask-drop=P,box-jitter=PX,light=F.
    #[arg(long)]
    pub perturb: Vec<String>,
    /// Rollout starts: `eval` (the paper's 49), or `R:A:H;R:A:H;...` (metres, degrees, degrees).
    #[arg(long, default_value = "eval", allow_hyphen_values = true)]
    pub eval_starts: String,
    /// Step limit of an episode (the 100 s limit).
    #[arg(long, default_value_t = rollout::DEFAULT_MAX_STEPS, value_parser = crate::checked::count)]
    pub max_steps: usize,
    /// Do not end episodes on collisions.
    #[arg(long)]
    pub no_collisions: bool,
    /// The learned policy's rows with the auxiliary stop (`on`: the reference's step), without
    /// it (`off`: rows `NAME-no-aux`, the decoder alone decides when to stop), or both.
    #[arg(long, value_enum, default_value = "both")]
    pub aux_stop: AuxStopRows,
    /// The heading probe of each trained decoder: its first action at the goal position turned
    /// -D°..D° by 1° (0: no probe).
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(0..=90))]
    pub probe_deg: u32,
    /// Compute device.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// CPU threads (default: all cores; at most 4 per core).
    #[arg(long, value_parser = crate::checked::threads)]
    pub threads: Option<usize>,
}

/// The manifest's record of one stage.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StageRecord {
    /// Everything the stage's output depends on.
    key: Value,
    /// Finished.
    done: bool,
    /// Wall time over all the invocations that worked on it.
    seconds: f64,
    /// What it reported.
    result: Value,
}

/// `DIR/manifest.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Manifest {
    version: u32,
    stages: BTreeMap<String, StageRecord>,
    /// Stage names in the order they first ran.
    order: Vec<String>,
}

const MANIFEST: &str = "manifest.json";

use crate::output::{changed, tree_identity};

/// A scene's identity: its file and every asset it names, by content.
pub fn scene_identity(scene: &Scene) -> Result<Value> {
    let mut files = BTreeMap::new();
    for (name, bytes) in scene.files()? {
        files.insert(name, json!(format!("{:x}", Sha256::digest(&bytes))));
    }
    Ok(json!({"scene": scene.path.display().to_string(), "sha256": files}))
}

/// One row of the report's table.
#[derive(Debug, Clone, Serialize)]
struct Row {
    name: String,
    driver: String,
    scene: String,
    perturb: String,
    totals: Value,
    dir: String,
}

/// The experiment in progress.
struct Experiment {
    args: ExperimentArgs,
    out: PathBuf,
    device: burn::tensor::Device,
    manifest: Manifest,
    progress: bool,
    scene: Scene,
    scene_id: Value,
    weights_id: Value,
    rows: Vec<Row>,
    /// tau_CoM of the other scenes, once computed.
    taus: BTreeMap<PathBuf, f64>,
    /// Each probed decoder's first actions at the goal position ([`Experiment::heading_probe`]).
    probes: Vec<(String, Vec<FirstAction>)>,
}


impl Experiment {
    fn save(&self) -> Result<()> {
        write_atomic(&self.out.join(MANIFEST), serde_json::to_string_pretty(&self.manifest).expect("json").as_bytes())
    }

    /// Runs stage `name` unless it is done with the same `key`; returns its result.
    fn stage(&mut self, name: &str, key: Value, run: impl FnOnce(&mut Self) -> Result<Value>) -> Result<Value> {
        let mut seconds = 0.0;
        if let Some(rec) = self.manifest.stages.get(name) {
            if let Some(e) = changed(&format!("stage `{name}`"), &self.out.join(MANIFEST), &rec.key, &key) {
                return Err(e);
            }
            if rec.done {
                eprintln!("sim experiment: stage {name}: done earlier ({:.0} s), skipped", rec.seconds);
                return Ok(rec.result.clone());
            }
            seconds = rec.seconds;
            eprintln!("sim experiment: stage {name}: resuming");
        } else {
            self.manifest.order.push(name.to_string());
            eprintln!("sim experiment: stage {name}");
        }
        self.manifest.stages.insert(name.to_string(), StageRecord { key: key.clone(), done: false, seconds, result: Value::Null });
        self.save()?;
        let t = Instant::now();
        let outcome = run(self);
        let rec = self.manifest.stages.get_mut(name).expect("recorded above");
        rec.seconds += t.elapsed().as_secs_f64();
        let result = outcome?;
        rec.done = true;
        rec.result = result.clone();
        self.save()?;
        eprintln!("sim experiment: stage {name}: done in {:.0} s", self.manifest.stages[name].seconds);
        Ok(result)
    }

    fn perception(&self) -> Perception {
        match self.args.perception {
            rollout::PerceptionKind::Models => Perception::Models,
            rollout::PerceptionKind::GroundTruth => Perception::GroundTruth,
        }
    }

    fn collisions(&self) -> bool {
        !self.args.no_collisions
    }

    /// The training starts (index among the 715, start) and which of them are held out.
    fn starts(&self) -> Result<(IndexedStarts, Vec<bool>)> {
        let starts = collect::selected_starts(self.args.subset)?;
        let n = self.args.val_every_nth;
        let held_out = (0..starts.len()).map(|k| n > 0 && k % n == n - 1).collect();
        Ok((starts, held_out))
    }

    fn collect(&mut self) -> Result<Value> {
        let key = json!({"scene": self.scene_id, "subset": self.args.subset, "expert_max_steps": collect::MAX_EXPERT_STEPS});
        self.stage("collect", key, |x| {
            let (starts, _) = x.starts()?;
            let mut r = collect::collect_starts(&x.scene, &x.out.join("data"), &starts, x.progress)?;
            r.as_object_mut().expect("object").remove("trajectories");
            Ok(r)
        })
    }

    fn extract_into(&self, dataset: &Path, out: &Path) -> Result<Value> {
        let opts = ExtractOptions {
            dataset: dataset.to_path_buf(),
            weights: self.args.weights.clone(),
            out: out.to_path_buf(),
            undetected: Undetected::Keep,
            policy: PolicyConfig::default(),
            progress: self.progress,
            given_masks: self.perception() == Perception::GroundTruth,
        };
        Ok(extract::extract(&opts, &self.device)?.to_json(out))
    }

    fn extract(&mut self, collected: &Value) -> Result<Value> {
        let key = json!({"data": collected["steps_total"], "scene": self.scene_id, "subset": self.args.subset, "weights": self.weights_id, "perception": self.perception().name()});
        self.stage("extract", key, |x| x.extract_into(&x.out.join("data"), &x.out.join("emb")))
    }

    /// `DIR/split/{train,val}`: links to the trajectories of `DIR/emb`.
    fn split(&mut self) -> Result<Value> {
        let key = json!({"val_every_nth": self.args.val_every_nth, "subset": self.args.subset});
        self.stage("split", key, |x| {
            let (_, held_out) = x.starts()?;
            let emb = x.out.join("emb");
            let split = x.out.join("split");
            if split.exists() {
                std::fs::remove_dir_all(&split).map_err(|e| Error::io(&split, e))?;
            }
            let (mut n_train, mut n_val) = (0, 0);
            for (part, want) in [("train", false), ("val", true)] {
                let dir = split.join(part);
                std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
                for f in [crate::train::emb::GOAL_FILE, crate::train::emb::PROMPT_FILE] {
                    link(&emb.join(f), &dir.join(f))?;
                }
                for (k, &h) in held_out.iter().enumerate() {
                    if h == want {
                        let name = format!("{k:03}");
                        link(&emb.join(&name), &dir.join(&name))?;
                        if want { n_val += 1 } else { n_train += 1 }
                    }
                }
            }
            if n_train == 0 || n_val == 0 {
                return Err(Error::Input(format!(
                    "--val-every-nth {}: {n_train} training and {n_val} validation trajectories; both need at least one",
                    x.args.val_every_nth
                )));
            }
            Ok(json!({"train_trajectories": n_train, "val_trajectories": n_val}))
        })
    }

    /// Trains into `run` on `datasets`; returns the chosen checkpoint and the curves' summary.
    fn train_into(&self, run: &Path, datasets: Vec<PathBuf>, epochs: u32, init: Option<PathBuf>) -> Result<Value> {
        let a = &self.args;
        let mut o = TrainOptions::new(datasets, self.out.join("split").join("val"), run.to_path_buf());
        o.epochs = epochs;
        a.recipe.apply(&mut o);
        o.init = init;
        o.progress = self.progress;
        let metrics_path = run.join("metrics.csv");
        let done_before = trainer::read_metrics(&metrics_path).ok().and_then(|m| m.last().map(|r| r.epoch)).unwrap_or(0);
        if done_before < epochs {
            o.resume = run.join("state.safetensors").exists();
            if o.resume {
                o.init = None;
            }
            let outcome = trainer::train(&o, &self.device)?;
            if outcome.end != trainer::TrainEnd::Finished {
                return Err(Error::Input(format!("training in {} was interrupted; run the same command again to resume", run.display())));
            }
        }
        let metrics = trainer::read_metrics(&metrics_path)?;
        // The checkpoint with the best validation accuracy; of equals, the latest (lowest training loss).
        let best = metrics
            .iter()
            .filter_map(|r| r.val_accuracy.map(|v| (r.epoch, v, r.train_accuracy)))
            .fold(None::<(u32, f64, f64)>, |b, r| match b {
                Some(b) if b.1 > r.1 => Some(b),
                _ => Some(r),
            })
            .ok_or_else(|| Error::Input(format!("{}: no validation epoch", metrics_path.display())))?;
        let last = metrics.last().expect("a row");
        Ok(json!({
            "run": run.display().to_string(),
            "epochs": epochs,
            "chosen_epoch": best.0,
            "chosen_val_accuracy": best.1,
            "chosen_train_accuracy": best.2,
            "checkpoint": run.join("weights").join(best.0.to_string()).display().to_string(),
            "final_train_accuracy": last.train_accuracy,
            "final_train_loss": last.train_loss,
            "final_lr": last.lr,
            "curves": run.join("curves.png").display().to_string(),
        }))
    }

    /// A weights directory for the policy: `W`'s perception models and the decoder `checkpoint`.
    fn policy_dir(&self, name: &str, checkpoint: &Path) -> Result<PathBuf> {
        let dir = self.out.join("policies").join(name);
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        for m in ["dinov2", "owlv2", "sam2"] {
            link(&self.args.weights.join(m), &dir.join(m))?;
        }
        link(checkpoint, &dir.join("decoder"))?;
        Ok(dir)
    }

    /// tau_CoM of `scene`: the collection's record for the training scene; for another scene
    /// computed from the expert's 715 trajectories once (a few hundred renders), then kept.
    fn tau(&mut self, scene: &Scene) -> Result<f64> {
        if scene.path == self.scene.path {
            return rollout::tau_from_dataset(&self.out.join("data"));
        }
        if let Some(t) = self.taus.get(&scene.path) {
            return Ok(*t);
        }
        let t = rollout::tau_com_from_training(scene)?;
        self.taus.insert(scene.path.clone(), t);
        Ok(t)
    }

    /// Rolls `driver` out from the 49 evaluation starts in `scene_path` under `perturb`: one row.
    fn rollout_row(&mut self, name: &str, driver: Driver, decoder_id: Value, scene_path: &Path, perturb: Perturbation) -> Result<()> {
        let scene = Scene::load(scene_path)?;
        let mut key = json!({
            "scene": scene_identity(&scene)?,
            "decoder": decoder_id,
            "perception": self.perception().name(),
            "perturb": perturb.label(),
            "seed": self.args.recipe.seed,
            "max_steps": self.args.max_steps,
            "collisions": self.collisions(),
            "starts": self.args.eval_starts,
        });
        if let Driver::Policy { config, .. } = &driver {
            // Recorded only when off, so that rows made before the choice existed still match.
            if !config.aux_stop.enabled {
                key["aux_stop"] = false.into();
            }
        }
        let dir = self.out.join("rollouts").join(name);
        let is_expert = matches!(driver, Driver::Expert);
        let totals = self.stage(&format!("rollout:{name}"), key, |x| {
            let tau = x.tau(&scene)?;
            let opts = rollout::RolloutOptions {
                scene: scene_path.to_path_buf(),
                out: dir.clone(),
                driver,
                starts: rollout::parse_starts(&x.args.eval_starts)?,
                max_steps: x.args.max_steps,
                tau_com: Some(tau),
                dataset: None,
                perturb,
                seed: x.args.recipe.seed,
                collisions: x.collisions(),
                progress: x.progress,
                // An interrupted stage's partial output is replaced.
                force: true,
            };
            let (totals, table) = rollout::rollout(&opts, &x.device)?;
            eprint!("{table}");
            Ok(totals)
        })?;
        self.rows.push(Row {
            name: name.to_string(),
            driver: if is_expert { "expert".into() } else { "learned".into() },
            scene: scene_path.display().to_string(),
            perturb: perturb.label(),
            totals,
            dir: dir.display().to_string(),
        });
        Ok(())
    }

    /// The learned policy's rows for a decoder: the training scene, then (when `all`) each
    /// perturbation and each other scene.
    fn learned_rows(&mut self, label: &str, checkpoint: &Path, all: bool) -> Result<()> {
        let weights = self.policy_dir(label, checkpoint)?;
        let id = tree_identity(checkpoint)?;
        for &aux in self.args.aux_stop.variants() {
            let mut config = PolicyConfig::default();
            config.aux_stop.enabled = aux;
            let driver = Driver::Policy { weights: weights.clone(), perception: self.perception(), config };
            let label = if aux { label.to_string() } else { format!("{label}-no-aux") };
            let main = self.scene.path.clone();
            self.rollout_row(&label, driver.clone(), id.clone(), &main, Perturbation::default())?;
            if all {
                for p in self.args.perturb.clone() {
                    let p = Perturbation::parse(&p)?;
                    self.rollout_row(&format!("{label}+{}", p.label()), driver.clone(), id.clone(), &main, p)?;
                }
                for s in self.args.eval_scene.clone() {
                    self.rollout_row(&format!("{label}@{}", scene_name(&s)), driver.clone(), id.clone(), &s, Perturbation::default())?;
                }
            }
        }
        Ok(())
    }

    /// The decoder's first action (no auxiliary stop) with the robot at the goal position,
    /// turned each heading of -D°..D° by 1° (`--probe-deg`), in the training scene: where its heading decision
    /// lies, against the expert's (a turn beyond its 0.1 rad tolerance, ±5.7°). `DIR/probes/NAME/`.
    fn heading_probe(&mut self, label: &str, checkpoint: &Path) -> Result<()> {
        let d = self.args.probe_deg as i32;
        if d == 0 {
            return Ok(());
        }
        let weights = self.policy_dir(label, checkpoint)?;
        let mut config = PolicyConfig::default();
        config.aux_stop.enabled = false;
        let driver = Driver::Policy { weights, perception: self.perception(), config };
        let starts = (-d..=d).map(|h| format!("0:0:{h}")).collect::<Vec<_>>().join(";");
        let key = json!({"decoder": tree_identity(checkpoint)?, "scene": self.scene_id, "perception": self.perception().name(), "starts": starts});
        let dir = self.out.join("probes").join(label);
        let scene = self.scene.clone();
        let result = self.stage(&format!("probe:{label}"), key, |x| {
            let opts = rollout::RolloutOptions {
                scene: scene.path.clone(),
                out: dir.clone(),
                driver,
                starts: rollout::parse_starts(&starts)?,
                max_steps: 1,
                tau_com: Some(x.tau(&scene)?),
                dataset: None,
                perturb: Perturbation::default(),
                seed: x.args.recipe.seed,
                collisions: false,
                progress: x.progress,
                force: true,
            };
            rollout::rollout(&opts, &x.device)?;
            let first: Vec<Value> = read_episodes(&dir)?.iter().map(|e| json!([e.start.heading_deg.round() as i32, e.actions.first().copied().unwrap_or([1, 1, 1])])).collect();
            Ok(json!({"first_actions": first}))
        })?;
        let first: Vec<FirstAction> = serde_json::from_value(result["first_actions"].clone()).map_err(|e| Error::Input(format!("{}: probe:{label}: {e}", self.out.join("manifest.json").display())))?;
        self.probes.push((label.to_string(), first));
        Ok(())
    }

    /// DAgger's collection: the learned policy from the training split's starts; every state
    /// it visits, with the expert's action, as a one-step trajectory of `DIR/dagger/R/data`.
    fn dagger_collect(&mut self, round: usize, checkpoint: &Path) -> Result<Value> {
        let (starts, held_out) = self.starts()?;
        let train: Vec<(usize, Start)> = starts.iter().zip(&held_out).filter(|(_, h)| !**h).map(|(s, _)| *s).collect();
        let chosen: Vec<(usize, Start)> = match self.args.dagger_starts {
            Some(0) => return Err(Error::Input("--dagger-starts 0: expected at least 1".into())),
            Some(n) => expert::subset(&train, n).into_iter().map(|(_, s)| s).collect(),
            None => train,
        };
        let key = json!({
            "decoder": tree_identity(checkpoint)?,
            "starts": chosen.iter().map(|(i, _)| *i).collect::<Vec<_>>(),
            "perception": self.perception().name(),
            "max_steps": self.args.max_steps,
            "collisions": self.collisions(),
        });
        let weights = self.policy_dir(&format!("dagger-{round}-driver"), checkpoint)?;
        self.stage(&format!("dagger-{round}:collect"), key, |x| {
            let data = x.out.join("dagger").join(round.to_string()).join("data");
            // Not resumable inside: the states are numbered as they come, so a partial
            // collection is redone from the start (it is deterministic).
            if data.exists() {
                std::fs::remove_dir_all(&data).map_err(|e| Error::io(&data, e))?;
            }
            std::fs::create_dir_all(&data).map_err(|e| Error::io(&data, e))?;
            let src = x.out.join("data");
            link(&src.join("Goal_Images"), &data.join("Goal_Images"))?;
            link(&src.join("target_object.txt"), &data.join("target_object.txt"))?;
            let driver = Driver::Policy { weights: weights.clone(), perception: x.perception(), config: PolicyConfig::default() };
            let tau = rollout::tau_from_dataset(&src)?;
            let course = Course::new(&x.scene, tau, x.args.max_steps, Perturbation::default(), x.args.recipe.seed, x.collisions())?;
            let mut pilot = Pilot::load(&driver, &x.scene, &x.device)?;
            let pb = crate::progress::items(chosen.len(), x.progress, &format!("dagger {round}: collect"));
            let mut states = 0usize;
            let mut episodes: Vec<EpisodeResult> = Vec::new();
            for (k, (_, start)) in chosen.iter().enumerate() {
                let ep = course.episode(&mut pilot, k, start, &mut |v| {
                    let dir = data.join(format!("{states:06}"));
                    collect::write_views(&dir.join("00"), v.render)?;
                    let [a, b, c] = v.expert.classes();
                    write_atomic(&dir.join("actions.csv"), format!("{a} {b} {c}\n").as_bytes())?;
                    states += 1;
                    Ok(())
                })?;
                pb.inc(1);
                pb.set_message(format!("{states} states"));
                episodes.push(ep);
            }
            pb.finish_and_clear();
            let mut r = super::metrics::totals(&episodes, tau);
            r["states"] = json!(states);
            r["starts"] = json!(chosen.len());
            Ok(r)
        })
    }

    fn run(&mut self) -> Result<Value> {
        let started = Instant::now();
        let collected = self.collect()?;
        self.extract(&collected)?;
        self.split()?;
        let a = self.args.clone();
        let split = self.out.join("split");
        let train_key = json!({
            "extract": self.manifest.stages["extract"].key,
            "split": self.manifest.stages["split"].key,
            "epochs": a.epochs, "batch_size": a.recipe.batch_size, "lr": a.recipe.lr, "seed": a.recipe.seed, "val_every": a.recipe.val_every,
            "pool_size": a.recipe.pool_size, "box_hidden": a.recipe.box_hidden, "hidden": a.recipe.hidden,
        });
        let bc = self.stage("train", train_key.clone(), |x| x.train_into(&x.out.join("train"), vec![split.join("train")], a.epochs, None))?;

        let main = self.scene.path.clone();
        self.rollout_row("expert", Driver::Expert, Value::Null, &main, Perturbation::default())?;
        for s in a.eval_scene.clone() {
            self.rollout_row(&format!("expert@{}", scene_name(&s)), Driver::Expert, Value::Null, &s, Perturbation::default())?;
        }
        let mut checkpoint = PathBuf::from(bc["checkpoint"].as_str().expect("checkpoint"));
        self.learned_rows("bc", &checkpoint, true)?;
        self.heading_probe("bc", &checkpoint)?;

        let mut trainings = vec![json!({"name": "bc", "result": bc})];
        let mut datasets = vec![split.join("train")];
        let dagger_epochs = a.dagger_epochs.unwrap_or((a.epochs / 3).max(a.recipe.val_every));
        let mut prev_key = train_key;
        for round in 1..=a.dagger {
            let visited = self.dagger_collect(round, &checkpoint)?;
            let base = self.out.join("dagger").join(round.to_string());
            let key = json!({"collect": self.manifest.stages[&format!("dagger-{round}:collect")].key, "weights": self.weights_id, "perception": self.perception().name()});
            let (data, emb) = (base.join("data"), base.join("emb"));
            self.stage(&format!("dagger-{round}:extract"), key, |x| x.extract_into(&data, &emb))?;
            datasets.push(emb);
            let key = json!({"previous": prev_key, "datasets": datasets.len(), "epochs": dagger_epochs, "visited_states": visited["states"]});
            let sets = datasets.clone();
            let init = checkpoint.clone();
            let r = self.stage(&format!("dagger-{round}:train"), key.clone(), |x| x.train_into(&base.join("train"), sets, dagger_epochs, Some(init)))?;
            prev_key = key;
            checkpoint = PathBuf::from(r["checkpoint"].as_str().expect("checkpoint"));
            trainings.push(json!({"name": format!("dagger-{round}"), "result": r, "visited": visited}));
            self.learned_rows(&format!("dagger-{round}"), &checkpoint, round == a.dagger)?;
            self.heading_probe(&format!("dagger-{round}"), &checkpoint)?;
        }
        let report = self.report(&trainings, started.elapsed().as_secs_f64())?;
        Ok(report)
    }

    /// Writes `report.md` and `report.json`; returns the JSON.
    fn report(&self, trainings: &[Value], seconds: f64) -> Result<Value> {
        let machine = machine();
        let stages: Vec<Value> = self
            .manifest
            .order
            .iter()
            .map(|n| json!({"stage": n, "seconds": self.manifest.stages[n].seconds, "done": self.manifest.stages[n].done}))
            .collect();
        let settings = serde_json::to_value(SettingsView::of(&self.args)).expect("json");
        let mut md = String::from("# lastmeter simulator experiment\n\n");
        md.push_str(&format!(
            "Scene `{}`, weights `{}`, perception {}, {} of the 715 training starts ({} held out for validation), \
             rollouts from {}, at most {} steps, collisions {}.\n\n",
            self.scene.path.display(),
            self.args.weights.display(),
            self.perception().name(),
            self.manifest.stages["collect"].result["trajectories_total"],
            self.manifest.stages["split"].result["val_trajectories"],
            if self.args.eval_starts == "eval" { "the paper's 49 evaluation starts (radius 1 m)".to_string() } else { format!("the starts `{}`", self.args.eval_starts) },
            self.args.max_steps,
            if self.collisions() { "end an episode as a failure" } else { "not checked" },
        ));
        md.push_str("## Results\n\n| row | driver | scene | perturbation | translation | edge alignment | object alignment | collisions | stopped | mean steps | mean final error |\n|---|---|---|---|---|---|---|---|---|---|---|\n");
        for r in &self.rows {
            let t = &r.totals;
            let n = t["episodes"].as_u64().unwrap_or(0);
            let pct = |k: &str| format!("{}/{n} ({:.1} %)", t[k], t[&format!("{k}_rate")].as_f64().unwrap_or(0.0) * 100.0);
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {}/{n} | {:.1} | {:.3} m, {:.1}° |\n",
                r.name,
                r.driver,
                scene_name(Path::new(&r.scene)),
                r.perturb,
                pct("translation_success"),
                pct("edge_alignment"),
                pct("object_alignment"),
                t["collisions"],
                t["stopped"],
                t["mean_steps"].as_f64().unwrap_or(0.0),
                t["mean_translation_error_m"].as_f64().unwrap_or(0.0),
                t["mean_yaw_error_deg"].as_f64().unwrap_or(0.0),
            ));
        }
        md.push_str("\n`bc` is behavioural cloning at the paper's recipe; `dagger-R` the same decoder after R rounds of DAgger; \
                     `-no-aux` the same decoder without the auxiliary stop (the decoder alone decides when to stop); \
                     `+P` a rollout under perturbation P; `@S` in another scene. Paths: `rollouts/ROW/paths.png`, per start: `rollouts/ROW/table.txt`.\n");
        md.push_str("\n## Training\n\n| decoder | epochs | chosen epoch | validation accuracy | training accuracy (chosen / final) | final lr | DAgger states |\n|---|---|---|---|---|---|---|\n");
        for t in trainings {
            let r = &t["result"];
            md.push_str(&format!(
                "| {} | {} | {} | {:.2} % | {:.2} % / {:.2} % | {:.1e} | {} |\n",
                t["name"].as_str().unwrap_or(""),
                r["epochs"],
                r["chosen_epoch"],
                r["chosen_val_accuracy"].as_f64().unwrap_or(0.0),
                r["chosen_train_accuracy"].as_f64().unwrap_or(0.0),
                r["final_train_accuracy"].as_f64().unwrap_or(0.0),
                r["final_lr"].as_f64().unwrap_or(0.0),
                t["visited"]["states"].as_u64().map_or("-".into(), |s| s.to_string()),
            ));
        }
        md.push_str("\nLearning curves: `train/curves.png`, `dagger/R/train/curves.png`.\n\n## Failures\n\n");
        for r in self.rows.iter().filter(|r| r.driver == "learned") {
            md.push_str(&failures(&r.name, &read_episodes(Path::new(&r.dir))?));
        }
        if !self.probes.is_empty() {
            md.push_str(&heading_section(&self.probes));
        }
        md.push_str("\n## Stages\n\n| stage | wall time |\n|---|---|\n");
        for s in &stages {
            md.push_str(&format!("| {} | {:.0} s |\n", s["stage"].as_str().unwrap_or(""), s["seconds"].as_f64().unwrap_or(0.0)));
        }
        md.push_str(&format!(
            "\nThis invocation: {seconds:.0} s. Machine: {}, {} logical CPUs, {} threads used, {:.1} GiB memory.\n\n## Settings\n\n```\n{}\n```\n",
            machine["cpu"].as_str().unwrap_or("?"),
            machine["logical_cpus"],
            rayon::current_num_threads(),
            machine["memory_gib"].as_f64().unwrap_or(0.0),
            serde_json::to_string_pretty(&settings).expect("json")
        ));
        let report = json!({"settings": settings, "machine": machine, "rows": self.rows, "trainings": trainings, "stages": stages, "manifest": self.manifest});
        write_atomic(&self.out.join("report.md"), md.as_bytes())?;
        write_atomic(&self.out.join("report.json"), serde_json::to_string_pretty(&report).expect("json").as_bytes())?;
        Ok(json!({"report": self.out.join("report.md").display().to_string(), "rows": self.rows.iter().map(|r| json!({"row": r.name, "translation": r.totals["translation_success_rate"], "edge": r.totals["edge_alignment_rate"], "object": r.totals["object_alignment_rate"]})).collect::<Vec<_>>()}))
    }
}

/// The episodes of a rollout directory's `rollouts.json`.
fn read_episodes(dir: &Path) -> Result<Vec<EpisodeResult>> {
    let path = dir.join("rollouts.json");
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| Error::Json { path: path.clone(), source: e })?;
    serde_json::from_value(v["per_start"].clone()).map_err(|e| Error::Input(format!("{}: per_start: {e}", path.display())))
}

/// The expert's turn at the goal position turned `heading_deg` (class 0 turns clockwise).
fn expert_turn(heading_deg: i32) -> usize {
    let e = f64::from(heading_deg).to_radians();
    if e > expert::TOLERANCE {
        0
    } else if e < -expert::TOLERANCE {
        2
    } else {
        1
    }
}

/// The report's "Heading at the goal" section: per probed decoder, its first turn at each
/// heading as one character, and where it differs from the expert's.
fn heading_section(probes: &[(String, Vec<FirstAction>)]) -> String {
    let d = probes.first().and_then(|(_, f)| f.last()).map_or(0, |(h, _)| *h);
    let mut md = format!(
        "\n## Heading at the goal\n\nThe decoder's first action (no auxiliary stop) with the robot at the goal position, turned \
         -{d}°..{d}° by 1° (left to right): `+` a turn counter-clockwise, `-` clockwise, `.` none, in capitals \
         (`P`, `M`, `o`) when it also moves. The expert turns beyond its 0.1 rad tolerance (±5.7°), towards 0.\n\n\
         | decoder | -{d}° … +{d}° | turns unlike the expert at | moves at |\n|---|---|---|---|\n"
    );
    let expert: String = (-d..=d).map(|h| ['-', '.', '+'][expert_turn(h)]).collect();
    md.push_str(&format!("| expert | `{expert}` | - | - |\n"));
    for (name, first) in probes {
        let sym: String = first.iter().map(|(_, a)| if a[0] != 1 || a[1] != 1 { ['M', 'o', 'P'][a[2].min(2)] } else { ['-', '.', '+'][a[2].min(2)] }).collect();
        let list = |f: &dyn Fn(&FirstAction) -> bool| {
            let v: Vec<String> = first.iter().filter(|p| f(p)).map(|(h, _)| format!("{h}°")).collect();
            if v.is_empty() { "-".to_string() } else { v.join(", ") }
        };
        let unlike = list(&|(h, a)| a[2] != expert_turn(*h));
        let moves = list(&|(_, a)| a[0] != 1 || a[1] != 1);
        md.push_str(&format!("| {name} | `{sym}` | {unlike} | {moves} |\n"));
    }
    md
}

/// The failures of a row, grouped by cause, with the final yaw errors of the episodes that
/// stopped in place but off the heading.
fn failures(name: &str, eps: &[EpisodeResult]) -> String {
    let mut by: BTreeMap<String, Vec<&EpisodeResult>> = BTreeMap::new();
    for e in eps {
        if let Some((cause, _)) = e.failure() {
            by.entry(cause.to_string()).or_default().push(e);
        }
    }
    if by.is_empty() {
        return format!("- `{name}`: none\n");
    }
    let mut s = format!("- `{name}`:\n");
    for (cause, list) in by {
        let yaw: Vec<String> = list.iter().map(|e| format!("{:.1}°", e.yaw_error_deg)).collect();
        let dist: Vec<String> = list.iter().map(|e| format!("{:.2} m", e.translation_error_m)).collect();
        s.push_str(&format!("  - {cause}: {} episodes; final yaw errors {}; distances {}\n", list.len(), yaw.join(", "), dist.join(", ")));
    }
    s
}

/// The settings as the report shows them.
#[derive(Serialize)]
struct SettingsView {
    scene: String,
    weights: String,
    perception: String,
    subset: Option<usize>,
    val_every_nth: usize,
    epochs: u32,
    batch_size: usize,
    lr: f64,
    seed: u64,
    val_every: u32,
    decoder: [usize; 3],
    dagger: usize,
    dagger_epochs: Option<u32>,
    dagger_starts: Option<usize>,
    eval_scenes: Vec<String>,
    perturb: Vec<String>,
    eval_starts: String,
    max_steps: usize,
    collisions: bool,
    aux_stop: AuxStopRows,
    probe_deg: u32,
    device: String,
    threads: Option<usize>,
    command: Vec<String>,
}

impl SettingsView {
    fn of(a: &ExperimentArgs) -> Self {
        SettingsView {
            scene: a.scene.display().to_string(),
            weights: a.weights.display().to_string(),
            perception: format!("{:?}", a.perception),
            subset: a.subset,
            val_every_nth: a.val_every_nth,
            epochs: a.epochs,
            batch_size: a.recipe.batch_size,
            lr: a.recipe.lr,
            seed: a.recipe.seed,
            val_every: a.recipe.val_every,
            decoder: [a.recipe.pool_size, a.recipe.box_hidden, a.recipe.hidden],
            dagger: a.dagger,
            dagger_epochs: a.dagger_epochs,
            dagger_starts: a.dagger_starts,
            eval_scenes: a.eval_scene.iter().map(|s| s.display().to_string()).collect(),
            perturb: a.perturb.clone(),
            eval_starts: a.eval_starts.clone(),
            max_steps: a.max_steps,
            collisions: !a.no_collisions,
            aux_stop: a.aux_stop,
            probe_deg: a.probe_deg,
            device: a.device.clone(),
            threads: a.threads,
            command: std::env::args().collect(),
        }
    }
}

/// Which auxiliary-stop settings the learned policy's rows are rolled out with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum AuxStopRows {
    /// With it: the reference's step.
    On,
    /// Without it.
    Off,
    /// Both: each learned row twice.
    Both,
}

impl AuxStopRows {
    /// Whether the auxiliary stop is on, per variant.
    fn variants(self) -> &'static [bool] {
        match self {
            AuxStopRows::On => &[true],
            AuxStopRows::Off => &[false],
            AuxStopRows::Both => &[true, false],
        }
    }
}

/// A scene's short name: a bundled one's (`default`, `lab`), its directory's, else the file stem.
fn scene_name(path: &Path) -> String {
    if let Some(n) = path.to_string_lossy().strip_prefix("builtin:") {
        return n.to_string();
    }
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    match (stem.as_str(), path.parent().and_then(Path::file_name)) {
        ("scene", Some(d)) => d.to_string_lossy().into_owned(),
        _ => stem,
    }
}

/// The CPU model, core count and memory of this machine (Linux; `?` elsewhere).
fn machine() -> Value {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_string()))
        .unwrap_or_else(|| "?".into());
    let mem = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("MemTotal:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|k| k.parse::<f64>().ok()))
        .map_or(0.0, |kb| kb / 1024.0 / 1024.0);
    json!({"cpu": cpu, "logical_cpus": std::thread::available_parallelism().map_or(0, |n| n.get()), "memory_gib": mem})
}

/// `link` -> `target` (absolute), replacing an earlier link of the same name.
fn link(target: &Path, link: &Path) -> Result<()> {
    let target = target.canonicalize().map_err(|e| Error::io(target, e))?;
    if link.symlink_metadata().is_ok() {
        std::fs::remove_file(link).map_err(|e| Error::io(link, e))?;
    }
    #[cfg(unix)]
    {
        std::os::unix::fs::symlink(&target, link).map_err(|e| Error::io(link, e))
    }
    #[cfg(not(unix))]
    {
        let _ = target;
        Err(Error::Input(format!("{}: sim experiment needs symbolic links (Unix)", link.display())))
    }
}

/// Runs the experiment; prints where the report is.
pub fn run(args: ExperimentArgs) -> Result<Value> {
    if args.val_every_nth < 2 {
        return Err(Error::Input(format!("--val-every-nth {}: expected at least 2 (1 would hold out every trajectory)", args.val_every_nth)));
    }
    if args.epochs == 0 || args.recipe.val_every == 0 || args.recipe.batch_size == 0 {
        return Err(Error::Input("--epochs, --val-every and --batch-size must be at least 1".into()));
    }
    for p in &args.perturb {
        let p = Perturbation::parse(p)?;
        if p.touches_mask() && matches!(args.perception, rollout::PerceptionKind::Models) {
            return Err(Error::Input(format!("--perturb {}: mask-drop and box-jitter perturb the ground-truth mask; use --perception ground-truth", p.label())));
        }
    }
    let device = crate::device::init(&args.device, args.threads, crate::device::Precision::F32)?;
    let scene = Scene::load(&args.scene)?;
    for s in &args.eval_scene {
        Scene::load(s)?;
    }
    let out = args.out.clone();
    let mut inputs: Vec<(&str, &Path)> = vec![("scene", &scene.path), ("weights directory", &args.weights)];
    inputs.extend(args.eval_scene.iter().map(|s| ("--eval-scene", s.as_path())));
    crate::output::check_apart("--out", &out, &inputs)?;
    crate::pipeline::Models::check_dir(&args.weights)?;
    crate::output::create_dir("--out", &out)?;
    let manifest = match std::fs::read_to_string(out.join(MANIFEST)) {
        Ok(text) => serde_json::from_str(&text).map_err(|e| Error::Json { path: out.join(MANIFEST), source: e })?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if std::fs::read_dir(&out).map_err(|e| Error::io(&out, e))?.next().is_some() {
                return Err(Error::Input(format!("--out {}: not empty and not an experiment (no {MANIFEST}); choose a new directory", out.display())));
            }
            Manifest { version: 1, ..Manifest::default() }
        }
        Err(e) => return Err(Error::io(out.join(MANIFEST), e)),
    };
    let mut weights_id = serde_json::Map::new();
    for m in ["dinov2", "owlv2", "sam2", "decoder"] {
        weights_id.insert(m.into(), tree_identity(&args.weights.join(m))?);
    }
    let scene_id = scene_identity(&scene)?;
    let mut x = Experiment {
        args,
        out,
        device,
        manifest,
        progress: std::io::stderr().is_terminal(),
        scene,
        scene_id,
        weights_id: Value::Object(weights_id),
        rows: Vec::new(),
        taus: BTreeMap::new(),
        probes: Vec::new(),
    };
    x.run()
}
