//! Where results go, so that nothing is lost: files appear whole or not at all, an output never
//! lands on or inside an input, an earlier result is replaced only when asked (`--force`), and a
//! resumable output records what produced it (settings and the content of every input), so that a
//! resume with other inputs is an error naming what changed, never a silent mix.
//!
//! A leaf: it knows files and JSON, nothing of the models or the commands.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

use serde_json::{Value, json};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};

/// The temporary name `path` is written under before the rename; hidden, with the process id, so
/// that two processes never share one and a listing of the directory shows it for what it is.
fn temporary(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

/// Writes `bytes` to `path` whole or not at all: to a temporary name next to it, then renamed.
/// A failed write removes the temporary file, so a retry finds nothing in its way.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temporary(path);
    if let Err(e) = std::fs::write(&tmp, bytes) {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(&tmp, e));
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Writes an image as PNG, whole or not at all.
pub fn write_png(path: &Path, pixels: &[u8], width: u32, height: u32, color: image::ExtendedColorType) -> Result<()> {
    let mut bytes = Vec::new();
    image::ImageEncoder::write_image(image::codecs::png::PngEncoder::new(&mut bytes), pixels, width, height, color)
        .map_err(|e| Error::Input(format!("{}: cannot encode the PNG: {e}", path.display())))?;
    write_atomic(path, &bytes)
}

/// `path` made absolute and free of `.`/`..` and symbolic links as far as it exists (the rest is
/// appended as written), so that two spellings of one place compare equal.
fn resolved(path: &Path) -> PathBuf {
    let absolute = if path.is_absolute() { path.to_path_buf() } else { std::env::current_dir().map(|d| d.join(path)).unwrap_or_else(|_| path.to_path_buf()) };
    let mut lexical = PathBuf::new();
    for c in absolute.components() {
        match c {
            Component::ParentDir => {
                lexical.pop();
            }
            Component::CurDir => {}
            c => lexical.push(c),
        }
    }
    // The deepest existing ancestor, canonicalised (links resolved), then the missing rest.
    let mut base = lexical.clone();
    let mut rest = Vec::new();
    loop {
        if let Ok(c) = base.canonicalize() {
            return rest.iter().rev().fold(c, |p, n: &std::ffi::OsString| p.join(n));
        }
        match (base.file_name().map(|n| n.to_owned()), base.parent().map(Path::to_path_buf)) {
            (Some(name), Some(parent)) => {
                rest.push(name);
                base = parent;
            }
            _ => return lexical,
        }
    }
}

/// Refuses an output (`flag`, e.g. `--out`) that is one of the `inputs` (each `(what, path)`),
/// lies inside one, or holds one: writing there could overwrite what is being read.
pub fn check_apart(flag: &str, out: &Path, inputs: &[(&str, &Path)]) -> Result<()> {
    let o = resolved(out);
    for (what, input) in inputs {
        let i = resolved(input);
        let relation = if o == i {
            "is"
        } else if o.starts_with(&i) {
            "is inside"
        } else if i.starts_with(&o) {
            "holds"
        } else {
            continue;
        };
        return Err(Error::Input(format!(
            "{flag} {}: {relation} the {what} {}; write the output somewhere else, so that no input is overwritten",
            out.display(),
            input.display()
        )));
    }
    Ok(())
}

/// Whether `dir` is missing or an empty directory; an error when it is a file.
pub fn is_empty_dir(flag: &str, dir: &Path) -> Result<bool> {
    match std::fs::metadata(dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(true),
        Err(e) => Err(Error::io(dir, e)),
        Ok(m) if !m.is_dir() => Err(Error::Input(format!("{flag} {}: is a file, expected a directory", dir.display()))),
        Ok(_) => Ok(std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.next().is_none()),
    }
}

/// Makes sure `dir` exists as a directory (created with its parents); an error naming `flag` when
/// it is a file.
pub fn create_dir(flag: &str, dir: &Path) -> Result<()> {
    is_empty_dir(flag, dir)?;
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))
}

/// An output directory for results that replace earlier ones only when asked: created when
/// missing; an existing non-empty directory is refused unless `force`.
pub fn fresh_dir(flag: &str, dir: &Path, force: bool) -> Result<()> {
    if !is_empty_dir(flag, dir)? && !force {
        return Err(Error::Input(format!(
            "{flag} {}: not empty (earlier results?); choose another directory, or pass --force to replace them",
            dir.display()
        )));
    }
    create_dir(flag, dir)
}

/// An output file that replaces an earlier one only when asked; an error when it is a directory.
pub fn fresh_file(flag: &str, path: &Path, force: bool) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_dir() => Err(Error::Input(format!("{flag} {}: is a directory, expected a file name", path.display()))),
        Ok(_) if !force => Err(Error::Input(format!("{flag} {}: exists; choose another name, or pass --force to replace it", path.display()))),
        _ => Ok(()),
    }
}

/// Puts the complete directory `new` at `dir`, replacing what is there: the old one is moved
/// aside first and removed only once `new` is in place, so a failure leaves one of the two whole.
pub fn replace_dir(new: &Path, dir: &Path) -> Result<()> {
    let old = dir.with_file_name(format!(".{}.old-{}", dir.file_name().map_or_else(Default::default, |n| n.to_string_lossy()), std::process::id()));
    let had = dir.exists();
    if had {
        std::fs::rename(dir, &old).map_err(|e| Error::io(dir, e))?;
    }
    if let Err(e) = std::fs::rename(new, dir) {
        if had {
            let _ = std::fs::rename(&old, dir);
        }
        return Err(Error::io(dir, e));
    }
    if had {
        std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
    }
    Ok(())
}

/// The SHA-256 of a file, hex.
pub fn file_sha256(path: &Path) -> Result<String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(format!("{:x}", h.finalize()))
}

/// A file's identity: its size and content hash.
pub fn file_identity(path: &Path) -> Result<Value> {
    let size = std::fs::metadata(path).map_err(|e| Error::io(path, e))?.len();
    Ok(json!({"bytes": size, "sha256": file_sha256(path)?}))
}

/// Every file under `dir` (links followed, hidden temporary files left out), sorted: relative
/// path -> size and SHA-256.
pub fn tree_identity(dir: &Path) -> Result<Value> {
    use rayon::prelude::*;
    fn walk(root: &Path, dir: &Path, out: &mut Vec<(String, PathBuf)>) -> Result<()> {
        let mut entries: Vec<_> = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.collect::<std::io::Result<_>>().map_err(|e| Error::io(dir, e))?;
        entries.sort_by_key(|e| e.file_name());
        for e in entries {
            let p = e.path();
            if e.file_name().to_string_lossy().contains(".partial-") {
                continue;
            }
            if p.is_dir() {
                walk(root, &p, out)?;
            } else {
                out.push((p.strip_prefix(root).unwrap_or(&p).display().to_string(), p));
            }
        }
        Ok(())
    }
    let mut files = Vec::new();
    walk(dir, dir, &mut files)?;
    // Hashed on every core: a 715-trajectory embeddings directory is ~10 GB.
    let ids = files.par_iter().map(|(_, p)| file_identity(p)).collect::<Result<Vec<_>>>()?;
    Ok(json!(files.into_iter().map(|(rel, _)| rel).zip(ids).collect::<BTreeMap<_, _>>()))
}

/// The lines naming where two records differ (`a` recorded, `b` now), one per leaf, with dotted
/// paths (`settings.threshold: was 0.2, now 0.3`).
pub fn differences(prefix: &str, a: &Value, b: &Value, out: &mut Vec<String>) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                differences(&p, x.get(k).unwrap_or(&Value::Null), y.get(k).unwrap_or(&Value::Null), out);
            }
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            for (i, (u, v)) in x.iter().zip(y).enumerate() {
                differences(&format!("{prefix}[{i}]"), u, v, out);
            }
        }
        _ if a != b => {
            let short = |v: &Value| {
                let s = v.to_string();
                if s.chars().count() > 80 { format!("{}...", s.chars().take(77).collect::<String>()) } else { s }
            };
            out.push(format!("{prefix}: was {}, now {}", short(a), short(b)));
        }
        _ => {}
    }
}

/// The error for a resume whose record differs from now: one line naming the first few
/// differences (`settings.threshold: was 0.2, now 0.3; ...`).
pub fn changed(what: &str, record: &Path, was: &Value, now: &Value) -> Option<Error> {
    const SHOWN: usize = 4;
    let mut d = Vec::new();
    differences("", was, now, &mut d);
    if d.is_empty() {
        return None;
    }
    let more = if d.len() > SHOWN { format!("; and {} more", d.len() - SHOWN) } else { String::new() };
    Some(Error::Input(format!(
        "{what}: made with other inputs or settings than these ({}): {}{more}; use another output directory, or the same inputs and settings",
        record.display(),
        d.iter().take(SHOWN).cloned().collect::<Vec<_>>().join("; ")
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_apart_from_inputs() {
        let t = tempfile::tempdir().unwrap();
        let data = t.path().join("data");
        std::fs::create_dir(&data).unwrap();
        let inputs = [("dataset", data.as_path())];
        assert!(check_apart("--out", &data, &inputs).is_err());
        assert!(check_apart("--out", &data.join("../data/."), &inputs).is_err());
        assert!(check_apart("--out", &data.join("emb"), &inputs).unwrap_err().to_string().contains("is inside the dataset"));
        assert!(check_apart("--out", t.path(), &inputs).unwrap_err().to_string().contains("holds the dataset"));
        assert!(check_apart("--out", &t.path().join("emb"), &inputs).is_ok());
        assert!(check_apart("--out", &t.path().join("data2"), &inputs).is_ok());
    }

    #[test]
    fn fresh_outputs() {
        let t = tempfile::tempdir().unwrap();
        let f = t.path().join("file");
        std::fs::write(&f, b"x").unwrap();
        assert!(fresh_dir("--out", &f, true).unwrap_err().to_string().contains("is a file"));
        assert!(fresh_dir("--out", t.path(), false).unwrap_err().to_string().contains("--force"));
        assert!(fresh_dir("--out", &t.path().join("new/deeper"), false).is_ok());
        assert!(fresh_file("--output", &f, false).is_err());
        assert!(fresh_file("--output", &f, true).is_ok());
        assert!(fresh_file("--output", t.path(), true).is_err());
    }

    #[test]
    fn atomic_write_leaves_nothing_on_failure() {
        let t = tempfile::tempdir().unwrap();
        assert!(write_atomic(&t.path().join("missing/x.json"), b"{}").is_err());
        write_atomic(&t.path().join("x.json"), b"{}").unwrap();
        let names: Vec<_> = std::fs::read_dir(t.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("x.json")]);
    }

    #[test]
    fn differences_name_the_leaf() {
        let mut d = Vec::new();
        differences("", &json!({"a": {"b": 1}, "c": [{"x": 2}]}), &json!({"a": {"b": 3}, "c": [{"x": 4}]}), &mut d);
        assert_eq!(d, vec!["a.b: was 1, now 3", "c[0].x: was 2, now 4"]);
    }
}
