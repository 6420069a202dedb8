//! The checkpoint loader: a `config.json` and a `model.safetensors` (header and data) loaded
//! through one model's name table, as `lastmeter step`/`infer` load them.
//!
//! Input: byte 0 picks the model (low 2 bits: decoder, dinov2, owlv2, sam2; bit 7: append zero
//! bytes up to the data length the header claims, at most 8 MiB, so that a small input that is
//! only a header reaches the name table); bytes 1-2, little-endian, the length of the config;
//! then the config; then the safetensors file.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use lastmeter::models::decoder::ScoreDecoder;
use lastmeter::models::dinov2::Dinov2Model;
use lastmeter::models::owlv2::Owlv2ForObjectDetection;
use lastmeter::models::sam2::Sam2Model;
use libfuzzer_sys::fuzz_target;

fn dir() -> &'static PathBuf {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let base = if std::path::Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
        let d = base.join(format!("lastmeter-fuzz-checkpoint-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    })
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 3 {
        return;
    }
    let (model, pad) = (data[0] & 3, data[0] & 0x80 != 0);
    let n = u16::from_le_bytes([data[1], data[2]]) as usize;
    let Some(config) = data.get(3..3 + n) else { return };
    let mut st = data[3 + n..].to_vec();
    if pad && st.len() >= 8 {
        let header = u64::from_le_bytes(st[..8].try_into().unwrap());
        if let Some(h) = st.get(8..8usize.saturating_add(header as usize))
            && let Ok(meta) = serde_json::from_slice::<serde_json::Value>(h)
        {
            let end = meta
                .as_object()
                .into_iter()
                .flatten()
                .filter_map(|(_, t)| t.get("data_offsets")?.get(1)?.as_u64())
                .max()
                .unwrap_or(0);
            let want = 8 + header + end;
            if want > st.len() as u64 && want - st.len() as u64 <= 8 << 20 {
                st.resize(want as usize, 0);
            }
        }
    }
    let d = dir();
    std::fs::write(d.join("config.json"), config).unwrap();
    std::fs::write(d.join("model.safetensors"), &st).unwrap();
    let device = lastmeter::device::parse("cpu").unwrap();
    let _ = match model {
        0 => ScoreDecoder::from_checkpoint(d, &device).map(drop),
        1 => Dinov2Model::from_checkpoint(d, &device).map(drop),
        2 => Owlv2ForObjectDetection::from_checkpoint(d, &device).map(drop),
        _ => Sam2Model::from_checkpoint(d, &device).map(drop),
    };
});
