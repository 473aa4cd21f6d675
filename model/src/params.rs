//! Parameter counts of the paper's model sizes, compared with its tables A and B.

use burn::prelude::*;
use sampo_config::{TokenizerConfig, TransformerConfig};

use crate::{tokenizer::tokenizer, transformer::transformer};

/// Paper table B "Parameters" for S, B, L.
pub const PAPER_TABLE_B: [(&str, usize, f64); 3] = [("S", 12, 207e6), ("B", 16, 328e6), ("L", 20, 523e6)];
/// Paper table A: the 64 px tokenizer.
pub const PAPER_TOKENIZER_64PX: f64 = 114e6;
/// Paper table A: the 256 px tokenizer.
pub const PAPER_TOKENIZER_256PX: f64 = 310e6;

/// Parameters of the transformer of `cfg` over tokenizer `tok` (built lazily: no weights drawn).
pub fn transformer_params(cfg: &TransformerConfig, tok: &TokenizerConfig) -> usize {
    transformer(cfg, tok, &Device::flex()).num_params()
}

/// Parameters of the tokenizer of `tok`.
pub fn tokenizer_params(tok: &TokenizerConfig) -> usize {
    tokenizer(tok, &Device::flex()).num_params()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tokenizer_config(name: &str) -> TokenizerConfig {
        let path = format!("{}/../configs/tokenizer/{name}.toml", env!("CARGO_MANIFEST_DIR"));
        toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    /// Table A: 114 M (64 px) and 310 M (256 px); ours carry the cross-attention at every
    /// resolution up to 32, 3 % and 1 % above.
    #[test]
    fn tokenizers_match_table_a() {
        for (name, paper, tolerance) in [("64px", PAPER_TOKENIZER_64PX, 0.04), ("256px", PAPER_TOKENIZER_256PX, 0.02)] {
            let n = tokenizer_params(&tokenizer_config(name)) as f64;
            assert!((n - paper).abs() / paper < tolerance, "{name}: {n} against table A's {paper}");
        }
    }
}
