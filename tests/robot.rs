//! The robot binary: the static CPU build running alone, `--device wgpu` without a
//! driver, `serve` under signals, a closed stdout, a client dying mid-request, oversized and
//! non-UTF-8 requests, and a short soak (`tools/soak.py`).

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;
use serde_json::{Value, json};

use crate::common;

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_lastmeter"))
}

fn e2e() -> PathBuf {
    common::fixture_root("e2e")
}

fn weights() -> PathBuf {
    e2e().join("weights")
}

fn views(set: &str) -> PathBuf {
    e2e().join("views").join(set)
}

fn b64_views(set: &str) -> Value {
    (0..4)
        .map(|i| {
            let p = lastmeter::pipeline::views::view_path(&views(set), i).unwrap();
            json!({"base64": base64::engine::general_purpose::STANDARD.encode(std::fs::read(p).unwrap())})
        })
        .collect()
}

/// `lastmeter serve` with the e2e weights, stdout and stderr piped.
fn start_serve(binary: &Path, weights: &Path) -> Child {
    Command::new(binary)
        .arg("serve")
        .arg("--weights")
        .arg(weights)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for the child, at most `limit`; kills it and fails the test past that.
fn wait_for(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let t = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if t.elapsed() > limit {
            let _ = child.kill();
            panic!("the server did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn read_all(r: Option<impl Read>) -> String {
    let mut s = String::new();
    if let Some(mut r) = r {
        r.read_to_string(&mut s).unwrap();
    }
    s
}

fn assert_no_panic(stderr: &str) {
    assert!(!stderr.contains("panicked") && !stderr.contains("internal error") && !stderr.contains("RUST_BACKTRACE"), "panic: {stderr}");
}

/// Every stdout line is one whole JSON reply (nothing partial).
fn assert_whole_replies(stdout: &str) -> Vec<Value> {
    assert!(stdout.is_empty() || stdout.ends_with('\n'), "a partial reply line: {stdout:?}");
    stdout.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not a whole reply ({e}): {l:?}"))).collect()
}

fn signal(child: &Child, sig: libc::c_int) {
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, sig) }, 0);
}

/// Writes `req` and reads one reply line.
fn roundtrip(stdin: &mut impl Write, stdout: &mut impl BufRead, req: &str) -> Value {
    writeln!(stdin, "{req}").unwrap();
    stdin.flush().unwrap();
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    serde_json::from_str(&line).unwrap_or_else(|e| panic!("reply is not JSON ({e}): {line:?}"))
}

/// SIGTERM / SIGINT while the server waits for a request: exit 0 at once, nothing on stdout.
#[test]
fn serve_exits_0_on_sigterm_and_sigint_when_idle() {
    for sig in [libc::SIGTERM, libc::SIGINT] {
        let mut child = start_serve(&bin(), &weights());
        let mut stdin = child.stdin.take().unwrap();
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        // A reply proves the models are loaded and the loop runs.
        let r = roundtrip(&mut stdin, &mut stdout, r#"{"id": 1, "cmd": "reset"}"#);
        assert_eq!(r["ok"], true, "{r}");
        signal(&child, sig);
        let status = wait_for(&mut child, Duration::from_secs(10));
        let rest = read_all(Some(stdout));
        let stderr = read_all(child.stderr.take());
        assert_eq!(status.code(), Some(0), "signal {sig}: {status}; stderr: {stderr}");
        assert_eq!(rest, "", "signal {sig}: output after the signal");
        assert_no_panic(&stderr);
        drop(stdin);
    }
}

/// A signal while a step is being computed: the step is finished and answered (or, on a second
/// signal, abandoned), never half written; exit 0.
#[test]
fn serve_finishes_or_abandons_the_request_on_a_signal() {
    for (signals, name) in [(1, "one SIGTERM"), (2, "two SIGTERMs")] {
        let mut child = start_serve(&bin(), &weights());
        let mut stdin = child.stdin.take().unwrap();
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let goal = views("goal").display().to_string();
        let r = roundtrip(&mut stdin, &mut stdout, &json!({"id": 1, "cmd": "set_goal", "views": goal, "prompt": "chair"}).to_string());
        assert_eq!(r["ok"], true, "{r}");
        // Steps keep coming from another thread; the signal lands while one of them runs.
        let moved = views("moved").display().to_string();
        let writer = std::thread::spawn(move || {
            for id in 2..202 {
                if writeln!(stdin, "{}", json!({"id": id, "cmd": "step", "views": moved})).and_then(|()| stdin.flush()).is_err() {
                    break;
                }
            }
        });
        let reader = std::thread::spawn(move || read_all(Some(stdout)));
        std::thread::sleep(Duration::from_millis(300));
        for _ in 0..signals {
            signal(&child, libc::SIGTERM);
            std::thread::sleep(Duration::from_millis(5));
        }
        let status = wait_for(&mut child, Duration::from_secs(60));
        let out = reader.join().unwrap();
        let stderr = read_all(child.stderr.take());
        assert_eq!(status.code(), Some(0), "{name}: {status}; stderr: {stderr}");
        assert_no_panic(&stderr);
        let replies = assert_whole_replies(&out);
        // The server stopped at the signal instead of serving every request sent.
        assert!(replies.len() < 200, "{name}: the server kept serving after the signal");
        for r in &replies {
            assert_eq!(r["ok"], true, "{r}");
        }
        writer.join().unwrap();
    }
}

/// The client closes the server's stdout and sends a request: the server ends quietly (exit 0,
/// one log line, no panic) instead of dying on the write.
#[test]
fn serve_ends_quietly_when_stdout_is_closed() {
    let mut child = start_serve(&bin(), &weights());
    let mut stdin = child.stdin.take().unwrap();
    drop(child.stdout.take());
    writeln!(stdin, r#"{{"id": 1, "cmd": "reset"}}"#).unwrap();
    stdin.flush().unwrap();
    let status = wait_for(&mut child, Duration::from_secs(60));
    let stderr = read_all(child.stderr.take());
    assert_eq!(status.code(), Some(0), "{status}; stderr: {stderr}");
    assert_no_panic(&stderr);
    assert!(stderr.contains("stdout is closed"), "{stderr}");
}

/// A client that dies in the middle of a request line: the half request is not served, the
/// server exits 0 with nothing on stdout.
#[test]
fn serve_does_not_serve_a_request_cut_off_by_end_of_input() {
    let mut child = start_serve(&bin(), &weights());
    let mut stdin = child.stdin.take().unwrap();
    write!(stdin, r#"{{"id": 1, "cmd": "shutdown"}}"#).unwrap();
    drop(stdin);
    let status = wait_for(&mut child, Duration::from_secs(60));
    let out = read_all(child.stdout.take());
    let stderr = read_all(child.stderr.take());
    assert_eq!(status.code(), Some(0), "{status}; stderr: {stderr}");
    assert_eq!(out, "", "a cut-off request was served");
    assert!(stderr.contains("not served"), "{stderr}");
    assert_no_panic(&stderr);
}

/// A request longer than the limit, one that is not UTF-8, a view path to a device file and an
/// image claiming an enormous size: each gets an error reply, and the next request is served.
#[test]
fn serve_answers_oversized_and_binary_requests() {
    let mut child = start_serve(&bin(), &weights());
    let mut stdin = child.stdin.take().unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let big = vec![b'x'; lastmeter::serve::MAX_REQUEST_BYTES + 10];
    stdin.write_all(br#"{"id": 1, "cmd": "step", "views": [""#).unwrap();
    stdin.write_all(&big).unwrap();
    stdin.write_all(b"\"]}\n").unwrap();
    stdin.flush().unwrap();
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    let r: Value = serde_json::from_str(&line).unwrap();
    assert!(r["ok"] == false && r["error"].as_str().unwrap().contains("more than the limit"), "{r}");
    stdin.write_all(b"{\"id\": 2, \"cmd\": \"r\xffset\"}\n").unwrap();
    stdin.flush().unwrap();
    line.clear();
    stdout.read_line(&mut line).unwrap();
    let r: Value = serde_json::from_str(&line).unwrap();
    assert!(r["ok"] == false && r["error"].as_str().unwrap().contains("not UTF-8"), "{r}");
    let r = roundtrip(&mut stdin, &mut stdout, &json!({"id": 3, "cmd": "set_goal", "prompt": "chair", "views": ["/dev/zero", "a", "b", "c"]}).to_string());
    assert!(r["ok"] == false && r["error"].as_str().unwrap().contains("not a regular file"), "{r}");
    let r = roundtrip(&mut stdin, &mut stdout, &json!({"id": 4, "cmd": "set_goal", "prompt": "chair", "views": huge_png_views()}).to_string());
    assert!(r["ok"] == false && r["error"].as_str().unwrap().contains("too large"), "{r}");
    let goal = views("goal").display().to_string();
    let r = roundtrip(&mut stdin, &mut stdout, &json!({"id": 5, "cmd": "set_goal", "views": goal, "prompt": "chair"}).to_string());
    assert_eq!((r["ok"].clone(), r["id"].clone()), (json!(true), json!(5)), "{r}");
    drop(stdin);
    let status = wait_for(&mut child, Duration::from_secs(60));
    assert!(status.success(), "{status}");
}

/// A PNG whose header claims 100000 x 100000 pixels (the rest is not there): four of them as base64.
fn huge_png_views() -> Value {
    let png = huge_png();
    let b = base64::engine::general_purpose::STANDARD.encode(&png);
    json!([{"base64": b}, {"base64": b}, {"base64": b}, {"base64": b}])
}

/// The signature and an IHDR chunk claiming 100000 x 100000 RGB, then an IEND.
pub fn huge_png() -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut c = kind.to_vec();
        c.extend_from_slice(data);
        out.extend_from_slice(&c);
        out.extend_from_slice(&crc32(&c).to_be_bytes());
    }
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&100_000u32.to_be_bytes());
    ihdr.extend_from_slice(&100_000u32.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    chunk(&mut png, b"IHDR", &ihdr);
    chunk(&mut png, b"IEND", &[]);
    png
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xedb8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// The decoder refuses images claiming more than the limits before allocating them, and takes
/// odd sizes down to 1 x 1 and up to 16384 wide.
#[test]
fn view_decoder_limits_and_odd_sizes() {
    use lastmeter::pipeline::views::decode_view;
    let e = decode_view(&huge_png(), Path::new("huge.png")).unwrap_err().to_string();
    assert!(e.contains("huge.png") && e.contains("too large"), "{e}");
    for (w, h) in [(1u32, 1u32), (1, 3), (7, 1), (16384, 1), (1, 16384), (16384, 4)] {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x % 251) as u8, (y % 241) as u8, 7]));
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        let v = decode_view(&png, Path::new("odd.png")).unwrap_or_else(|e| panic!("{w}x{h}: {e}"));
        assert_eq!((v.width(), v.height()), (480, 640), "{w}x{h}");
    }
    let img = image::RgbImage::new(16385, 1);
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
    let e = decode_view(&png, Path::new("wide.png")).unwrap_err().to_string();
    assert!(e.contains("too large"), "{e}");
}

/// `--device wgpu` on a machine without a GPU driver: one error line, exit 1, no panic.
/// The driver is hidden from the Vulkan loader and from EGL (wgpu's OpenGL path).
#[cfg(feature = "wgpu")]
#[test]
fn wgpu_without_an_adapter_is_one_error_line() {
    let case = common::fixture_root("decoder").join("p3_bf16");
    let dir = common::tempdir();
    let o = Command::new(bin())
        .args(["infer", "decoder", "--device", "wgpu", "--checkpoint"])
        .arg(case.join("checkpoint"))
        .arg("--inputs")
        .arg(case.join("inputs.safetensors"))
        .arg("--output")
        .arg(dir.path().join("out.safetensors"))
        .env("VK_ICD_FILENAMES", "/nonexistent")
        .env("VK_DRIVER_FILES", "/nonexistent")
        .env("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent")
        .env("LIBGL_DRIVERS_PATH", "/nonexistent")
        .env_remove("RUST_BACKTRACE")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{}: {stderr}", o.status);
    assert_no_panic(&stderr);
    assert_eq!(stderr.trim().lines().count(), 1, "one line expected: {stderr}");
    assert!(stderr.contains("no wgpu adapter"), "{stderr}");
}

/// Where the static binary is: `$LASTMETER_STATIC_BIN`, or what `tools/build-static.sh` writes.
fn static_bin() -> Option<PathBuf> {
    let p = std::env::var_os("LASTMETER_STATIC_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("target/static/lastmeter"));
    if p.is_file() {
        return Some(p);
    }
    assert!(
        std::env::var_os("LASTMETER_REQUIRE_STATIC").is_none(),
        "LASTMETER_REQUIRE_STATIC is set but there is no static binary at {}",
        p.display()
    );
    eprintln!("skipped: no static binary at {} (build it with tools/build-static.sh, or set LASTMETER_STATIC_BIN)", p.display());
    None
}

/// The ELF program headers of `path` include PT_INTERP (a dynamic loader is needed).
fn has_interpreter(path: &Path) -> bool {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[..4], b"\x7fELF");
    assert_eq!(b[4], 2, "64-bit ELF expected");
    let u16_at = |o: usize| u16::from_le_bytes([b[o], b[o + 1]]) as usize;
    let u64_at = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().unwrap()) as usize;
    let (phoff, phentsize, phnum) = (u64_at(0x20), u16_at(0x36), u16_at(0x38));
    (0..phnum).any(|i| u32::from_le_bytes(b[phoff + i * phentsize..][..4].try_into().unwrap()) == 3)
}

/// The static CPU binary, copied alone into an empty directory with only the weights beside it
/// and run with an empty environment: `demo` (bundled photographs), `step`, `serve`, `infer`,
/// `sim`, `fetch`, with the same results as the test build's binary.
#[test]
fn static_binary_runs_alone() {
    let Some(static_bin) = static_bin() else { return };
    assert!(!has_interpreter(&static_bin), "{} needs a dynamic loader (PT_INTERP)", static_bin.display());
    if let Ok(o) = Command::new("ldd").arg(&static_bin).output() {
        let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(text.contains("not a dynamic executable") || text.contains("statically linked"), "ldd: {text}");
    }
    let dir = common::tempdir();
    let alone = dir.path().join("lastmeter");
    std::fs::copy(&static_bin, &alone).unwrap();
    for m in ["dinov2", "owlv2", "sam2", "decoder"] {
        common::copy_dir(&weights().join(m), &dir.path().join("weights").join(m));
    }
    let run = |args: &[&str], stdin: Option<String>| {
        let mut c = Command::new(&alone)
            .args(args)
            .current_dir(dir.path())
            .env_clear()
            .stdin(if stdin.is_some() { Stdio::piped() } else { Stdio::null() })
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        if let Some(s) = stdin {
            c.stdin.take().unwrap().write_all(s.as_bytes()).unwrap();
        }
        let o = c.wait_with_output().unwrap();
        let (out, err) = (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned());
        assert!(o.status.success(), "{args:?}: {}\n{err}", o.status);
        assert_no_panic(&err);
        out
    };
    // demo: the bundled photographs, from inside the binary; same action as the test binary's.
    let demo: Value = serde_json::from_str(&run(&["demo", "--weights", "weights"], None)).unwrap();
    let o = Command::new(bin()).args(["demo", "--weights"]).arg(weights()).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want: Value = serde_json::from_slice(&o.stdout).unwrap();
    for key in ["action", "classes", "box", "goal_box", "stop"] {
        assert_eq!(demo[key], want[key], "demo {key}");
    }
    // step on view directories given on the command line.
    let (g, c) = (views("goal").display().to_string(), views("moved").display().to_string());
    let step: Value = serde_json::from_str(&run(&["step", "--weights", "weights", "--goal", &g, "--current", &c, "--prompt", "chair"], None)).unwrap();
    assert_eq!(step["action"], want["action"], "step = demo on the same photographs");
    // serve: base64 views, a bad request, shutdown.
    let reqs = [
        json!({"id": 1, "cmd": "set_goal", "views": b64_views("goal"), "prompt": "chair"}),
        json!({"id": 2, "cmd": "fly"}),
        json!({"id": 3, "cmd": "step", "views": b64_views("moved")}),
        json!({"id": 4, "cmd": "shutdown"}),
    ];
    let input: String = reqs.iter().map(|r| format!("{r}\n")).collect();
    let replies = assert_whole_replies(&run(&["serve", "--weights", "weights"], Some(input)));
    let ok: Vec<Value> = replies.iter().map(|r| r["ok"].clone()).collect();
    assert_eq!(ok, [json!(true), json!(false), json!(true), json!(true)], "{replies:?}");
    assert_eq!(replies[2]["action"], want["action"]);
    // infer: a decoder fixture, compared with the expected outputs.
    let case = common::fixture_root("decoder").join("p3_bf16");
    let out = dir.path().join("out.safetensors");
    run(
        &[
            "infer",
            "decoder",
            "--checkpoint",
            &case.join("checkpoint").display().to_string(),
            "--inputs",
            &case.join("inputs.safetensors").display().to_string(),
            "--output",
            &out.display().to_string(),
        ],
        None,
    );
    for (key, err) in common::compare_files(&out, &case.join("expected.safetensors")) {
        assert!(err <= 1e-4, "infer {key}: {err:e}");
    }
    // sim: the bundled scenes and their textures, from inside the binary.
    let render: Value = serde_json::from_str(&run(&["sim", "render", "--out", "render"], None)).unwrap();
    assert!(render["mask_pixels"].as_u64().unwrap() > 0, "{render}");
    assert!(dir.path().join("render").join("mask.png").is_file());
    run(&["sim", "rollout", "--scene", "builtin:lab", "--policy", "expert", "--starts", "1:30:0", "--tau-com", "25", "--out", "rollout"], None);
    assert!(dir.path().join("rollout").join("rollouts.json").is_file());
    // fetch: the hub client (HTTP, the cache, the checks) in the static binary, from a hub on
    // the loopback address.
    let hub = crate::fetch::FakeHub::start(crate::fetch::repos(), Default::default());
    run(&["fetch", "--endpoint", &hub.url, "--out", "fetched", "--only", "sam2,dinov2"], None);
    let fetched = dir.path().join("fetched");
    assert_eq!(std::fs::read(fetched.join("sam2/model.safetensors")).unwrap(), std::fs::read(weights().join("sam2/model.safetensors")).unwrap());
    assert!(fetched.join("dinov2/model.safetensors").is_file(), "shards merged");
}

/// A short soak: `tools/soak.py` drives the server through good and bad requests of every
/// kind the protocol has, then clients that die mid-request; every bad request gets an error
/// reply, the next good one is served, and no file descriptor leaks.
#[test]
fn soak_short() {
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    if Command::new(&python).arg("--version").output().is_err() {
        assert!(std::env::var_os("CI").is_none(), "python3 is required in CI");
        eprintln!("skipped: no {python}");
        return;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools").join("soak.py");
    let o = Command::new(&python)
        .arg(&script)
        .arg("--lastmeter")
        .arg(bin())
        .args(["--steps", "200", "--json"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "soak.py failed ({}):\n{stdout}\n{stderr}", o.status);
    let report: Value = serde_json::from_str(stdout.trim().lines().last().unwrap()).unwrap();
    assert_eq!(report["steps"], 200, "{report}");
    assert_eq!(report["failures"], json!([]), "{report}");
    assert!(report["bad_requests"].as_u64().unwrap() >= 20, "{report}");
    assert_eq!(report["bad_answered"], report["bad_requests"], "{report}");
    assert_eq!(report["served_after_bad"], report["bad_requests"], "{report}");
    assert!(report["bad_kinds"].as_u64().unwrap() >= 23, "every error kind: {report}");
    assert_eq!(report["fds_end"], report["fds_warm"], "fd growth: {report}");
    assert!(report["disconnects"].as_u64().unwrap() >= 2, "{report}");
}
