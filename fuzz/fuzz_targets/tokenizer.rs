//! The CLIP tokenizer (the vocabulary built into the binary, OWLv2's 16 positions) on arbitrary
//! UTF-8 prompts, after the prompt normalisation `set_goal` applies.
#![no_main]

use std::sync::OnceLock;

use lastmeter::models::owlv2::tokenizer::ClipTokenizer;
use lastmeter::pipeline::policy::{builtin_tokenizer, normalize_prompt};
use libfuzzer_sys::fuzz_target;

fn tokenizer() -> &'static ClipTokenizer {
    static T: OnceLock<ClipTokenizer> = OnceLock::new();
    T.get_or_init(|| builtin_tokenizer(16).expect("built-in tokenizer"))
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(prompt) = normalize_prompt(text) else { return };
    if let Ok(input) = tokenizer().encode(&[prompt.as_str()]) {
        assert_eq!(input.input_ids.len(), 16);
        assert_eq!(input.attention_mask.len(), 16);
        assert!(input.input_ids.iter().all(|&id| (0..49408).contains(&id)), "{:?}", input.input_ids);
    }
});
