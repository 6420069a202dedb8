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
//! a path or `{"base64": "<the PNG/JPEG file's bytes>"}`. Instead of `"views"`, a
//! request may give `"cameras": DIR`, Spot's five raw cameras of one capture
//! ([`crate::pipeline::stitch::views_from_camera_dir`]): the server stitches the
//! front view itself and takes the views in the order the reference collects
//! them (docs/SPOT.md). `"id"` (any JSON
//! value) is echoed. A request that cannot be served gets
//! `{"id": ..., "ok": false, "error": "..."}` and the server keeps serving.
//!
//! The transport is bounded and never ends the server on bad input: a line of
//! more than [`MAX_REQUEST_BYTES`] is skipped to its newline and answered with an
//! error, a line that is not UTF-8 is answered with an error, view files are read
//! only when they are regular files of at most 64 MiB, and images are decoded
//! under limits ([`crate::pipeline::views::decode_view`]). Input that ends inside
//! a line (a client that died mid-request) is not served. [`serve_stdio`] also
//! handles SIGTERM/SIGINT (the request being served is finished and answered,
//! then the server exits; a second signal abandons it at once, writing nothing)
//! and a closed stdout (the client is gone: the server ends quietly).

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use base64::Engine;
use serde_json::{Value, json};

use crate::error::{Error, Result};
use crate::pipeline::views::{NUM_VIEWS, ViewSet, decode_view, read_view_file};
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
                        Value::String(p) => (read_view_file(Path::new(p))?, PathBuf::from(p)),
                        Value::Object(o) if o.keys().any(|k| k != "base64" && k != "path") => {
                            let k = o.keys().find(|k| *k != "base64" && *k != "path").expect("found above");
                            return Err(Error::Input(format!("view {i}: unknown field {k:?}: expected \"base64\" or \"path\"")));
                        }
                        Value::Object(o) => match (o.get("base64"), o.get("path")) {
                            (Some(Value::String(b)), _) => {
                                let bytes = base64::engine::general_purpose::STANDARD
                                    .decode(b.trim())
                                    .map_err(|e| Error::Input(format!("view {i}: invalid base64: {e}")))?;
                                (bytes, PathBuf::from(format!("view {i} (base64)")))
                            }
                            (_, Some(Value::String(p))) => (read_view_file(Path::new(p))?, PathBuf::from(p)),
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

/// A request, parsed and with its views decoded: everything that can be checked
/// without running a model.
#[derive(Debug)]
pub enum Request {
    /// `set_goal`.
    SetGoal {
        /// The goal views.
        views: ViewSet,
        /// The prompt as sent (normalised by [`Policy::set_goal`]).
        prompt: String,
        /// Time to read and decode the views.
        load_ms: f64,
    },
    /// `step`.
    Step {
        /// The current views.
        views: ViewSet,
        /// Time to read and decode the views.
        load_ms: f64,
    },
    /// `reset`.
    Reset,
    /// `shutdown`.
    Shutdown,
}

/// The fields each request may have besides `cmd` and `id`; any other is an error, so that a
/// misspelt field is never silently ignored.
fn fields(cmd: &str) -> &'static [&'static str] {
    match cmd {
        "set_goal" => &["views", "cameras", "prompt"],
        "step" => &["views", "cameras"],
        _ => &[],
    }
}

/// Parses a request object: its `cmd`, prompt and views (read and decoded).
pub fn parse_request(req: &Value) -> Result<Request> {
    let cmd = req.get("cmd").and_then(Value::as_str).ok_or_else(|| Error::Input("the request has no \"cmd\" string".into()))?;
    if let Some(o) = req.as_object().filter(|_| matches!(cmd, "set_goal" | "step" | "reset" | "shutdown")) {
        let allowed = fields(cmd);
        if let Some(k) = o.keys().find(|k| !matches!(k.as_str(), "cmd" | "id") && !allowed.contains(&k.as_str())) {
            let expected = if allowed.is_empty() { "only \"cmd\" and \"id\"".to_string() } else { format!("\"cmd\", \"id\", {}", allowed.iter().map(|f| format!("{f:?}")).collect::<Vec<_>>().join(", ")) };
            return Err(Error::Input(format!("{cmd}: unknown field {k:?} (a {cmd} request has {expected})")));
        }
    }
    let views = || {
        let t = std::time::Instant::now();
        let views = match (req.get("views"), req.get("cameras")) {
            (Some(_), Some(_)) => return Err(Error::Input(format!("{cmd}: give \"views\" or \"cameras\", not both"))),
            (None, Some(Value::String(dir))) => ViewSet::new(crate::pipeline::stitch::views_from_camera_dir(Path::new(dir))?)?,
            (None, Some(other)) => return Err(Error::Input(format!("\"cameras\" must be a directory (the five cameras of one capture), found {other}"))),
            (views, None) => parse_views(views.unwrap_or(&Value::Null))?,
        };
        Ok::<_, Error>((views, t.elapsed().as_secs_f64() * 1e3))
    };
    match cmd {
        "set_goal" => {
            let prompt = req.get("prompt").and_then(Value::as_str).ok_or_else(|| Error::Input("set_goal needs a \"prompt\" string".into()))?;
            // An empty prompt is refused before the views are decoded.
            crate::pipeline::policy::normalize_prompt(prompt)?;
            let (views, load_ms) = views()?;
            Ok(Request::SetGoal { views, prompt: prompt.to_string(), load_ms })
        }
        "step" => {
            let (views, load_ms) = views()?;
            Ok(Request::Step { views, load_ms })
        }
        "reset" => Ok(Request::Reset),
        "shutdown" => Ok(Request::Shutdown),
        other => Err(Error::Input(format!("unknown cmd {other:?}: expected set_goal, step, reset or shutdown"))),
    }
}

/// Parses one request line: UTF-8 text holding a JSON object. The error is the reply's message.
pub fn parse_line(line: &[u8]) -> std::result::Result<Value, String> {
    let text = std::str::from_utf8(line).map_err(|e| format!("the request is not UTF-8 text: {e}"))?;
    match serde_json::from_str(text) {
        Ok(v @ Value::Object(_)) => Ok(v),
        Ok(_) => Err("a request must be a JSON object".into()),
        Err(e) => Err(format!("invalid JSON: {e}")),
    }
}

/// Serves one request; the reply's `ok`/`id` are added by [`reply`].
pub fn handle(policy: &mut Policy, req: &Value) -> Result<(Value, Flow)> {
    match parse_request(req)? {
        Request::SetGoal { views, prompt, load_ms } => {
            let mut timings = Timings::default();
            timings.push("load_views", load_ms);
            let goal = policy.set_goal(&views, &prompt)?;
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
        Request::Step { views, load_ms } => {
            let mut out = policy.step(&views)?;
            out.timings.0.insert(0, ("load_views".into(), load_ms));
            Ok((out.to_json(), Flow::Continue))
        }
        Request::Reset => {
            policy.reset();
            Ok((json!({}), Flow::Continue))
        }
        Request::Shutdown => Ok((json!({}), Flow::Shutdown)),
    }
}

/// One reply line for one request line: never fails, never panics outward.
pub fn reply(policy: &mut Policy, line: &str) -> (Value, Flow) {
    reply_bytes(policy, line.as_bytes())
}

/// [`reply`] for a line of bytes (not necessarily UTF-8).
pub fn reply_bytes(policy: &mut Policy, line: &[u8]) -> (Value, Flow) {
    let req = match parse_line(line) {
        Ok(v) => v,
        Err(error) => return (json!({"id": null, "ok": false, "error": error}), Flow::Continue),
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

/// The longest request line accepted (64 MiB: four views as base64 of 12 MB image files
/// each, far above a camera's 640 x 480 JPEGs). A longer line is read to its end without
/// being kept, and answered with an error.
pub const MAX_REQUEST_BYTES: usize = 64 << 20;

/// One request line from the transport.
#[derive(Debug, PartialEq, Eq)]
pub enum Line {
    /// A complete line (without its newline) in the buffer.
    Complete,
    /// A line of this many bytes, more than the limit: skipped to its newline.
    TooLong(usize),
    /// The input ended inside a line of this many bytes (the client died mid-request).
    Truncated(usize),
    /// The input ended between lines.
    End,
}

/// Reads one line of at most `limit` bytes into `buf` (cleared first; the newline and a
/// final `\r` are dropped). Memory stays bounded by `limit` whatever the input holds.
pub fn read_line_bounded(input: &mut impl BufRead, buf: &mut Vec<u8>, limit: usize) -> std::io::Result<Line> {
    buf.clear();
    let mut total = 0usize;
    loop {
        let chunk = match input.fill_buf() {
            Ok(c) => c,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if chunk.is_empty() {
            return Ok(if total == 0 { Line::End } else { Line::Truncated(total) });
        }
        let (part, done) = match chunk.iter().position(|&b| b == b'\n') {
            Some(i) => (&chunk[..i], Some(i + 1)),
            None => (chunk, None),
        };
        total += part.len();
        if total <= limit {
            buf.extend_from_slice(part);
        } else if !buf.is_empty() {
            // Over the limit: nothing more is kept.
            buf.clear();
            buf.shrink_to(0);
        }
        let used = done.unwrap_or(chunk.len());
        input.consume(used);
        if done.is_some() {
            if total > limit {
                return Ok(Line::TooLong(total));
            }
            if buf.last() == Some(&b'\r') {
                buf.pop();
            }
            return Ok(Line::Complete);
        }
    }
}

/// Signals received by a server that [`install_signal_handlers`] set up.
static SIGNALS: AtomicUsize = AtomicUsize::new(0);
/// Whether a reply line is being written (a second signal then waits for it).
static WRITING: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    // Async-signal-safe: atomics and _exit only.
    if SIGNALS.fetch_add(1, Ordering::SeqCst) >= 1 && !WRITING.load(Ordering::SeqCst) {
        // A second signal abandons the request being served; nothing partial is on stdout.
        unsafe { libc::_exit(0) };
    }
}

/// SIGTERM and SIGINT stop the server: the request being served is finished and answered,
/// then [`serve`] returns; a second signal ends the process at once (exit 0) unless a
/// reply line is being written, which then completes first.
pub fn install_signal_handlers() {
    crate::signal::install(&[libc::SIGTERM, libc::SIGINT], on_signal, libc::SA_RESTART);
}

/// Whether a stop signal came.
pub fn stop_requested() -> bool {
    SIGNALS.load(Ordering::SeqCst) > 0
}

/// A log line on stderr that never fails (stderr may be closed with the client).
fn log(message: &str) {
    let _ = writeln!(std::io::stderr(), "lastmeter serve: {message}");
}

/// How the loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// End of input.
    Input,
    /// A `shutdown` request.
    Shutdown,
    /// SIGTERM or SIGINT.
    Signal,
    /// Stdout was closed (the client is gone).
    ClosedOutput,
}

/// The loop: requests from `input`, replies to `output`, until shutdown, end of input, a stop
/// signal ([`install_signal_handlers`]) or a closed output. `input` is read on its own thread,
/// so a signal is seen while the server waits for a request.
pub fn serve<R: BufRead + Send + 'static>(policy: &mut Policy, input: R, mut output: impl Write) -> Result<End> {
    use std::sync::mpsc;
    use std::time::Duration;
    // The reader hands over one line at a time: at most one line besides the one served is in memory.
    let (tx, rx) = mpsc::sync_channel::<std::io::Result<(Line, Vec<u8>)>>(0);
    std::thread::Builder::new()
        .name("serve-input".into())
        .spawn(move || {
            let mut input = input;
            loop {
                let mut buf = Vec::new();
                let r = read_line_bounded(&mut input, &mut buf, MAX_REQUEST_BYTES);
                let last = !matches!(r, Ok(Line::Complete | Line::TooLong(_)));
                if tx.send(r.map(|l| (l, buf))).is_err() || last {
                    break;
                }
            }
        })
        .map_err(|e| Error::io(Path::new("<stdin>"), e))?;
    loop {
        let next = loop {
            if stop_requested() {
                log("stop signal: exiting");
                return Ok(End::Signal);
            }
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(r) => break r,
                Err(mpsc::RecvTimeoutError::Timeout) => continue,
                Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(End::Input),
            }
        };
        let (line, buf) = next.map_err(|e| Error::io(Path::new("<stdin>"), e))?;
        let (body, flow) = match line {
            Line::End => return Ok(End::Input),
            Line::Truncated(n) => {
                log(&format!("input ended inside a request ({n} bytes without a newline): not served"));
                return Ok(End::Input);
            }
            Line::TooLong(n) => (
                json!({"id": null, "ok": false, "error": format!(
                    "the request is {n} bytes, more than the limit of {} MiB", MAX_REQUEST_BYTES >> 20)}),
                Flow::Continue,
            ),
            Line::Complete if buf.iter().all(u8::is_ascii_whitespace) => continue,
            Line::Complete => reply_bytes(policy, &buf),
        };
        drop(buf);
        let mut text = body.to_string();
        text.push('\n');
        WRITING.store(true, Ordering::SeqCst);
        let written = output.write_all(text.as_bytes()).and_then(|()| output.flush());
        WRITING.store(false, Ordering::SeqCst);
        match written {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {
                log("stdout is closed (the client is gone): exiting");
                return Ok(End::ClosedOutput);
            }
            Err(e) => return Err(Error::io(Path::new("<stdout>"), e)),
        }
        if flow == Flow::Shutdown {
            return Ok(End::Shutdown);
        }
        if stop_requested() {
            log("stop signal: exiting after the reply");
            return Ok(End::Signal);
        }
    }
}

/// `lastmeter serve`'s loop on stdin/stdout, with the stop signals handled.
pub fn serve_stdio(policy: &mut Policy) -> Result<End> {
    install_signal_handlers();
    serve(policy, std::io::BufReader::with_capacity(1 << 16, std::io::stdin()), std::io::stdout().lock())
}
