//! The named values a loss reports for the log, kept on the device: the step reads them back
//! in the one transfer that brings the gradient norm, instead of waiting for the GPU once per
//! value between the forward and the backward.

use burn::prelude::*;
use burn::tensor::FloatDType;
use sampo_checkpoint::metrics::{Metric, Metrics};

/// One logged field: a single value, or a list (one value per scale).
#[derive(Clone)]
enum Field {
    One(Tensor<1>),
    Each(Vec<Tensor<1>>),
}

/// Named one-element tensors, in the order they are logged.
#[derive(Default, Clone)]
pub struct LossParts(Vec<(String, Field)>);

impl LossParts {
    /// `name`: the value of the one-element `value`.
    pub fn one(mut self, name: &str, value: Tensor<1>) -> Self {
        self.0.push((name.to_string(), Field::One(value)));
        self
    }

    /// `name`: the list of the one-element `values`.
    pub fn each(mut self, name: &str, values: Vec<Tensor<1>>) -> Self {
        self.0.push((name.to_string(), Field::Each(values)));
        self
    }

    /// Every value in order, each [`readable`].
    pub(crate) fn tensors(&self) -> Vec<Tensor<1>> {
        self.0
            .iter()
            .flat_map(|(_, field)| match field {
                Field::One(t) => vec![readable(t.clone())],
                Field::Each(ts) => ts.iter().cloned().map(readable).collect(),
            })
            .collect()
    }

    /// The fields with `values`, read back from [`tensors`](Self::tensors) in its order.
    pub(crate) fn fields(&self, values: &[f32]) -> Metrics {
        let mut values = values.iter().map(|&v| Some(v as f64));
        let mut next = || values.next().expect("a value per part");
        self.0
            .iter()
            .map(|(name, field)| {
                let value = match field {
                    Field::One(_) => Metric::One(next()),
                    Field::Each(ts) => Metric::Each(ts.iter().map(|_| next()).collect()),
                };
                (name.clone(), value)
            })
            .collect()
    }
}

/// A one-element value as the step's read-back takes it: f32, outside the autodiff graph.
pub(crate) fn readable(value: Tensor<1>) -> Tensor<1> {
    value.inner().cast(FloatDType::F32).reshape([1])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values come back under their names in order, lists as lists, from the autodiff device
    /// and in bf16 alike.
    #[test]
    fn parts_round_trip_through_one_read() {
        let device = Device::flex();
        let v = |x: f32| Tensor::<1>::from_data([x], &device.clone().autodiff());
        let parts = LossParts::default().one("ce", v(2.5)).each("ce_scale", vec![v(1.0), v(0.5).cast(FloatDType::BF16)]).one("l1", v(-0.25));
        let tensors = parts.tensors();
        assert!(tensors.iter().all(|t| !t.is_autodiff() && t.dims() == [1]));
        let read: Vec<f32> = Tensor::cat(tensors, 0).into_data().try_into_vec().unwrap();
        let fields = serde_json::to_value(parts.fields(&read)).unwrap();
        assert_eq!(fields, serde_json::json!({ "ce": 2.5, "ce_scale": [1.0, 0.5], "l1": -0.25 }));
        assert_eq!(fields.as_object().unwrap().keys().collect::<Vec<_>>(), ["ce", "ce_scale", "l1"]);
    }
}
