//! The π0.5 prompt and its tokenizers.
//!
//! openpi `PaligemmaTokenizer.tokenize` with a discrete state: the normalised state is cut into
//! 256 bins, `np.digitize(state, np.linspace(-1, 1, 257)[:-1]) - 1`, and written into
//! `Task: <command>, State: <b1> <b2> …;\nAction: `, tokenized with BOS and padded to a fixed
//! length. Values outside [−1, 1] are clipped first (digitize would give −1 below −1).
//!
//! Two tokenizers behind one trait: the real PaliGemma SentencePiece tokenizer from a
//! user-supplied `tokenizer.json` (the `tokenizers` crate), and a small built-in word-level
//! vocabulary for the small presets, whose ids never exceed `BuiltinVocab::SIZE`.

use std::path::Path;

pub const STATE_BINS: usize = 256;

/// The bin of a normalised value in [−1, 1], as openpi's `np.digitize(...) − 1`.
pub fn discretize(x: f64) -> usize {
    let x = if x.is_nan() { 0.0 } else { x.clamp(-1.0, 1.0) };
    // bins[i] = −1 + 2i/256 for i in 0..256; digitize returns #{bins ≤ x}.
    let count = ((x + 1.0) * STATE_BINS as f64 / 2.0).floor() as i64 + 1;
    (count.clamp(1, STATE_BINS as i64) - 1) as usize
}

/// `Task: <command>, State: <bins>;\nAction: ` (openpi's text normalisation: trim, `_` and
/// newlines to spaces).
pub fn prompt_text(command: &str, normalised_state: &[f64]) -> String {
    let cleaned = command.trim().replace(['_', '\n'], " ");
    let bins: Vec<String> = normalised_state.iter().map(|v| discretize(*v).to_string()).collect();
    format!("Task: {cleaned}, State: {};\nAction: ", bins.join(" "))
}

#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error("loading tokenizer {path}: {message}")]
    Load { path: String, message: String },
    #[error("tokenizing {text:?}: {message}")]
    Encode { text: String, message: String },
    #[error("prompt needs {need} tokens but the maximum is {max}; raise max_tokens")]
    TooLong { need: usize, max: usize },
}

/// Token ids and a validity mask of a fixed length.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tokens {
    pub ids: Vec<u32>,
    pub mask: Vec<bool>,
}

pub trait Tokenizer: Send + Sync {
    /// Ids of `text` with the BOS token first, no padding.
    fn encode_with_bos(&self, text: &str) -> Result<Vec<u32>, TokenizerError>;
    fn pad_id(&self) -> u32;
    fn vocab_size(&self) -> usize;

    /// Encodes and pads to `max_tokens` (openpi pads on the right with mask false).
    fn encode_padded(&self, text: &str, max_tokens: usize) -> Result<Tokens, TokenizerError> {
        let mut ids = self.encode_with_bos(text)?;
        if ids.len() > max_tokens {
            return Err(TokenizerError::TooLong { need: ids.len(), max: max_tokens });
        }
        let mut mask = vec![true; ids.len()];
        mask.resize(max_tokens, false);
        ids.resize(max_tokens, self.pad_id());
        Ok(Tokens { ids, mask })
    }
}

/// The built-in vocabulary: specials, the prompt's words and punctuation, and the 256 bins.
pub struct BuiltinVocab {
    words: Vec<String>,
}

impl BuiltinVocab {
    pub const PAD: u32 = 0;
    pub const BOS: u32 = 1;
    pub const UNK: u32 = 2;
    const WORDS: [&'static str; 18] = [
        "Task:", "State:", "Action:", ",", ";", "\n", "follow", "lane", "turn", "left", "right", "change", "drive",
        "stop", "go", "straight", "keep", "the",
    ];
    /// 3 specials + 18 words + 256 bins.
    pub const SIZE: usize = 3 + 18 + STATE_BINS;

    pub fn new() -> Self {
        let mut words: Vec<String> = ["<pad>", "<bos>", "<unk>"].iter().map(|s| s.to_string()).collect();
        words.extend(Self::WORDS.iter().map(|s| s.to_string()));
        words.extend((0..STATE_BINS).map(|b| b.to_string()));
        Self { words }
    }

    /// The id of a word (`UNK` if it is not in the vocabulary).
    pub fn id(&self, word: &str) -> u32 {
        self.words.iter().position(|w| w == word).map_or(Self::UNK, |i| i as u32)
    }

    pub fn word(&self, id: u32) -> &str {
        self.words.get(id as usize).map_or("<unk>", String::as_str)
    }

    /// Id of the token of state bin 0; bins are consecutive.
    pub const FIRST_BIN: u32 = 3 + Self::WORDS.len() as u32;

    /// A smooth code of each bin's value, `[STATE_BINS, width]` row-major with unit RMS per row:
    /// √2·sin/cos of the bin centre x ∈ (0, 1) at `width / 2` frequencies spaced geometrically
    /// from ½ to 32 cycles over the range. Neighbouring bins get near-equal rows, distant bins
    /// near-orthogonal ones, and a linear read-out of the rows is a Fourier series in x.
    ///
    /// Why: openpi writes the state as numbers that a *pretrained* Gemma already reads. A
    /// backbone trained from scratch sees 256 unrelated random tokens instead, each met a few
    /// dozen times in a short run, and learns almost nothing about the ego speed from them
    /// (the demo's first BC policy did worse than a ridge regression on the same state). The
    /// code is only the initial value of those embedding rows; they stay trainable.
    pub fn number_code(width: usize) -> Vec<f32> {
        assert!(width >= 2 && width.is_multiple_of(2), "number code needs an even width, got {width}");
        let half = width / 2;
        let mut out = Vec::with_capacity(STATE_BINS * width);
        for bin in 0..STATE_BINS {
            let x = (bin as f64 + 0.5) / STATE_BINS as f64;
            for j in 0..half {
                let cycles = if half == 1 { 1.0 } else { 0.5 * 64f64.powf(j as f64 / (half - 1) as f64) };
                let phase = std::f64::consts::TAU * cycles * x;
                // 2·(sin² + cos²) = 2 per pair of entries, so each row has unit RMS.
                out.push((std::f64::consts::SQRT_2 * phase.sin()) as f32);
                out.push((std::f64::consts::SQRT_2 * phase.cos()) as f32);
            }
        }
        out
    }
}

impl Default for BuiltinVocab {
    fn default() -> Self {
        Self::new()
    }
}

impl Tokenizer for BuiltinVocab {
    fn encode_with_bos(&self, text: &str) -> Result<Vec<u32>, TokenizerError> {
        let mut ids = vec![Self::BOS];
        // Split on spaces, keeping ',' ';' and '\n' as their own tokens.
        let spaced = text.replace(',', " , ").replace(';', " ; ").replace('\n', " \n ");
        for piece in spaced.split(' ').filter(|p| !p.is_empty()) {
            ids.push(self.id(piece));
        }
        Ok(ids)
    }

    fn pad_id(&self) -> u32 {
        Self::PAD
    }

    fn vocab_size(&self) -> usize {
        Self::SIZE
    }
}

/// The real PaliGemma tokenizer (or any HF `tokenizer.json`): BOS id 2, PAD id 0 in PaliGemma.
pub struct HfTokenizer {
    inner: tokenizers::Tokenizer,
    bos_id: u32,
    pad_id: u32,
}

impl HfTokenizer {
    pub fn from_file(path: &Path) -> Result<Self, TokenizerError> {
        let inner = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| TokenizerError::Load { path: path.display().to_string(), message: e.to_string() })?;
        let bos_id = inner.token_to_id("<bos>").unwrap_or(2);
        let pad_id = inner.token_to_id("<pad>").unwrap_or(0);
        Ok(Self { inner, bos_id, pad_id })
    }
}

impl Tokenizer for HfTokenizer {
    fn encode_with_bos(&self, text: &str) -> Result<Vec<u32>, TokenizerError> {
        let enc = self
            .inner
            .encode(text, false)
            .map_err(|e| TokenizerError::Encode { text: text.into(), message: e.to_string() })?;
        let mut ids = vec![self.bos_id];
        ids.extend_from_slice(enc.get_ids());
        Ok(ids)
    }

    fn pad_id(&self) -> u32 {
        self.pad_id
    }

    fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digitize_matches_numpy() {
        // np.digitize(x, np.linspace(-1, 1, 257)[:-1]) - 1 for these x (computed by hand:
        // bin = floor((x + 1) * 128), clipped to [0, 255]).
        for (x, bin) in [
            (-1.0, 0),
            (-0.999, 0),
            (-0.99, 1),
            (0.0, 128),
            (0.5, 192),
            (0.9921875, 255),
            (1.0, 255),
            (3.0, 255),
            (-7.0, 0),
        ] {
            assert_eq!(discretize(x), bin, "x = {x}");
        }
    }

    #[test]
    fn prompt_has_the_openpi_shape() {
        let p = prompt_text("turn_left", &[0.0, -1.0, 1.0]);
        assert_eq!(p, "Task: turn left, State: 128 0 255;\nAction: ");
    }

    #[test]
    fn builtin_vocab_tokenizes_every_prompt_word_and_pads() {
        let v = BuiltinVocab::new();
        let t = v.encode_padded(&prompt_text("change lane right", &[0.1, 0.2, -0.3, 0.9]), 24).unwrap();
        assert_eq!(t.ids[0], BuiltinVocab::BOS);
        let n = t.mask.iter().filter(|m| **m).count();
        assert!(
            t.ids[..n].iter().all(|id| *id != BuiltinVocab::UNK),
            "{:?}",
            t.ids.iter().map(|i| v.word(*i)).collect::<Vec<_>>()
        );
        assert!(t.ids[n..].iter().all(|id| *id == BuiltinVocab::PAD));
        assert!((t.ids.iter().max().copied().unwrap() as usize) < BuiltinVocab::SIZE);
        assert!(v.encode_padded("Task: drive", 2).is_err());
    }

    #[test]
    fn the_number_code_is_smooth_in_the_bin_and_has_unit_rms() {
        let w = 128;
        let code = BuiltinVocab::number_code(w);
        assert_eq!(code.len(), STATE_BINS * w);
        let row = |b: usize| &code[b * w..(b + 1) * w];
        let cos = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x * y) as f64).sum::<f64>() / w as f64;
        for b in [0, 77, 255] {
            assert!((cos(row(b), row(b)) - 1.0).abs() < 1e-5, "bin {b} is not unit RMS");
        }
        // Similarity falls with the distance between bins.
        let (near, mid, far) = (cos(row(100), row(101)), cos(row(100), row(116)), cos(row(100), row(228)));
        assert!(near > 0.9 && near > mid && mid > far, "near {near}, mid {mid}, far {far}");
        assert!(far.abs() < 0.2, "distant bins should be near-orthogonal, got {far}");
        // The ids the code is written to are the bin tokens.
        let v = BuiltinVocab::new();
        assert_eq!(v.word(BuiltinVocab::FIRST_BIN), "0");
        assert_eq!(v.word(BuiltinVocab::FIRST_BIN + 255), "255");
    }
}

#[cfg(test)]
mod hf_tests {
    use super::*;

    /// A real `tokenizer.json` (word-level, whitespace pre-tokenizer) written by the `tokenizers`
    /// crate, loaded through the same path as PaliGemma's.
    #[test]
    fn loads_a_tokenizer_json_and_encodes_with_bos() {
        use tokenizers::models::wordlevel::WordLevel;
        use tokenizers::pre_tokenizers::whitespace::Whitespace;
        let vocab: std::collections::HashMap<String, u32> =
            [("<pad>", 0), ("<unk>", 1), ("<bos>", 2), ("Task", 3), (":", 4), ("turn", 5), ("left", 6)]
                .iter()
                .map(|(k, v)| (k.to_string(), *v))
                .collect();
        let model = WordLevel::builder().vocab(vocab.into_iter().collect()).unk_token("<unk>".into()).build().unwrap();
        let mut tok = tokenizers::Tokenizer::new(model);
        tok.with_pre_tokenizer(Some(Whitespace {}));
        let dir = std::env::temp_dir().join(format!("pidrive-tok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tokenizer.json");
        tok.save(&path, false).unwrap();
        let hf = HfTokenizer::from_file(&path).unwrap();
        let t = hf.encode_padded("Task: turn left", 8).unwrap();
        assert_eq!(t.ids, vec![2, 3, 4, 5, 6, 0, 0, 0]);
        assert_eq!(t.mask, vec![true, true, true, true, true, false, false, false]);
        assert!(HfTokenizer::from_file(&dir.join("missing.json")).is_err());
        std::fs::remove_dir_all(dir).unwrap();
    }
}
