//! `lastmeter fetch`: the three hub checkpoints into `WEIGHTS/{dinov2,owlv2,sam2}` and a decoder
//! trained by the PyTorch reference (`--decoder-pth`) into `WEIGHTS/decoder`, so that a robot
//! sets itself up with the binary alone (docs/DEPLOY.md, "Weights").
//!
//! Downloads go through the `hf-hub` crate's blocking client against `--endpoint` (`HF_ENDPOINT`,
//! the hub by default), into a cache inside the output (`WEIGHTS/.cache`, the hub's layout):
//! an interrupted download leaves its `.part` file there and the next run continues it with a
//! range request. Every file is checked against what the hub says of it (its size, and the
//! SHA-256 that is a large file's ETag). A checkpoint is then assembled aside
//! (`WEIGHTS/.NAME.partial`), its weights made one `model.safetensors` (shards merged, a
//! `pytorch_model.bin` converted, tensors and names unchanged), checked as
//! `tools/fetch_weights.py` checks it, and renamed into place: whole or not at all. A checkpoint
//! already in place is kept (`--force` fetches it again); one that is there but incomplete is
//! an error, never overwritten unasked.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use hf_hub::api::sync::{Api, ApiBuilder, ApiError, ApiRepo};
use hf_hub::{Cache, Repo, RepoType};
use serde_json::{Value, json};

use crate::error::{Error, Result};

/// A checkpoint of the hub that the pipeline loads.
pub struct HubModel {
    /// The directory under WEIGHTS, and the name `--only` takes.
    pub name: &'static str,
    /// The hub repository.
    pub repo: &'static str,
    /// The `model_type`s its `config.json` may have (the hub's SAM2.1 checkpoints are `sam2_video`).
    pub model_types: &'static [&'static str],
    /// Further files taken when the repository has them (processor and tokenizer files).
    pub extras: &'static [&'static str],
}

/// The three hub checkpoints of the pipeline (docs/DESIGN.md, "Interfaces").
pub const HUB_MODELS: [HubModel; 3] = [
    HubModel { name: "dinov2", repo: "facebook/dinov2-with-registers-large", model_types: &["dinov2_with_registers"], extras: &["preprocessor_config.json"] },
    HubModel {
        name: "owlv2",
        repo: "google/owlv2-base-patch16-ensemble",
        model_types: &["owlv2"],
        extras: &[
            "preprocessor_config.json",
            "processor_config.json",
            "tokenizer.json",
            "vocab.json",
            "merges.txt",
            "tokenizer_config.json",
            "special_tokens_map.json",
            "added_tokens.json",
        ],
    },
    HubModel { name: "sam2", repo: "facebook/sam2.1-hiera-large", model_types: &["sam2_video", "sam2"], extras: &["preprocessor_config.json", "processor_config.json"] },
];

/// The hub's default address.
pub const HUB: &str = "https://huggingface.co";

/// What `lastmeter fetch` is asked for.
#[derive(Debug, Clone)]
pub struct FetchOptions {
    /// The weights directory (created when missing).
    pub out: PathBuf,
    /// The hub checkpoints to fetch, by name (`dinov2`, `owlv2`, `sam2`).
    pub models: Vec<String>,
    /// A branch, tag or commit of every selected repository (`main` when none).
    pub revision: Option<String>,
    /// The hub or a mirror.
    pub endpoint: String,
    /// A token for gated repositories.
    pub token: Option<String>,
    /// Retries of an interrupted download within one run (each continues where the last stopped).
    pub retries: usize,
    /// Only list what would come.
    pub dry_run: bool,
    /// Fetch again what is already in place.
    pub force: bool,
}

/// How the weights of a repository come.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum WeightsKind {
    Safetensors,
    ShardedSafetensors,
    Bin,
    ShardedBin,
}

/// The files to download for `m` out of a repository's file list, and how its weights come.
fn plan(m: &HubModel, files: &[String]) -> Result<(Vec<String>, WeightsKind)> {
    let has = |f: &str| files.iter().any(|x| x == f);
    let shards = |prefix: &str, ext: &str| {
        let mut v: Vec<String> = files.iter().filter(|f| f.starts_with(prefix) && f.ends_with(ext)).cloned().collect();
        v.sort();
        v
    };
    let (kind, weights) = if has("model.safetensors") {
        (Some(WeightsKind::Safetensors), vec!["model.safetensors".to_string()])
    } else if has("model.safetensors.index.json") {
        (Some(WeightsKind::ShardedSafetensors), [vec!["model.safetensors.index.json".to_string()], shards("model-", ".safetensors")].concat())
    } else if has("pytorch_model.bin") {
        (Some(WeightsKind::Bin), vec!["pytorch_model.bin".to_string()])
    } else if has("pytorch_model.bin.index.json") {
        (Some(WeightsKind::ShardedBin), [vec!["pytorch_model.bin.index.json".to_string()], shards("pytorch_model-", ".bin")].concat())
    } else {
        (None, vec![])
    };
    let mut listed: Vec<&str> = files.iter().map(String::as_str).collect();
    listed.sort_unstable();
    let found = if listed.is_empty() { "no files".to_string() } else { listed.join(", ") };
    let Some(kind) = kind.filter(|_| has("config.json")) else {
        let originals: Vec<&str> = listed.iter().copied().filter(|f| f.ends_with(".pt") || f.ends_with(".pth") || f.ends_with(".ckpt")).collect();
        if !originals.is_empty() {
            return Err(Error::Input(format!(
                "{}: the repository holds only original checkpoints ({}), no transformers config.json + model.safetensors \
                 (it has: {found}); lastmeter loads transformers checkpoints: convert with transformers' \
                 convert_sam2_to_hf.py, or pass a --revision that has them",
                m.repo,
                originals.join(", ")
            )));
        }
        let missing = if kind.is_some() { "config.json" } else { "model.safetensors or pytorch_model.bin" };
        return Err(Error::Input(format!("{}: no {missing} in the repository (it has: {found})", m.repo)));
    };
    if m.name == "owlv2" && !has("tokenizer.json") && !(has("vocab.json") && has("merges.txt")) {
        return Err(Error::Input(format!("{}: no tokenizer (tokenizer.json, or vocab.json + merges.txt) in the repository (it has: {found})", m.repo)));
    }
    let mut take = vec!["config.json".to_string()];
    take.extend(weights);
    take.extend(m.extras.iter().filter(|f| has(f)).map(|f| f.to_string()));
    Ok((take, kind))
}

/// One line for an error of the hub client, naming the repository and what failed.
fn hub_error(repo: &str, what: &str, endpoint: &str, e: ApiError) -> Error {
    let hint = match &e {
        ApiError::RequestError(inner) => match inner.as_ref() {
            ureq::Error::StatusCode(401 | 403) => format!("access refused at {endpoint}: a gated repository needs HF_TOKEN or --token"),
            ureq::Error::StatusCode(404) => format!("not found at {endpoint}: check the repository and --revision"),
            ureq::Error::StatusCode(code) => format!("{endpoint} answered HTTP {code}"),
            ureq::Error::Io(_) | ureq::Error::ConnectionFailed | ureq::Error::HostNotFound | ureq::Error::Timeout(_) => {
                format!("cannot reach {endpoint} ({inner}): needs internet, or HF_ENDPOINT / --endpoint set to a mirror")
            }
            other => other.to_string(),
        },
        ApiError::IoError(inner) if what.starts_with("downloading") => {
            format!("the transfer stopped ({inner}); run `lastmeter fetch` again to continue where it stopped")
        }
        ApiError::LockAcquisition(p) => format!("{} is locked: another `lastmeter fetch` is downloading it", p.display()),
        other => other.to_string(),
    };
    Error::Input(format!("{repo}: {what} failed: {hint}"))
}

/// What the hub says of one file.
struct Remote {
    size: u64,
    /// The content's SHA-256 when the ETag is one (large files); small files carry a git hash.
    sha256: Option<String>,
}

/// Downloads `file` of `repo` (continuing an earlier partial download) and checks it against the
/// hub's size and hash; returns its path in the cache.
fn download(api: &Api, repo: &ApiRepo, name: &str, file: &str, endpoint: &str) -> Result<PathBuf> {
    let url = repo.url(file);
    let meta = api.metadata(&url).map_err(|e| hub_error(name, &format!("asking for {file}"), endpoint, e))?;
    let etag = meta.etag().trim_matches('"').to_ascii_lowercase();
    let remote = Remote { size: meta.size() as u64, sha256: (etag.len() == 64 && etag.bytes().all(|b| b.is_ascii_hexdigit())).then_some(etag) };
    let path = repo.download(file).map_err(|e| hub_error(name, &format!("downloading {file}"), endpoint, e))?;
    let blob = std::fs::canonicalize(&path).map_err(|e| Error::io(&path, e))?;
    let size = std::fs::metadata(&blob).map_err(|e| Error::io(&blob, e))?.len();
    let bad = |found: String| {
        // A wrong blob would be taken again by the next run's cache lookup: remove it.
        let _ = std::fs::remove_file(&blob);
        Error::Input(format!("{name}: {file} came damaged from {endpoint}: {found}; removed, run again to download it anew"))
    };
    if size < remote.size {
        // Cut short without an error from the connection: kept as the partial download it is,
        // where the next run continues it.
        let part = blob.with_extension("part");
        std::fs::rename(&blob, &part).map_err(|e| Error::io(&part, e))?;
        return Err(Error::Input(format!(
            "{name}: downloading {file} stopped after {size} of {} bytes; run `lastmeter fetch` again to continue where it stopped",
            remote.size
        )));
    }
    if size != remote.size {
        return Err(bad(format!("{size} bytes, the hub says {}", remote.size)));
    }
    if let Some(expected) = &remote.sha256 {
        let got = crate::output::file_sha256(&blob)?;
        if &got != expected {
            return Err(bad(format!("SHA-256 {got}, the hub says {expected}")));
        }
    }
    Ok(blob)
}

/// Puts `src` at `dst`: a hard link when both lie on one file system, else a copy.
fn link_or_copy(src: &Path, dst: &Path) -> Result<()> {
    if std::fs::hard_link(src, dst).is_ok() {
        return Ok(());
    }
    std::fs::copy(src, dst).map(|_| ()).map_err(|e| Error::io(dst, e))
}

/// The bytes of `path` memory-mapped (a 1 GB checkpoint is not read into memory).
fn map(path: &Path) -> Result<memmap2::Mmap> {
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // SAFETY: the file is a download this process owns inside WEIGHTS; nothing truncates it while mapped.
    unsafe { memmap2::Mmap::map(&f) }.map_err(|e| Error::io(path, e))
}

/// One tensor to write: name, dtype, shape, little-endian bytes.
type RawTensor<'a> = (String, safetensors::Dtype, Vec<usize>, Cow<'a, [u8]>);

/// Writes the tensors of several safetensors shards or torch state dicts (`(file name, path)`:
/// the name says which) into one `model.safetensors` at `target`, names and dtypes unchanged.
fn merge_weights(sources: &[(String, PathBuf)], target: &Path) -> Result<usize> {
    let maps: Vec<memmap2::Mmap> = sources.iter().map(|(_, p)| map(p)).collect::<Result<_>>()?;
    let mut tensors: Vec<RawTensor> = Vec::new();
    for ((file, path), bytes) in sources.iter().zip(&maps) {
        let part: Vec<RawTensor> = if file.ends_with(".safetensors") {
            let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| Error::Safetensors { path: path.clone(), message: e.to_string() })?;
            st.tensors().into_iter().map(|(k, v)| (k, v.dtype(), v.shape().to_vec(), Cow::Borrowed(v.data()))).collect()
        } else {
            crate::train::torch_pt::parse_state_dict(path, bytes)?
                .into_iter()
                .map(|(k, t)| {
                    let dtype = match t.dtype {
                        crate::train::torch_pt::PtDType::F32 => safetensors::Dtype::F32,
                        crate::train::torch_pt::PtDType::F16 => safetensors::Dtype::F16,
                        crate::train::torch_pt::PtDType::BF16 => safetensors::Dtype::BF16,
                        crate::train::torch_pt::PtDType::F64 => safetensors::Dtype::F64,
                        crate::train::torch_pt::PtDType::I64 => safetensors::Dtype::I64,
                        crate::train::torch_pt::PtDType::I32 => safetensors::Dtype::I32,
                    };
                    let data = t.row_major_bytes(bytes);
                    (k, dtype, t.shape, data)
                })
                .collect()
        };
        for (k, ..) in &part {
            if tensors.iter().any(|(n, ..)| n == k) {
                return Err(Error::Input(format!("{file}: tensor `{k}` is also in another shard")));
            }
        }
        tensors.extend(part);
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(k, dtype, shape, data)| {
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), data)
                .map(|v| (k.clone(), v))
                .map_err(|e| Error::Safetensors { path: target.to_path_buf(), message: format!("`{k}`: {e}") })
        })
        .collect::<Result<_>>()?;
    let n = views.len();
    let metadata = Some(std::collections::HashMap::from([("format".to_string(), "pt".to_string())]));
    safetensors::serialize_to_file(views, metadata, target).map_err(|e| Error::Safetensors { path: target.to_path_buf(), message: e.to_string() })?;
    Ok(n)
}

/// Checks a checkpoint directory as `tools/fetch_weights.py` does: `config.json` (the expected
/// `model_type`, or the decoder's integer fields), OWLv2's tokenizer, and a `model.safetensors`
/// whose header describes the whole file. Returns a summary (tensor count, dtypes, bytes).
pub fn verify(name: &str, dir: &Path) -> Result<Value> {
    let config_path = dir.join("config.json");
    let weights = dir.join("model.safetensors");
    for p in [&config_path, &weights] {
        if !p.is_file() {
            return Err(Error::Input(format!("{name}: {} is missing", p.display())));
        }
    }
    let text = std::fs::read_to_string(&config_path).map_err(|e| Error::io(&config_path, e))?;
    let config: Value = serde_json::from_str(&text).map_err(|e| Error::Input(format!("{}: not JSON: {e}", config_path.display())))?;
    match HUB_MODELS.iter().find(|m| m.name == name) {
        Some(m) if !config.get("model_type").and_then(Value::as_str).is_some_and(|t| m.model_types.contains(&t)) => {
            let expected = m.model_types.iter().map(|t| format!("\"{t}\"")).collect::<Vec<_>>().join(" or ");
            return Err(Error::Input(format!("{}: model_type {}, expected {expected}", config_path.display(), config.get("model_type").unwrap_or(&Value::Null))));
        }
        Some(_) => {}
        None => {
            let missing: Vec<&str> = ["embed_dim", "pool_size", "box_hidden", "hidden"].into_iter().filter(|k| !config.get(k).is_some_and(Value::is_u64)).collect();
            if !missing.is_empty() {
                return Err(Error::Input(format!("{}: missing integer fields {}", config_path.display(), missing.join(", "))));
            }
        }
    }
    if name == "owlv2" && !dir.join("tokenizer.json").is_file() && !(dir.join("vocab.json").is_file() && dir.join("merges.txt").is_file()) {
        return Err(Error::Input(format!("{name}: {} has no tokenizer (tokenizer.json, or vocab.json + merges.txt)", dir.display())));
    }
    let bytes = map(&weights)?;
    let (header_len, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| Error::Safetensors { path: weights.clone(), message: e.to_string() })?;
    let end = header.tensors().values().map(|t| t.data_offsets.1).max().unwrap_or(0);
    if 8 + header_len + end != bytes.len() {
        return Err(Error::Input(format!("{}: truncated or padded: the header describes {} bytes, the file has {}", weights.display(), 8 + header_len + end, bytes.len())));
    }
    let mut dtypes: Vec<String> = header.tensors().values().map(|t| format!("{:?}", t.dtype)).collect();
    dtypes.sort();
    dtypes.dedup();
    let total: u64 = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.filter_map(|e| e.ok()?.metadata().ok()).filter(|m| m.is_file()).map(|m| m.len()).sum();
    Ok(json!({"dir": dir.display().to_string(), "tensors": header.tensors().len(), "dtypes": dtypes, "bytes": total}))
}

/// Fetches `m` into `opts.out/m.name`; returns what was done, as JSON.
fn fetch_one(api: &Api, m: &HubModel, opts: &FetchOptions) -> Result<Value> {
    let dir = opts.out.join(m.name);
    if dir.exists() && !opts.force {
        return match verify(m.name, &dir) {
            Ok(summary) => Ok(json!({"name": m.name, "repo": m.repo, "status": "in place", "checkpoint": summary})),
            Err(e) => Err(Error::Input(format!("{} is there but is not a complete checkpoint ({e}); --force replaces it", dir.display()))),
        };
    }
    let revision = opts.revision.clone().unwrap_or_else(|| "main".into());
    let listing = api.repo(Repo::with_revision(m.repo.into(), RepoType::Model, revision.clone()));
    let info = listing.info().map_err(|e| hub_error(m.repo, "listing the files", &opts.endpoint, e))?;
    let files: Vec<String> = info.siblings.into_iter().map(|s| s.rfilename).collect();
    let (take, kind) = plan(m, &files)?;
    let mut done = json!({"name": m.name, "repo": m.repo, "revision": revision, "commit": info.sha, "files": take, "weights": format!("{kind:?}")});
    if opts.dry_run {
        done["status"] = "would fetch".into();
        return Ok(done);
    }
    // Every file from the one commit the listing named, even if the branch moves meanwhile.
    let repo = api.repo(Repo::with_revision(m.repo.into(), RepoType::Model, info.sha.clone()));
    let blobs: Vec<(String, PathBuf)> = take.iter().map(|f| Ok((f.clone(), download(api, &repo, m.name, f, &opts.endpoint)?))).collect::<Result<_>>()?;

    let partial = opts.out.join(format!(".{}.partial", m.name));
    let assembled = (|| -> Result<Value> {
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(|e| Error::io(&partial, e))?;
        }
        std::fs::create_dir_all(&partial).map_err(|e| Error::io(&partial, e))?;
        let is_weights = |f: &str| f.ends_with(".safetensors") || f.ends_with(".bin") || f.ends_with(".index.json");
        for (f, blob) in &blobs {
            if kind == WeightsKind::Safetensors || !is_weights(f) {
                link_or_copy(blob, &partial.join(f))?;
            }
        }
        if kind != WeightsKind::Safetensors {
            let sources: Vec<(String, PathBuf)> = blobs.iter().filter(|(f, _)| !f.ends_with(".index.json") && is_weights(f)).cloned().collect();
            let n = merge_weights(&sources, &partial.join("model.safetensors"))?;
            eprintln!("lastmeter fetch: {}: {kind:?} weights ({} files) -> model.safetensors ({n} tensors)", m.name, sources.len());
        }
        verify(m.name, &partial)
    })();
    let summary = match assembled {
        Ok(s) => s,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&partial);
            return Err(e);
        }
    };
    crate::output::replace_dir(&partial, &dir)?;
    // The downloads are in place (linked or copied): the cache's copy is no longer needed.
    let _ = std::fs::remove_dir_all(cache_dir(&opts.out).join(Repo::model(m.repo.into()).folder_name()));
    done["status"] = "fetched".into();
    done["checkpoint"] = summary;
    done["checkpoint"]["dir"] = dir.display().to_string().into();
    Ok(done)
}

/// Where downloads wait until their checkpoint is complete.
fn cache_dir(out: &Path) -> PathBuf {
    out.join(".cache")
}

/// `lastmeter fetch`: every selected hub checkpoint, in the order of [`HUB_MODELS`]; `done` gets
/// one JSON object per checkpoint as soon as it is in place.
pub fn fetch(opts: &FetchOptions, mut done: impl FnMut(Value)) -> Result<()> {
    let unknown: Vec<&String> = opts.models.iter().filter(|n| !HUB_MODELS.iter().any(|m| &m.name == n)).collect();
    if let Some(n) = unknown.first() {
        return Err(Error::Input(format!("fetch: no hub checkpoint named {n:?} (dinov2, owlv2, sam2)")));
    }
    if opts.out.exists() && !opts.out.is_dir() {
        return Err(Error::Input(format!("--out {} is a file, not a weights directory", opts.out.display())));
    }
    if opts.models.is_empty() {
        return Ok(());
    }
    let api = ApiBuilder::from_cache(Cache::new(cache_dir(&opts.out)))
        .with_endpoint(opts.endpoint.trim_end_matches('/').to_string())
        .with_token(opts.token.clone().filter(|t| !t.is_empty()))
        .with_retries(opts.retries)
        .with_progress(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_user_agent("lastmeter", env!("CARGO_PKG_VERSION"))
        .build()
        .map_err(|e| Error::Input(format!("fetch: cannot set up the hub client: {e}")))?;
    for m in HUB_MODELS.iter().filter(|m| opts.models.iter().any(|n| n == m.name)) {
        done(fetch_one(&api, m, opts)?);
    }
    Ok(())
}

/// `fetch --decoder-pth`: a reference decoder into `out/decoder`, converted aside and renamed into
/// place. The same decoder already there is kept; another one is replaced only with `force`.
pub fn import_decoder(pth: &Path, out: &Path, embed_dim: usize, dry_run: bool, force: bool) -> Result<Value> {
    let dir = out.join("decoder");
    let mut done = json!({"name": "decoder", "pth": pth.display().to_string(), "embed_dim": embed_dim});
    if dry_run {
        if !pth.is_file() {
            return Err(Error::Input(format!("--decoder-pth {}: no such file", pth.display())));
        }
        done["status"] = "would import".into();
        return Ok(done);
    }
    crate::output::check_apart("--out", out, &[("--decoder-pth", pth)])?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let partial = out.join(".decoder.partial");
    let _ = std::fs::remove_dir_all(&partial);
    let imported = crate::train::import::import_decoder(pth, &partial, embed_dim, true).inspect_err(|_| {
        let _ = std::fs::remove_dir_all(&partial);
    })?;
    let same = |f: &str| std::fs::read(partial.join(f)).ok().is_some_and(|a| std::fs::read(dir.join(f)).ok().as_ref() == Some(&a));
    if dir.exists() && !force {
        let kept = same("config.json") && same("model.safetensors");
        let _ = std::fs::remove_dir_all(&partial);
        if !kept {
            return Err(Error::Input(format!("{} holds another decoder than {}; --force replaces it", dir.display(), pth.display())));
        }
        done["status"] = "in place".into();
    } else {
        crate::output::replace_dir(&partial, &dir)?;
        done["status"] = "imported".into();
    }
    if !imported.ignored.is_empty() {
        done["ignored_keys"] = imported.ignored.len().into();
    }
    done["checkpoint"] = verify("decoder", &dir)?;
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn plans_follow_what_the_repository_holds() {
        let owl = &HUB_MODELS[1];
        let (take, kind) = plan(owl, &names(&["config.json", "model.safetensors", "pytorch_model.bin", "vocab.json", "merges.txt", "README.md"])).unwrap();
        assert_eq!(kind, WeightsKind::Safetensors);
        assert_eq!(take, names(&["config.json", "model.safetensors", "vocab.json", "merges.txt"]));
        let dino = &HUB_MODELS[0];
        let (take, kind) = plan(dino, &names(&["config.json", "model-00002-of-00002.safetensors", "model.safetensors.index.json", "model-00001-of-00002.safetensors"])).unwrap();
        assert_eq!(kind, WeightsKind::ShardedSafetensors);
        assert_eq!(take[1..], names(&["model.safetensors.index.json", "model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]));
        let e = plan(&HUB_MODELS[2], &names(&["sam2.1_hiera_large.pt", "README.md"])).unwrap_err().to_string();
        assert!(e.contains("only original checkpoints (sam2.1_hiera_large.pt)"), "{e}");
        let e = plan(owl, &names(&["config.json", "model.safetensors"])).unwrap_err().to_string();
        assert!(e.contains("no tokenizer"), "{e}");
        let e = plan(dino, &names(&["model.safetensors"])).unwrap_err().to_string();
        assert!(e.contains("no config.json"), "{e}");
    }

    #[test]
    fn a_state_dict_becomes_safetensors_unchanged() {
        let pth = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/decoder/pth/wrapped.pth");
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("model.safetensors");
        let n = merge_weights(&[("pytorch_model.bin".into(), pth.clone())], &target).unwrap();
        let bytes = std::fs::read(&pth).unwrap();
        let sd = crate::train::torch_pt::parse_state_dict(&pth, &bytes).unwrap();
        assert_eq!(n, sd.len());
        let out = std::fs::read(&target).unwrap();
        let st = safetensors::SafeTensors::deserialize(&out).unwrap();
        for (k, t) in &sd {
            let v = st.tensor(k).unwrap();
            assert_eq!(v.shape(), t.shape.as_slice(), "{k}");
            let got: Vec<f32> = v.data().chunks(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
            assert_eq!(got, t.to_f32(&bytes), "{k}");
        }
        // Shards that repeat a tensor are refused, naming it.
        let shard = ("model-00001-of-00002.safetensors".to_string(), target.clone());
        let e = merge_weights(&[shard.clone(), shard], &dir.path().join("twice.safetensors")).unwrap_err().to_string();
        assert!(e.contains("also in another shard"), "{e}");
    }
}
