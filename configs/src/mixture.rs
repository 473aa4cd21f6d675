use serde::{Deserialize, Serialize};

use crate::load::Check;

/// One dataset of a mixture (a row of paper table D).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// Folder name under the data root, e.g. `bridge`.
    pub name: String,
    /// Sampling weight; the mixture normalises weights to sum to 1.
    pub weight: f64,
    /// Frame stride of a clip; fractional strides (66.6) round per frame.
    #[serde(default = "default_step")]
    pub step: f64,
    /// Trajectory count as published (informational).
    #[serde(default)]
    pub trajectories: Option<u64>,
}

fn default_step() -> f64 {
    1.0
}

/// A weighted mixture of datasets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixtureConfig {
    /// The datasets, in a fixed order (their index enters the sampler's hash).
    pub datasets: Vec<DatasetSpec>,
}

impl MixtureConfig {
    /// Weights divided by their sum.
    pub fn normalised_weights(&self) -> Vec<f64> {
        let total: f64 = self.datasets.iter().map(|d| d.weight).sum();
        self.datasets.iter().map(|d| d.weight / total).collect()
    }

    pub(crate) fn check(&self, c: &mut Check) {
        c.require(!self.datasets.is_empty(), "datasets", "a mixture needs at least one dataset");
        for (i, d) in self.datasets.iter().enumerate() {
            c.require(d.weight >= 0.0 && d.weight.is_finite(), &format!("datasets[{i}].weight"), "must be >= 0");
            c.require(d.step > 0.0 && d.step.is_finite(), &format!("datasets[{i}].step"), "must be > 0");
            c.require(!d.name.is_empty(), &format!("datasets[{i}].name"), "must not be empty");
            if self.datasets[..i].iter().any(|o| o.name == d.name) {
                c.fail(&format!("datasets[{i}].name"), format!("`{}` is listed twice", d.name));
            }
        }
        let total: f64 = self.datasets.iter().map(|d| d.weight).sum();
        c.require(total > 0.0, "datasets", "weights sum to 0");
    }
}
