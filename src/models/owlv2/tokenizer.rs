//! The CLIP BPE tokenizer as transformers 5.27.1's `CLIPTokenizer` runs it, on
//! the `tokenizers` crate (its `fancy-regex` engine: no C build).
//!
//! Loads the checkpoint's tokenizer files as Hugging Face writes them:
//! `tokenizer.json`, or `vocab.json` + `merges.txt`, either of the two also
//! accepted gzipped (`vocab.json.gz`, `merges.txt.gz`: the CLIP vocabulary is
//! 2 MB plain, 0.5 MB gzipped; the pipeline is built
//! exactly as `CLIPTokenizer.__init__` builds it: NFC, whitespace runs to one
//! space, lower-casing; CLIP's split regex, then byte-level pre-tokenisation;
//! BPE with the `</w>` end-of-word suffix; start and end tokens around each
//! text). `tokenizer_config.json` (and `special_tokens_map.json`) name the
//! special tokens and `model_max_length`; like transformers, every special
//! token it names is matched in the raw text. OWLv2's files name `!` the
//! padding token, so a `!` in a prompt becomes id 0, exactly as in transformers.
//!
//! Encoding pads to `max_length` (16 for OWLv2, as `Owlv2Processor` pads with
//! `padding="max_length"`) and truncates longer texts to it, end token kept
//! (`truncation=True`).

use std::path::{Path, PathBuf};

use tokenizers::models::bpe::BPE;
use tokenizers::normalizers::{Lowercase, NFC, Replace};
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::split::{Split, SplitPattern};
use tokenizers::processors::roberta::RobertaProcessing;
use tokenizers::{
    AddedToken, NormalizerWrapper, PaddingDirection, PaddingParams, PaddingStrategy, PreTokenizerWrapper,
    SplitDelimiterBehavior, Tokenizer, TruncationDirection, TruncationParams, TruncationStrategy,
};

use super::text::TextInput;
use crate::error::{Error, Result};

/// CLIP's pre-tokenisation pattern (the text between matches is dropped).
pub const CLIP_PATTERN: &str = r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+";

/// The special tokens and length limit of `tokenizer_config.json`, with `CLIPTokenizer`'s defaults.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpecialTokens {
    /// Start token (`<|startoftext|>`).
    pub bos: String,
    /// End token (`<|endoftext|>`).
    pub eos: String,
    /// Unknown token (`<|endoftext|>`).
    pub unk: String,
    /// Padding token (`<|endoftext|>` by default; `!` in OWLv2's files).
    pub pad: String,
    /// `model_max_length`, when the config gives a usable one.
    pub model_max_length: Option<usize>,
}

impl Default for SpecialTokens {
    fn default() -> Self {
        SpecialTokens {
            bos: "<|startoftext|>".into(),
            eos: "<|endoftext|>".into(),
            unk: "<|endoftext|>".into(),
            pad: "<|endoftext|>".into(),
            model_max_length: None,
        }
    }
}

/// The text of `dir/name`, or of `dir/name.gz` decompressed; a not-found error names both.
fn read_plain_or_gz(dir: &Path, name: &str) -> Result<(PathBuf, String)> {
    use std::io::Read;
    let plain = dir.join(name);
    if plain.exists() {
        return std::fs::read_to_string(&plain).map(|t| (plain.clone(), t)).map_err(|e| Error::io(&plain, e));
    }
    let gz = dir.join(format!("{name}.gz"));
    if gz.exists() {
        let file = std::fs::File::open(&gz).map_err(|e| Error::io(&gz, e))?;
        let mut text = String::new();
        flate2::read::GzDecoder::new(file).read_to_string(&mut text).map_err(|e| Error::io(&gz, e))?;
        return Ok((gz, text));
    }
    Err(Error::io(
        plain,
        std::io::Error::new(std::io::ErrorKind::NotFound, format!("no tokenizer.json, and neither {name} nor {name}.gz is there")),
    ))
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Json { path: path.to_path_buf(), source: e })
}

/// A token as the config writes it: a string or an `AddedToken` object.
fn token_of(v: &serde_json::Value) -> Option<String> {
    match v {
        serde_json::Value::String(s) => Some(s.clone()),
        serde_json::Value::Object(o) => o.get("content").and_then(|c| c.as_str()).map(str::to_string),
        _ => None,
    }
}

impl SpecialTokens {
    /// Reads `tokenizer_config.json`, then `special_tokens_map.json` over it, where present in `dir`.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let mut t = SpecialTokens::default();
        for name in ["tokenizer_config.json", "special_tokens_map.json"] {
            let path = dir.join(name);
            if !path.exists() {
                continue;
            }
            let v = read_json(&path)?;
            for (field, slot) in [("bos_token", &mut t.bos), ("eos_token", &mut t.eos), ("unk_token", &mut t.unk), ("pad_token", &mut t.pad)] {
                if let Some(tok) = v.get(field).and_then(token_of) {
                    *slot = tok;
                }
            }
            // transformers writes a huge sentinel (1e30) when there is no limit.
            if let Some(n) = v.get("model_max_length").and_then(|n| n.as_f64())
                && (1.0..1e9).contains(&n)
            {
                t.model_max_length = Some(n as usize);
            }
        }
        Ok(t)
    }
}

/// The CLIP tokenizer with OWLv2's padding and truncation.
#[derive(Debug, Clone)]
pub struct ClipTokenizer {
    inner: Tokenizer,
    special: SpecialTokens,
    max_length: usize,
    pad_id: u32,
}

fn tok_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Input(format!("{}: tokenizer: {e}", path.display()))
}

impl ClipTokenizer {
    /// Loads the tokenizer files of `dir` (`tokenizer.json`, else `vocab.json` + `merges.txt`).
    /// `default_max_length` applies when `tokenizer_config.json` gives no `model_max_length`
    /// (pass the text config's `max_position_embeddings`).
    pub fn from_dir(dir: impl AsRef<Path>, default_max_length: usize) -> Result<Self> {
        let dir = dir.as_ref();
        let special = SpecialTokens::from_dir(dir)?;
        let json = dir.join("tokenizer.json");
        if json.exists() {
            let inner = Tokenizer::from_file(&json).map_err(|e| tok_err(&json, e))?;
            return Self::finish(inner, special, default_max_length, &json);
        }
        let (vocab_path, vocab) = read_plain_or_gz(dir, "vocab.json")?;
        let (merges_path, merges) = read_plain_or_gz(dir, "merges.txt")?;
        let inner = Self::build_from_vocab(&vocab, &vocab_path, &merges, &merges_path, &special)?;
        Self::finish(inner, special, default_max_length, &vocab_path)
    }

    /// A tokenizer from the text of `vocab.json` and `merges.txt` (e.g. files embedded in the
    /// binary), with these special tokens; `label` names the source in error messages.
    pub fn from_vocab_merges(vocab_json: &str, merges_txt: &str, special: SpecialTokens, default_max_length: usize, label: &Path) -> Result<Self> {
        let inner = Self::build_from_vocab(vocab_json, label, merges_txt, label, &special)?;
        Self::finish(inner, special, default_max_length, label)
    }

    /// `CLIPTokenizer.__init__`'s pipeline around a BPE model from `vocab.json` + `merges.txt` text.
    fn build_from_vocab(vocab: &str, vocab_path: &Path, merges: &str, merges_path: &Path, special: &SpecialTokens) -> Result<Tokenizer> {
        let vocab: std::collections::HashMap<String, u32> =
            serde_json::from_str(vocab).map_err(|e| Error::Json { path: vocab_path.to_path_buf(), source: e })?;
        // As tokenizers' own reader: skip the `#version` header, two tokens per line.
        let mut pairs = Vec::new();
        for (rank, line) in merges.lines().filter(|l| !l.starts_with("#version")).enumerate() {
            match line.split(' ').collect::<Vec<_>>()[..] {
                [a, b] => pairs.push((a.to_string(), b.to_string())),
                _ => return Err(tok_err(merges_path, format!("merge {} is {line:?}, expected two tokens separated by one space", rank + 1))),
            }
        }
        let vocab: tokenizers::models::bpe::Vocab = vocab.into_iter().collect();
        let bpe = BPE::builder()
            .vocab_and_merges(vocab, pairs)
            .continuing_subword_prefix(String::new())
            .end_of_word_suffix("</w>".into())
            .unk_token(special.unk.clone())
            .fuse_unk(false)
            .build()
            .map_err(|e| tok_err(vocab_path, e))?;
        let mut tok = Tokenizer::new(bpe);
        let replace = Replace::new(tokenizers::normalizers::replace::ReplacePattern::Regex(r"\s+".into()), " ")
            .map_err(|e| tok_err(vocab_path, e))?;
        tok.with_normalizer(Some(tokenizers::normalizers::Sequence::new(vec![
            NormalizerWrapper::NFC(NFC),
            NormalizerWrapper::Replace(replace),
            NormalizerWrapper::Lowercase(Lowercase),
        ])));
        let split = Split::new(SplitPattern::Regex(CLIP_PATTERN.into()), SplitDelimiterBehavior::Removed, true)
            .map_err(|e| tok_err(vocab_path, e))?;
        tok.with_pre_tokenizer(Some(tokenizers::pre_tokenizers::sequence::Sequence::new(vec![
            PreTokenizerWrapper::Split(split),
            PreTokenizerWrapper::ByteLevel(ByteLevel::new(false, true, true)),
        ])));
        let id = |t: &str| tok.token_to_id(t).ok_or_else(|| tok_err(vocab_path, format!("special token {t:?} is not in the vocabulary")));
        let (bos, eos) = (id(&special.bos)?, id(&special.eos)?);
        tok.with_post_processor(Some(
            RobertaProcessing::new((special.eos.clone(), eos), (special.bos.clone(), bos)).trim_offsets(false).add_prefix_space(false),
        ));
        Ok(tok)
    }

    fn finish(mut inner: Tokenizer, special: SpecialTokens, default_max_length: usize, source: &Path) -> Result<Self> {
        // transformers registers every special token its config names (even one missing from
        // tokenizer.json's added tokens), so each is matched as a whole in the raw text.
        let tokens: Vec<AddedToken> =
            [&special.unk, &special.bos, &special.eos, &special.pad].iter().map(|t| AddedToken::from((*t).clone(), true)).collect();
        inner.add_special_tokens(&tokens);
        let pad_id = inner.token_to_id(&special.pad).ok_or_else(|| tok_err(source, format!("padding token {:?} has no id", special.pad)))?;
        let max_length = special.model_max_length.unwrap_or(default_max_length);
        let mut t = ClipTokenizer { inner, special, max_length: 0, pad_id };
        t.set_max_length(max_length, source)?;
        Ok(t)
    }

    fn set_max_length(&mut self, max_length: usize, source: &Path) -> Result<()> {
        if max_length < 2 {
            return Err(tok_err(source, format!("max_length {max_length} leaves no room for the start and end tokens")));
        }
        self.max_length = max_length;
        self.inner
            .with_truncation(Some(TruncationParams {
                direction: TruncationDirection::Right,
                max_length,
                strategy: TruncationStrategy::LongestFirst,
                stride: 0,
            }))
            .map_err(|e| tok_err(source, e))?;
        self.inner.with_padding(Some(PaddingParams {
            strategy: PaddingStrategy::Fixed(max_length),
            direction: PaddingDirection::Right,
            pad_to_multiple_of: None,
            pad_id: self.pad_id,
            pad_type_id: 0,
            pad_token: self.special.pad.clone(),
        }));
        Ok(())
    }

    /// The same tokenizer padding and truncating to another length.
    pub fn with_max_length(mut self, max_length: usize) -> Result<Self> {
        self.set_max_length(max_length, Path::new("<tokenizer>"))?;
        Ok(self)
    }

    /// Tokens per encoded text.
    pub fn max_length(&self) -> usize {
        self.max_length
    }

    /// The special tokens in use.
    pub fn special_tokens(&self) -> &SpecialTokens {
        &self.special
    }

    /// Id of the padding token.
    pub fn pad_id(&self) -> u32 {
        self.pad_id
    }

    /// Ids and attention mask of one text, `max_length` each.
    pub fn encode_one(&self, text: &str) -> Result<(Vec<i64>, Vec<i64>)> {
        let e = self.inner.encode(text, true).map_err(|e| Error::Input(format!("tokenizer: cannot encode {text:?}: {e}")))?;
        Ok((e.get_ids().iter().map(|&i| i64::from(i)).collect(), e.get_attention_mask().iter().map(|&m| i64::from(m)).collect()))
    }

    /// Encodes queries into model input: one row per text.
    pub fn encode<S: AsRef<str>>(&self, texts: &[S]) -> Result<TextInput> {
        let mut input_ids = Vec::with_capacity(texts.len() * self.max_length);
        let mut attention_mask = Vec::with_capacity(texts.len() * self.max_length);
        for t in texts {
            let (ids, mask) = self.encode_one(t.as_ref())?;
            debug_assert_eq!(ids.len(), self.max_length);
            input_ids.extend(ids);
            attention_mask.extend(mask);
        }
        Ok(TextInput { input_ids, attention_mask, rows: texts.len(), len: self.max_length })
    }
}
