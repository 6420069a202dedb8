//! `--segment track` end to end against a PyTorch pipeline that keeps the target in
//! transformers' `Sam2VideoModel` (fixture `tests/fixtures/e2e_track/` from
//! `tools/fixtures/e2e_track.py`): episodes of steps, each step's mask source (tracked,
//! prompted, lost and re-detected), mask, box, logits and action.

use crate::common;

use std::path::{Path, PathBuf};

use lastmeter::pipeline::{Policy, PolicyConfig, Segment, ViewSet};
use serde_json::Value;

fn fixtures() -> PathBuf {
    common::fixture_root("e2e_track").parent().unwrap().to_path_buf()
}

fn episodes() -> Vec<Value> {
    let path = common::fixture_root("e2e_track").join("episodes.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// The e2e fixture's DINOv2, OWLv2 and decoder with this fixture's SAM2.1 video checkpoint.
fn weights(tmp: &Path) -> PathBuf {
    let dst = tmp.join("weights");
    for model in ["dinov2", "owlv2", "decoder"] {
        common::copy_dir(&common::fixture_root("e2e").join("weights").join(model), &dst.join(model));
    }
    common::copy_dir(&common::fixture_root("e2e_track").join("weights").join("sam2"), &dst.join("sam2"));
    dst
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().flat_map(|x| x.as_array().map_or_else(|| vec![x.as_f64().unwrap()], |r| r.iter().map(|y| y.as_f64().unwrap()).collect())).collect()
}

#[test]
fn tracked_episodes_match_pytorch() {
    let all = episodes();
    assert!(all.len() >= 2, "expected at least two episodes");
    let tmp = common::tempdir();
    let w = weights(tmp.path());
    let device = lastmeter::device::parse("cpu").unwrap();
    let (mut tracked, mut relost) = (0, 0);
    for ep in &all {
        let name = ep["name"].as_str().unwrap();
        let redetect_every = ep["redetect_every"].as_u64().unwrap() as u32;
        let config = PolicyConfig { segment: Segment::Track { redetect_every }, ..PolicyConfig::default() };
        let mut policy = Policy::load(&w, &device, config).unwrap();
        let goal = policy.set_goal(&ViewSet::from_dir(fixtures().join(ep["goal"].as_str().unwrap())).unwrap(), ep["prompt"].as_str().unwrap()).unwrap();
        let goal_box = goal.observation.panorama_box().map(|b| b.to_f32().map(f64::from).to_vec());
        assert_eq!(goal_box, ep["goal_obs"]["box"].as_array().map(|_| f64s(&ep["goal_obs"]["box"])), "{name}: goal box");
        for (i, st) in ep["steps"].as_array().unwrap().iter().enumerate() {
            let what = format!("{name} step {i} ({})", st["current"].as_str().unwrap());
            let out = policy.step(&ViewSet::from_dir(fixtures().join(st["current"].as_str().unwrap())).unwrap()).unwrap();
            let got = out.to_json();
            assert_eq!(got["tracked"], st["tracked"], "{what}: tracked");
            assert_eq!(got["action"], st["action"], "{what}: action");
            assert_eq!(got["classes"], st["classes"], "{what}: classes");
            assert_eq!(got["aux_stop"], st["aux_stop"], "{what}: aux_stop");
            let t = policy.track_state();
            assert_eq!(t.session.frames() as u64, st["frames"].as_u64().unwrap(), "{what}: frames in the session");
            assert_eq!(u64::from(t.since_prompt), st["since_prompt"].as_u64().unwrap(), "{what}: since_prompt");
            let worst = f64s(&got["logits"]).iter().zip(f64s(&st["logits"])).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(worst <= 1e-3, "{what}: logits {} vs {}: {worst:e}", got["logits"], st["logits"]);
            match (st["box"].as_array(), got["box"].as_array()) {
                (None, Some(b)) => assert!(b.iter().all(|v| v == 0), "{what}: box {} where PyTorch has none", got["box"]),
                (Some(_), Some(_)) => {
                    let d = f64s(&got["box"]).iter().zip(f64s(&st["box"])).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
                    assert!(d <= 1.0, "{what}: box {} vs {}", got["box"], st["box"]);
                }
                _ => panic!("{what}: box {}", got["box"]),
            }
            let mask = common::read_mask(&common::fixture_root("e2e_track").join(st["mask"].as_str().unwrap()));
            let set = mask.iter().filter(|&&v| v).count();
            assert_eq!(set as u64, st["mask_pixels"].as_u64().unwrap(), "{what}: the fixture's mask PNG and mask_pixels disagree");
            let differ = out.current.mask.data().iter().zip(&mask).filter(|(a, b)| a != b).count();
            assert!(differ <= 20 + set / 1000, "{what}: {differ} mask pixels differ (of {set})");
            tracked += usize::from(out.current.tracked);
            relost += usize::from(st["lost_then_detected"] == true);
            eprintln!("{what}: tracked {} mask {differ} px differ of {set}, logits {worst:.2e}, action {}", got["tracked"], got["action"]);
        }
    }
    assert!(tracked >= 4 && relost >= 1, "the fixture should track ({tracked}) and lose and re-detect ({relost})");
}
