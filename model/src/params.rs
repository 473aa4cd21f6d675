//! Parameter counts of the paper's model sizes, compared with its table B.

use burn::prelude::*;
use sampo_config::{TokenizerConfig, TransformerConfig};

use crate::{tokenizer::tokenizer, transformer::transformer};

/// Paper table B "Parameters" for S, B, L.
pub const PAPER_TABLE_B: [(&str, usize, f64); 3] = [("S", 12, 207e6), ("B", 16, 328e6), ("L", 20, 523e6)];
/// Paper table A: the 64 px tokenizer.
pub const PAPER_TOKENIZER_64PX: f64 = 114e6;

/// Parameters of the transformer of `cfg` over tokenizer `tok` (built lazily: no weights drawn).
pub fn transformer_params(cfg: &TransformerConfig, tok: &TokenizerConfig) -> usize {
    transformer(cfg, tok, &Device::flex()).num_params()
}

/// Parameters of the tokenizer of `tok`.
pub fn tokenizer_params(tok: &TokenizerConfig) -> usize {
    tokenizer(tok, &Device::flex()).num_params()
}
