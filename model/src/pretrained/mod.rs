//! Frozen pretrained networks from the weights PyPI sdists ship (converted to safetensors by
//! `scripts/setup.sh`): LPIPS, which the tokenizer's perceptual loss and the evaluator share.

pub mod lpips;
pub mod weights;
