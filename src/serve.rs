//! `lastmeter serve`: the policy behind JSON lines on stdin/stdout, keeping the
//! goal, the stop counter and the previous box across steps.
//!
//! One request per line, one reply line per request, in order:
//!
//! | request | reply (besides `"id"` and `"ok": true`) |
//! |---|---|
//! | `{"cmd": "set_goal", "views": VIEWS, "prompt": "chair"}` | `prompt`, `goal_box`, `goal_detected`, `goal_detection`, `timings_ms` |
//! | `{"cmd": "step", "views": VIEWS}` | every `lastmeter step` field, `done`, `consecutive_stops`, `step` |
//! | `{"cmd": "reset"}` | nothing: a new episode with the same goal |
//! | `{"cmd": "shutdown"}` | nothing; then the server exits (so does it at end of input) |
//!
//! `VIEWS` is a directory holding views `0`..`3`, or a list of four items, each
//! a path or `{"base64": "<the PNG/JPEG file's bytes>"}`. `"id"` (any JSON
//! value) is echoed. A request that cannot be served gets
//! `{"id": ..., "ok": false, "error": "..."}` and the server keeps serving.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use base64::Engine;
use serde_json::{Value, json};

use crate::error::{Error, Result};
use crate::pipeline::views::{NUM_VIEWS, ViewSet, decode_view};
use crate::pipeline::{Policy, policy::Timings};

/// What the server should do after a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Read the next request.
    Continue,
    /// Exit after this reply.
    Shutdown,
}

/// Views from a request's `views` field.
pub fn parse_views(v: &Value) -> Result<ViewSet> {
    match v {
        Value::String(dir) => ViewSet::from_dir(dir),
        Value::Array(items) if items.len() == NUM_VIEWS => {
            let views = items
                .iter()
                .enumerate()
                .map(|(i, item)| {
                    let (bytes, source) = match item {
                        Value::String(p) => (std::fs::read(p).map_err(|e| Error::io(p, e))?, PathBuf::from(p)),
                        Value::Object(o) => match (o.get("base64"), o.get("path")) {
                            (Some(Value::String(b)), _) => {
                                let bytes = base64::engine::general_purpose::STANDARD
                                    .decode(b.trim())
                                    .map_err(|e| Error::Input(format!("view {i}: invalid base64: {e}")))?;
                                (bytes, PathBuf::from(format!("view {i} (base64)")))
                            }
                            (_, Some(Value::String(p))) => (std::fs::read(p).map_err(|e| Error::io(p, e))?, PathBuf::from(p)),
                            _ => return Err(Error::Input(format!("view {i}: expected a path or {{\"base64\": \"...\"}}"))),
                        },
                        _ => return Err(Error::Input(format!("view {i}: expected a path or {{\"base64\": \"...\"}}, found {item}"))),
                    };
                    decode_view(&bytes, &source)
                })
                .collect::<Result<Vec<_>>>()?;
            ViewSet::new(views)
        }
        Value::Array(items) => Err(Error::Input(format!("\"views\" has {} items, expected {NUM_VIEWS} (front, right, back, left)", items.len()))),
        Value::Null => Err(Error::Input("the request has no \"views\"".into())),
        _ => Err(Error::Input("\"views\" must be a directory or a list of 4 paths / {\"base64\": ...} objects".into())),
    }
}

/// Serves one request; the reply's `ok`/`id` are added by [`reply`].
pub fn handle(policy: &mut Policy, req: &Value) -> Result<(Value, Flow)> {
    let cmd = req.get("cmd").and_then(Value::as_str).ok_or_else(|| Error::Input("the request has no \"cmd\" string".into()))?;
    match cmd {
        "set_goal" => {
            let prompt = req.get("prompt").and_then(Value::as_str).ok_or_else(|| Error::Input("set_goal needs a \"prompt\" string".into()))?;
            let mut timings = Timings::default();
            let views = timings.time("load_views", || parse_views(req.get("views").unwrap_or(&Value::Null)))?;
            let goal = policy.set_goal(&views, prompt)?;
            timings.0.extend(goal.timings.0.iter().cloned());
            let obs = &goal.observation;
            Ok((
                json!({
                    "prompt": goal.prompt,
                    "goal_box": obs.box_or_zeros().map(|v| v as i64),
                    "goal_detected": obs.detection.is_some(),
                    "goal_detection": obs.detection.map(|d| json!({"score": d.score, "box": d.bbox})),
                    "mask_pixels": obs.mask.count(),
                    "timings_ms": timings.to_json(),
                }),
                Flow::Continue,
            ))
        }
        "step" => {
            let t = std::time::Instant::now();
            let views = parse_views(req.get("views").unwrap_or(&Value::Null))?;
            let load_ms = t.elapsed().as_secs_f64() * 1e3;
            let mut out = policy.step(&views)?;
            out.timings.0.insert(0, ("load_views".into(), load_ms));
            Ok((out.to_json(), Flow::Continue))
        }
        "reset" => {
            policy.reset();
            Ok((json!({}), Flow::Continue))
        }
        "shutdown" => Ok((json!({}), Flow::Shutdown)),
        other => Err(Error::Input(format!("unknown cmd {other:?}: expected set_goal, step, reset or shutdown"))),
    }
}

/// One reply line for one request line: never fails, never panics outward.
pub fn reply(policy: &mut Policy, line: &str) -> (Value, Flow) {
    let req: Value = match serde_json::from_str(line) {
        Ok(v @ Value::Object(_)) => v,
        Ok(_) => return (json!({"id": null, "ok": false, "error": "a request must be a JSON object"}), Flow::Continue),
        Err(e) => return (json!({"id": null, "ok": false, "error": format!("invalid JSON: {e}")}), Flow::Continue),
    };
    let id = req.get("id").cloned().unwrap_or(Value::Null);
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| handle(policy, &req)));
    let (mut body, flow) = match result {
        Ok(Ok((body, flow))) => (body, flow),
        Ok(Err(e)) => (json!({"ok": false, "error": e.to_string()}), Flow::Continue),
        Err(_) => (json!({"ok": false, "error": "internal error (a bug; see stderr)"}), Flow::Continue),
    };
    let obj = body.as_object_mut().expect("replies are objects");
    obj.entry("ok").or_insert(Value::Bool(true));
    obj.insert("id".into(), id);
    (body, flow)
}

/// The loop: requests from `input`, replies to `output`, until shutdown or end of input.
pub fn serve(policy: &mut Policy, input: impl BufRead, mut output: impl Write) -> Result<()> {
    let out_err = |e| Error::io(Path::new("<stdout>"), e);
    for line in input.lines() {
        let line = line.map_err(|e| Error::io(Path::new("<stdin>"), e))?;
        if line.trim().is_empty() {
            continue;
        }
        let (body, flow) = reply(policy, &line);
        writeln!(output, "{body}").map_err(out_err)?;
        output.flush().map_err(out_err)?;
        if flow == Flow::Shutdown {
            break;
        }
    }
    Ok(())
}
