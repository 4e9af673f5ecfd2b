//! Prompts to token ids: a byte-level tokenizer for the `tiny` preset, PaliGemma's
//! SentencePiece tokenizer from a local `tokenizer.json` for `pi05`, and openpi's two prompt
//! formats (the plain prompt, or π0.5's prompt with the normalized state in 256 bins).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Byte values 0–255, then padding, beginning and end of sequence.
pub const BYTE_VOCAB: usize = 259;
const BYTE_PAD: u32 = 256;
const BYTE_BOS: u32 = 257;

/// How the prompt is written before tokenizing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PromptFormat {
    /// `"{prompt}\n"` (openpi's LIBERO setting).
    Plain,
    /// `"Task: {prompt}, State: {bins};\nAction: "` with the normalized state in 256 bins.
    Pi05,
}

/// A tokenizer.
pub enum Tokenizer {
    /// One token per byte.
    Bytes,
    /// A Hugging Face `tokenizer.json` (PaliGemma's).
    Hf {
        /// The loaded tokenizer.
        inner: Box<tokenizers::Tokenizer>,
        /// Id of `<bos>`.
        bos: u32,
        /// Id used for padding (`<pad>`, 0 in PaliGemma).
        pad: u32,
    },
}

/// Token ids and the mask of real tokens, padded to a fixed length.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tokens {
    /// Ids, `max_len` long.
    pub ids: Vec<u32>,
    /// `true` on real tokens.
    pub mask: Vec<bool>,
    /// Whether the prompt was cut to fit.
    pub truncated: bool,
    /// Tokens of the whole prompt (BOS included) before any cut.
    pub full_len: usize,
}

impl Tokenizer {
    /// PaliGemma's tokenizer from `tokenizer.json` in `folder`.
    pub fn from_folder(folder: &Path) -> Result<Tokenizer> {
        let path = folder.join("tokenizer.json");
        let inner = tokenizers::Tokenizer::from_file(&path)
            .map_err(|e| ModelError::Tokenizer(format!("{}: {e}", path.display())))?;
        let bos = inner.token_to_id("<bos>").ok_or_else(|| {
            ModelError::Tokenizer(format!("{}: no `<bos>` token", path.display()))
        })?;
        let pad = inner.token_to_id("<pad>").unwrap_or(0);
        Ok(Tokenizer::Hf {
            inner: Box::new(inner),
            bos,
            pad,
        })
    }

    /// Vocabulary size (for checking against the embedding).
    pub fn vocab_size(&self) -> usize {
        match self {
            Tokenizer::Bytes => BYTE_VOCAB,
            Tokenizer::Hf { inner, .. } => inner.get_vocab_size(true),
        }
    }

    /// Tokenizes one prompt the way openpi's `PaligemmaTokenizer` does: clean the text
    /// (strip, `_` and newlines to spaces), format it, prepend BOS, pad or cut to `max_len`.
    pub fn encode(
        &self,
        prompt: &str,
        state: Option<&[f32]>,
        format: PromptFormat,
        max_len: usize,
    ) -> Result<Tokens> {
        let text = format_prompt(prompt, state, format)?;
        let (mut ids, pad) = match self {
            Tokenizer::Bytes => {
                let mut ids = vec![BYTE_BOS];
                ids.extend(text.bytes().map(u32::from));
                (ids, BYTE_PAD)
            }
            Tokenizer::Hf { inner, bos, pad } => {
                // openpi encodes the plain prompt and its newline separately.
                let parts: Vec<&str> = match format {
                    PromptFormat::Plain => vec![text.trim_end_matches('\n'), "\n"],
                    PromptFormat::Pi05 => vec![text.as_str()],
                };
                let mut ids = vec![*bos];
                for part in parts {
                    let enc = inner
                        .encode(part, false)
                        .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
                    ids.extend_from_slice(enc.get_ids());
                }
                (ids, *pad)
            }
        };
        let full_len = ids.len();
        let truncated = full_len > max_len;
        ids.truncate(max_len);
        let mut mask = vec![true; ids.len()];
        mask.resize(max_len, false);
        ids.resize(max_len, pad);
        Ok(Tokens {
            ids,
            mask,
            truncated,
            full_len,
        })
    }
}

/// The text openpi tokenizes for a prompt.
pub fn format_prompt(prompt: &str, state: Option<&[f32]>, format: PromptFormat) -> Result<String> {
    let cleaned = prompt.trim().replace(['_', '\n'], " ");
    Ok(match format {
        PromptFormat::Plain => format!("{cleaned}\n"),
        PromptFormat::Pi05 => {
            let state = state.ok_or_else(|| {
                ModelError::Input("the pi05 prompt format needs the normalized state".into())
            })?;
            let bins: Vec<String> = state.iter().map(|&x| state_bin(x).to_string()).collect();
            format!("Task: {cleaned}, State: {};\nAction: ", bins.join(" "))
        }
    })
}

/// openpi's state discretization: `np.digitize(x, np.linspace(-1, 1, 257)[:-1]) - 1`, i.e.
/// the index of the last of 256 equal bins over [-1, 1] whose left edge is ≤ x, with values
/// below −1 in bin −1 → clamped to 0 here, as an id must be non-negative, and above 1 in 255.
pub fn state_bin(x: f32) -> u32 {
    let edge = |i: u32| -1.0 + 2.0 * f64::from(i) / 256.0;
    let x = f64::from(x);
    if x.is_nan() || x < edge(0) {
        return 0;
    }
    // Count of left edges ≤ x, minus one.
    let mut lo = 0u32;
    let mut hi = 256u32;
    while lo + 1 < hi {
        let mid = (lo + hi) / 2;
        if edge(mid) <= x {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn byte_tokens_and_formats() {
        let t = Tokenizer::Bytes;
        let tok = t
            .encode(" pick_up\nit ", None, PromptFormat::Plain, 13)
            .unwrap();
        assert_eq!(tok.ids[0], BYTE_BOS);
        assert_eq!(&tok.ids[1..12], b"pick up it\n".map(u32::from).as_slice());
        assert_eq!(tok.ids[12], BYTE_PAD);
        assert_eq!(tok.mask.len(), 13);
        assert_eq!(tok.mask.iter().filter(|&&m| m).count(), 12);
        assert!(!tok.truncated);
        assert!(
            t.encode("a long prompt", None, PromptFormat::Plain, 4)
                .unwrap()
                .truncated
        );
        let s = format_prompt("go", Some(&[-1.0, 0.0, 0.999, 2.0]), PromptFormat::Pi05).unwrap();
        assert_eq!(s, "Task: go, State: 0 128 255 255;\nAction: ");
        assert!(format_prompt("go", None, PromptFormat::Pi05).is_err());
    }

    #[test]
    fn bins_match_numpy_digitize() {
        // np.digitize([-1.5, -1, -0.99, -0.0078125, 0.0, 0.5, 1.0], np.linspace(-1,1,257)[:-1]) - 1
        // = [-1, 0, 1, 127, 128, 192, 255]
        let got: Vec<u32> = [-1.5f32, -1.0, -0.99, -0.0078125, 0.0, 0.5, 1.0]
            .iter()
            .map(|&x| state_bin(x))
            .collect();
        assert_eq!(got, vec![0, 0, 1, 127, 128, 192, 255]);
    }

    #[test]
    fn a_tokenizer_json_loads_and_encodes() {
        let dir = std::env::temp_dir().join(format!("quovla-tok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // A tiny WordLevel tokenizer in the tokenizer.json layout, with PaliGemma's specials.
        let json = serde_json::json!({
            "version": "1.0", "truncation": null, "padding": null,
            "added_tokens": [
                {"id": 0, "content": "<pad>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
                {"id": 2, "content": "<bos>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}
            ],
            "normalizer": null,
            "pre_tokenizer": {"type": "Whitespace"},
            "post_processor": null, "decoder": null,
            "model": {"type": "WordLevel", "vocab": {"<pad>": 0, "<unk>": 1, "<bos>": 2, "pick": 3, "up": 4, "it": 5}, "unk_token": "<unk>"}
        });
        std::fs::write(dir.join("tokenizer.json"), json.to_string()).unwrap();
        let t = Tokenizer::from_folder(&dir).unwrap();
        let tok = t
            .encode("pick_up it", None, PromptFormat::Plain, 6)
            .unwrap();
        assert_eq!(tok.ids, vec![2, 3, 4, 5, 0, 0]);
        assert_eq!(tok.mask, vec![true, true, true, true, false, false]);
        assert!(Tokenizer::from_folder(&dir.join("missing")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
