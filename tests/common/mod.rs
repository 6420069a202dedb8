//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use lastmeter::checkpoint::TensorFile;
use lastmeter::infer::{self, ModelKind};

/// `tests/fixtures/<model>`.
pub fn fixture_root(model: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests").join("fixtures").join(model)
}

/// Every case directory of a model's fixtures, sorted.
pub fn cases(model: &str) -> Vec<PathBuf> {
    let root = fixture_root(model);
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("{}: {e}", root.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("case.json").exists())
        .collect();
    v.sort();
    assert!(!v.is_empty(), "no fixtures under {}", root.display());
    v
}

/// The CPU and GPU devices compiled into this test build, with their parity bars
/// relative to the CPU bar `cpu_tol` (wgpu gets 10x, as the issues set it).
// One push per compiled-in backend (each cfg'd), so no `vec![...]`.
#[allow(clippy::vec_init_then_push)]
pub fn devices(cpu_tol: f32) -> Vec<(&'static str, Device, f32)> {
    let mut v = Vec::new();
    #[cfg(feature = "flex")]
    v.push(("flex", Device::flex(), cpu_tol));
    #[cfg(feature = "ndarray")]
    v.push(("ndarray", lastmeter::device::ndarray(), cpu_tol));
    #[cfg(feature = "wgpu")]
    {
        if let Some(device) = wgpu_device() {
            v.push(("wgpu", device, cpu_tol * 10.0));
        }
    }
    v
}

/// The wgpu device; on a machine without a wgpu adapter (no Vulkan/OpenGL driver), `None`
/// after printing "skipped: no wgpu adapter", so the wgpu tests pass there loudly, unless
/// `LASTMETER_REQUIRE_WGPU=1` (set by `.ci/run`, where lavapipe is installed): then it fails.
#[cfg(feature = "wgpu")]
pub fn wgpu_device() -> Option<Device> {
    match lastmeter::device::parse("wgpu") {
        Ok(device) => Some(device),
        Err(e) => {
            assert!(std::env::var("LASTMETER_REQUIRE_WGPU").as_deref() != Ok("1"), "LASTMETER_REQUIRE_WGPU=1, but: {e}");
            eprintln!("skipped: no wgpu adapter ({e})");
            None
        }
    }
}

/// docs/DESIGN.md's error: max |got - expected| / max(1, max |expected|) (`lastmeter::infer::rel_err`,
/// what `lastmeter compare` prints).
pub fn rel_err(got: &[f32], expected: &[f32]) -> f32 {
    assert_eq!(got.len(), expected.len());
    lastmeter::infer::rel_err(got, expected)
}

/// [`rel_err`] as an error measure of [`compare_files_by`] (the tensor's name unused).
pub fn rel_err_of(_key: &str, got: &[f32], expected: &[f32]) -> f32 {
    rel_err(got, expected)
}

/// Compares every tensor of `expected` with the same name in `got`; returns the
/// worst relative error, panicking on a missing tensor or a shape mismatch.
pub fn compare_files(got: &Path, expected: &Path) -> Vec<(String, f32)> {
    compare_files_by(got, expected, rel_err_of)
}

/// [`compare_files`] with a caller's error measure `err(key, got, expected)`.
pub fn compare_files_by(got: &Path, expected: &Path, err: impl Fn(&str, &[f32], &[f32]) -> f32) -> Vec<(String, f32)> {
    let mut got = TensorFile::open(got).unwrap();
    let mut exp = TensorFile::open(expected).unwrap();
    let mut out = Vec::new();
    for key in exp.remaining() {
        let e = exp.take(&key, &[]).unwrap();
        let g = got.take(&key, &[]).unwrap_or_else(|err| panic!("{err}"));
        assert_eq!(g.shape, e.shape, "{key}: shape");
        let value = err(&key, &g.to_f32().unwrap(), &e.to_f32().unwrap());
        out.push((key, value));
    }
    assert!(got.remaining().is_empty(), "unexpected outputs {:?}", got.remaining());
    out
}

/// One fixture case through `infer` (the library side of `lastmeter infer`): `kind` on `ckpt`
/// and `inputs`, every output against `case/expected.safetensors` by `err(key, got, expected)`,
/// each error printed (`parity BACKEND CASE KEY: max rel err E`) and failing above `tol`.
/// Returns the outputs' file, in `dir`, for a test's further checks.
pub fn infer_parity(
    kind: ModelKind,
    case: &Path,
    (ckpt, inputs): (&Path, &Path),
    dir: &Path,
    (backend, device, tol): (&str, &Device, f32),
    err: impl Fn(&str, &[f32], &[f32]) -> f32,
) -> PathBuf {
    let out = dir.join("out.safetensors");
    infer::run(kind, ckpt, inputs, &out, device).unwrap_or_else(|e| panic!("{}: {e}", case.display()));
    let name = case.file_name().unwrap().to_string_lossy();
    for (key, e) in compare_files_by(&out, &case.join("expected.safetensors"), err) {
        eprintln!("parity {backend} {name} {key}: max rel err {e:.3e}");
        assert!(e <= tol, "{backend} {}: {key} rel err {e:e} > {tol:e}", case.display());
    }
    out
}

/// [`infer_parity`] of a case's own `checkpoint/` and `inputs.safetensors`, by [`rel_err`].
pub fn infer_case_parity(kind: ModelKind, case: &Path, backend: &str, device: &Device, tol: f32) {
    let dir = tempdir();
    let inputs = case.join("inputs.safetensors");
    infer_parity(kind, case, (&case.join("checkpoint"), &inputs), dir.path(), (backend, device, tol), rel_err_of);
}

/// Full-size parity on the CPU, when the environment variable `var` names a directory that a
/// fixture script wrote at the model's real size (`checkpoint/`, `inputs.safetensors`,
/// `expected.safetensors`; too large for the repository, so not in CI); skipped otherwise.
pub fn full_size_parity(var: &str, kind: ModelKind, tol: f32, err: impl Fn(&str, &[f32], &[f32]) -> f32) {
    let Some(dir) = std::env::var_os(var) else {
        eprintln!("{var} not set: full-size parity skipped");
        return;
    };
    let dir = PathBuf::from(dir);
    let tmp = tempdir();
    let device = lastmeter::device::parse("cpu").unwrap();
    let inputs = dir.join("inputs.safetensors");
    infer_parity(kind, &dir, (&dir.join("checkpoint"), &inputs), tmp.path(), ("full-size cpu", &device, tol), err);
}

/// Copies the files of `src` (not recursively) into `dst`, creating it.
pub fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for entry in std::fs::read_dir(src).unwrap_or_else(|e| panic!("{}: {e}", src.display())) {
        let p = entry.unwrap().path();
        std::fs::copy(&p, dst.join(p.file_name().unwrap())).unwrap();
    }
}

/// A fresh temporary directory.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

/// Runs `lastmeter infer <model>` through the binary, writing `out_dir/out.safetensors`;
/// returns (success, stderr, whether OUT exists). A panic or internal error fails the test.
pub fn infer_cli(model: &str, ckpt: &Path, inputs: &Path, out_dir: &Path) -> (bool, String, bool) {
    infer_cli_with(model, ckpt, inputs, out_dir, &[])
}

/// [`infer_cli`] with more arguments (`--device wgpu --precision f16`).
pub fn infer_cli_with(model: &str, ckpt: &Path, inputs: &Path, out_dir: &Path, extra: &[&str]) -> (bool, String, bool) {
    let out = out_dir.join("out.safetensors");
    // --force: the callers reuse one output name for several runs.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_lastmeter"))
        .args(["infer", model, "--force"])
        .args(extra)
        .arg("--checkpoint")
        .arg(ckpt)
        .arg("--inputs")
        .arg(inputs)
        .arg("--output")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!stderr.contains("panicked") && !stderr.contains("internal error"), "panic: {stderr}");
    (o.status.success(), stderr, out.exists())
}

/// A 1920 x 640 panorama mask PNG (mode L, 0 / 255) as the pipeline's row-major flags.
pub fn read_mask(path: &Path) -> Vec<bool> {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_luma8();
    assert_eq!(img.dimensions(), (1920, 640), "{}", path.display());
    img.pixels().map(|p| p.0[0] > 127).collect()
}
