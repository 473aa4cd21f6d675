//! Where each parameter lives in the flat f32 buffers of a train state.

use serde::{Deserialize, Serialize};

/// Where one parameter lives in the flat buffer.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamSpec {
    /// Module path, e.g. `blocks.0.fc1.weight`.
    pub path: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// First element in the flat buffer.
    pub offset: usize,
    /// AdamW weight decay applies (Linear and Conv2d weights; never norms, biases, embeddings).
    pub decay: bool,
    /// Type of the module holding it (`Linear`, `LayerNorm`, ...), which fixes its PyTorch
    /// name and layout in `model.safetensors`.
    #[serde(default)]
    pub module: String,
}

impl ParamSpec {
    /// Elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// `true` for a 0-element parameter.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Every float parameter of a module, in visit order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamLayout {
    /// Parameters in visit order.
    pub params: Vec<ParamSpec>,
    /// Total elements.
    pub total: usize,
}

impl ParamLayout {
    /// Elements that take weight decay and elements that do not.
    pub fn decay_counts(&self) -> (usize, usize) {
        let decayed: usize = self.params.iter().filter(|p| p.decay).map(ParamSpec::len).sum();
        (decayed, self.total - decayed)
    }

    /// 1 where weight decay applies, 0 elsewhere, one entry per element.
    pub fn decay_mask(&self) -> Vec<f32> {
        let mut mask = vec![0f32; self.total];
        for p in self.params.iter().filter(|p| p.decay) {
            mask[p.offset..p.offset + p.len()].fill(1.0);
        }
        mask
    }
}
