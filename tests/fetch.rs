//! `lastmeter fetch` against a hub on the loopback address: the three checkpoints come whole
//! (shards merged), an interrupted download continues where it stopped, what is in place is
//! kept, a damaged or missing file and an unreachable hub are one clear line, and the fetched
//! weights drive the demo's step exactly as the originals do.

use crate::common;

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use sha2::Digest;

const COMMIT: &str = "0123456789abcdef0123456789abcdef01234567";

/// The files of one repository.
pub type Files = BTreeMap<String, Vec<u8>>;

/// What the fake hub does wrong.
#[derive(Default, Clone)]
pub struct Faults {
    /// `repo/file`: its first download from byte 0 stops halfway (the connection closes).
    cut_once: Option<String>,
    /// `repo/file`: its body has one byte changed (the ETag keeps the true hash).
    corrupt: Option<String>,
}

/// A hub serving `repos` on 127.0.0.1, recording each request as `path range`.
pub struct FakeHub {
    pub url: String,
    log: Arc<Mutex<Vec<String>>>,
}

impl FakeHub {
    /// Serves `repos` until the test process ends.
    pub fn start(repos: BTreeMap<String, Files>, faults: Faults) -> FakeHub {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let log = Arc::new(Mutex::new(Vec::new()));
        let state = Arc::new((repos, Mutex::new(faults)));
        let l = log.clone();
        std::thread::spawn(move || {
            for stream in listener.incoming().flatten() {
                let (state, log) = (state.clone(), l.clone());
                std::thread::spawn(move || {
                    let _ = handle(stream, &state.0, &state.1, &log);
                });
            }
        });
        FakeHub { url, log }
    }

    /// The requests so far, and forgets them.
    fn take_log(&self) -> Vec<String> {
        std::mem::take(&mut *self.log.lock().unwrap())
    }
}

fn respond(s: &mut TcpStream, status: &str, headers: &[(String, String)], body: &[u8]) -> std::io::Result<()> {
    let mut head = format!("HTTP/1.1 {status}\r\nConnection: close\r\n");
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes())?;
    s.write_all(body)
}

fn handle(mut s: TcpStream, repos: &BTreeMap<String, Files>, faults: &Mutex<Faults>, log: &Mutex<Vec<String>>) -> std::io::Result<()> {
    let mut reader = BufReader::new(s.try_clone()?);
    let mut line = String::new();
    reader.read_line(&mut line)?;
    let path = line.split_whitespace().nth(1).unwrap_or("").to_string();
    let mut range = None;
    loop {
        let mut h = String::new();
        if reader.read_line(&mut h)? == 0 || h.trim().is_empty() {
            break;
        }
        if let Some((k, v)) = h.split_once(':')
            && k.eq_ignore_ascii_case("range")
        {
            range = Some(v.trim().trim_start_matches("bytes=").to_string());
        }
    }
    log.lock().unwrap().push(format!("{path} {}", range.clone().unwrap_or_default()));
    let not_found = |s: &mut TcpStream| respond(s, "404 Not Found", &[("Content-Length".into(), "0".into())], b"");
    if let Some(rest) = path.strip_prefix("/api/models/") {
        let Some((repo, rev)) = rest.split_once("/revision/") else { return not_found(&mut s) };
        let Some(files) = repos.get(repo).filter(|_| rev == "main" || rev == COMMIT) else { return not_found(&mut s) };
        let siblings: Vec<serde_json::Value> = files.keys().map(|f| serde_json::json!({ "rfilename": f })).collect();
        let body = serde_json::json!({ "sha": COMMIT, "siblings": siblings }).to_string();
        let headers = [("Content-Type".into(), "application/json".into()), ("Content-Length".into(), body.len().to_string())];
        return respond(&mut s, "200 OK", &headers, body.as_bytes());
    }
    // /ORG/NAME/resolve/REV/FILE
    let parts: Vec<&str> = path.trim_start_matches('/').splitn(5, '/').collect();
    let [org, name, "resolve", rev, file] = parts.as_slice() else { return not_found(&mut s) };
    let repo = format!("{org}/{name}");
    let Some(content) = repos.get(&repo).and_then(|f| f.get(*file)).filter(|_| *rev == "main" || *rev == COMMIT) else { return not_found(&mut s) };
    let key = format!("{repo}/{file}");
    let size = content.len();
    let (start, end) = match range.as_deref().and_then(|r| r.split_once('-')) {
        Some((a, b)) => (a.parse::<usize>().unwrap_or(0), b.parse::<usize>().map_or(size - 1, |b| b.min(size - 1))),
        None => (0, size - 1),
    };
    let etag = if file.ends_with(".safetensors") { format!("\"{}\"", hex(&sha2::Sha256::digest(content))) } else { format!("\"{}\"", &hex(&sha2::Sha256::digest(content))[..40]) };
    let mut body = content[start..=end].to_vec();
    let mut f = faults.lock().unwrap();
    if f.corrupt.as_deref() == Some(key.as_str()) && body.len() > 1 {
        let mid = body.len() / 2;
        body[mid] ^= 0x5a;
    }
    let cut = start == 0 && end > 0 && f.cut_once.as_deref() == Some(key.as_str());
    if cut {
        f.cut_once = None;
    }
    drop(f);
    let headers = [
        ("Content-Length".into(), body.len().to_string()),
        ("Content-Range".into(), format!("bytes {start}-{end}/{size}")),
        ("ETag".into(), etag),
        ("X-Repo-Commit".into(), COMMIT.into()),
    ];
    if cut {
        // Promise the whole body, send half of it, close.
        return respond(&mut s, "206 Partial Content", &headers, &body[..body.len() / 2]);
    }
    respond(&mut s, "206 Partial Content", &headers, &body)
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn e2e() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/e2e/weights")
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn gunzip(p: &Path) -> Vec<u8> {
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(std::fs::File::open(p).unwrap()).read_to_end(&mut out).unwrap();
    out
}

/// The test checkpoints as hub repositories: DINOv2 as two safetensors shards with their index,
/// OWLv2 with its tokenizer as the hub has it (plain vocab.json + merges.txt), SAM2 whole.
pub fn repos() -> BTreeMap<String, Files> {
    let w = e2e();
    let dinov2_bytes = read(&w.join("dinov2/model.safetensors"));
    let st = safetensors::SafeTensors::deserialize(&dinov2_bytes).unwrap();
    let mut names = st.names();
    names.sort();
    let half = names.len() / 2;
    let mut dinov2 = Files::new();
    let mut weight_map = serde_json::Map::new();
    for (i, chunk) in [&names[..half], &names[half..]].into_iter().enumerate() {
        let shard = format!("model-{:05}-of-00002.safetensors", i + 1);
        let views: Vec<(String, safetensors::tensor::TensorView)> = chunk.iter().map(|n| (n.to_string(), st.tensor(n).unwrap())).collect();
        for n in chunk {
            weight_map.insert(n.to_string(), shard.clone().into());
        }
        dinov2.insert(shard, safetensors::serialize(views, None).unwrap());
    }
    dinov2.insert("model.safetensors.index.json".into(), serde_json::json!({ "metadata": {}, "weight_map": weight_map }).to_string().into_bytes());
    dinov2.insert("config.json".into(), read(&w.join("dinov2/config.json")));
    dinov2.insert("README.md".into(), b"not taken".to_vec());
    let mut owlv2 = Files::new();
    for f in ["config.json", "model.safetensors", "tokenizer_config.json"] {
        owlv2.insert(f.into(), read(&w.join("owlv2").join(f)));
    }
    owlv2.insert("vocab.json".into(), gunzip(&w.join("owlv2/vocab.json.gz")));
    owlv2.insert("merges.txt".into(), gunzip(&w.join("owlv2/merges.txt.gz")));
    let mut sam2 = Files::new();
    for f in ["config.json", "model.safetensors"] {
        sam2.insert(f.into(), read(&w.join("sam2").join(f)));
    }
    BTreeMap::from([
        ("facebook/dinov2-with-registers-large".to_string(), dinov2),
        ("google/owlv2-base-patch16-ensemble".to_string(), owlv2),
        ("facebook/sam2.1-hiera-large".to_string(), sam2),
    ])
}

/// Runs `lastmeter ARGS` with no proxy in the way; (success, stdout, stderr), never a panic.
fn lastmeter(args: &[&str]) -> (bool, String, String) {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter"));
    for v in ["HTTP_PROXY", "http_proxy", "HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy", "HF_ENDPOINT", "HF_TOKEN"] {
        c.env_remove(v);
    }
    let o = c.args(args).output().unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned());
    assert!(!err.contains("panicked"), "panic: {err}");
    (o.status.success(), out, err)
}

fn fetch(hub: &str, out: &Path, extra: &[&str]) -> (bool, String, String) {
    let mut args = vec!["fetch", "--endpoint", hub, "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    lastmeter(args.as_slice())
}

/// The one error line of stderr (progress notes, `lastmeter fetch: ...`, aside).
fn one_line(err: &str) -> &str {
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty() && !l.starts_with("lastmeter fetch:")).collect();
    assert_eq!(lines.len(), 1, "one line expected: {err}");
    lines[0]
}

/// Entries of `dir` (not recursive), sorted.
fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    v.sort();
    v
}

#[test]
fn fetch_resumes_keeps_and_drives_a_step() {
    let hub = FakeHub::start(repos(), Faults { cut_once: Some("facebook/sam2.1-hiera-large/model.safetensors".into()), ..Faults::default() });
    let tmp = common::tempdir();
    let w = tmp.path().join("weights");

    // The SAM2 weights stop halfway: the run fails naming them, the two complete checkpoints stay.
    let (ok, _, err) = fetch(&hub.url, &w, &["--retries", "0"]);
    assert!(!ok);
    let line = one_line(&err);
    assert!(line.contains("sam2") && line.contains("model.safetensors"), "{line}");
    assert_eq!(entries(&w), [".cache", "dinov2", "owlv2"]);
    hub.take_log();

    // The next run asks only for what is missing, and continues the cut download.
    let (ok, out, err) = fetch(&hub.url, &w, &[]);
    assert!(ok, "{err}");
    let log = hub.take_log();
    assert!(log.iter().all(|r| r.contains("sam2")), "only SAM2 is asked for: {log:?}");
    let sam2_size = read(&e2e().join("sam2/model.safetensors")).len();
    let resumed: Vec<&String> = log.iter().filter(|r| r.contains("/resolve/") && r.contains("model.safetensors") && !r.ends_with(" 0-0")).collect();
    assert_eq!(resumed.len(), 1, "{log:?}");
    let from: usize = resumed[0].rsplit(' ').next().unwrap().trim_end_matches('-').parse().unwrap();
    assert!(from > 0 && from < sam2_size, "resumed from byte {from} of {sam2_size}: {log:?}");
    let status: Vec<String> = out.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["status"].as_str().unwrap().to_string()).collect();
    assert_eq!(status, ["in place", "in place", "fetched"]);

    // Whole and in place: nothing half-made left, the cache emptied, the files as published.
    assert_eq!(entries(&w), [".cache", "dinov2", "owlv2", "sam2"]);
    assert!(entries(&w.join(".cache")).is_empty(), "{:?}", entries(&w.join(".cache")));
    assert_eq!(entries(&w.join("dinov2")), ["config.json", "model.safetensors"]);
    assert_eq!(entries(&w.join("owlv2")), ["config.json", "merges.txt", "model.safetensors", "tokenizer_config.json", "vocab.json"]);
    assert_eq!(read(&w.join("sam2/model.safetensors")), read(&e2e().join("sam2/model.safetensors")));
    assert_eq!(read(&w.join("owlv2/vocab.json")), gunzip(&e2e().join("owlv2/vocab.json.gz")));
    let (merged, original) = (read(&w.join("dinov2/model.safetensors")), read(&e2e().join("dinov2/model.safetensors")));
    let (merged, original) = (safetensors::SafeTensors::deserialize(&merged).unwrap(), safetensors::SafeTensors::deserialize(&original).unwrap());
    assert_eq!(merged.len(), original.len());
    for (name, t) in original.tensors() {
        let m = merged.tensor(&name).unwrap();
        assert_eq!((m.dtype(), m.shape(), m.data()), (t.dtype(), t.shape(), t.data()), "{name}");
    }

    // A third run downloads nothing.
    let (ok, _, err) = fetch(&hub.url, &w, &[]);
    assert!(ok, "{err}");
    assert!(hub.take_log().is_empty());

    // With the test decoder beside them, the fetched weights give the originals' step (the
    // bundled views, prompt "chair").
    common::copy_dir(&e2e().join("decoder"), &w.join("decoder"));
    let step = |weights: &Path| {
        let (ok, out, err) = lastmeter(&["demo", "--weights", weights.to_str().unwrap()]);
        assert!(ok, "{err}");
        let mut v: serde_json::Value = serde_json::from_str(&out).unwrap();
        for k in ["timings_ms", "weights"] {
            v.as_object_mut().unwrap().remove(k);
        }
        v
    };
    assert_eq!(step(&w), step(&e2e()));
}

#[test]
fn fetch_refuses_what_it_cannot_honestly_use() {
    let tmp = common::tempdir();

    // Nothing listens: one line, and no weights directory made half.
    let closed = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", closed.local_addr().unwrap());
    drop(closed);
    let w = tmp.path().join("unreachable");
    let (ok, _, err) = fetch(&url, &w, &["--only", "sam2", "--retries", "0"]);
    assert!(!ok);
    assert!(one_line(&err).contains("cannot reach"), "{err}");
    assert!(!w.exists(), "nothing made");

    // A repository the hub does not have.
    let mut partial = repos();
    partial.remove("google/owlv2-base-patch16-ensemble");
    let hub = FakeHub::start(partial, Faults::default());
    let (ok, _, err) = fetch(&hub.url, &tmp.path().join("missing"), &["--only", "owlv2"]);
    assert!(!ok);
    let line = one_line(&err);
    assert!(line.contains("google/owlv2-base-patch16-ensemble") && line.contains("not found"), "{line}");

    // A damaged download: named, removed, nothing put in place.
    let hub = FakeHub::start(repos(), Faults { corrupt: Some("facebook/sam2.1-hiera-large/model.safetensors".into()), ..Faults::default() });
    let w = tmp.path().join("damaged");
    let (ok, _, err) = fetch(&hub.url, &w, &["--only", "sam2"]);
    assert!(!ok);
    let line = one_line(&err);
    assert!(line.contains("model.safetensors came damaged") && line.contains("SHA-256"), "{line}");
    assert_eq!(entries(&w), [".cache"]);

    // An incomplete checkpoint already there is not overwritten unasked.
    let w = tmp.path().join("incomplete");
    std::fs::create_dir_all(w.join("sam2")).unwrap();
    std::fs::write(w.join("sam2/config.json"), b"{\"model_type\": \"sam2\"}").unwrap();
    let (ok, _, err) = fetch(&hub.url, &w, &["--only", "sam2"]);
    assert!(!ok);
    assert!(one_line(&err).contains("not a complete checkpoint") && err.contains("--force"), "{err}");
    assert_eq!(entries(&w.join("sam2")), ["config.json"]);

    // The decoder: imported once, kept when the same, another one only with --force.
    let pth = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/decoder/pth");
    let w = tmp.path().join("decoder");
    let only_decoder = |p: &str, extra: &[&str]| {
        let pth = pth.join(p);
        let mut args = vec!["--only", "decoder", "--decoder-pth", pth.to_str().unwrap()];
        args.extend_from_slice(extra);
        fetch(&hub.url, &w, &args)
    };
    let (ok, out, err) = only_decoder("decoder.pth", &[]);
    assert!(ok && out.contains("\"imported\""), "{err}");
    let first = read(&w.join("decoder/model.safetensors"));
    let (ok, out, _) = only_decoder("decoder.pth", &[]);
    assert!(ok && out.contains("\"in place\""));
    let (ok, _, err) = only_decoder("f16.pth", &[]);
    assert!(!ok && one_line(&err).contains("holds another decoder"), "{err}");
    assert_eq!(read(&w.join("decoder/model.safetensors")), first);
    let (ok, _, err) = only_decoder("f16.pth", &["--force"]);
    assert!(ok, "{err}");
    assert_ne!(read(&w.join("decoder/model.safetensors")), first);
    assert_eq!(entries(&w), ["decoder"]);
    let (ok, _, err) = fetch(&hub.url, &w, &["--only", "decoder"]);
    assert!(!ok && one_line(&err).contains("--decoder-pth"), "{err}");
    let pth = pth.join("decoder.pth");
    let (ok, _, err) = fetch(&hub.url, &w, &["--only", "sam2", "--decoder-pth", pth.to_str().unwrap()]);
    assert!(!ok && one_line(&err).contains("leaves the decoder out"), "{err}");
}
