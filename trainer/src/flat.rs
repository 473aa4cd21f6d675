//! The model's parameters as one flat f32 buffer in module visit order.
//!
//! Visit order (not `ParamId`, which differs between processes) fixes where each parameter
//! lives, so gradients can be reduced as one buffer and the optimiser state saved by path.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::prelude::*;

pub use sampo_checkpoint::{ParamLayout, ParamSpec};

#[derive(Default)]
struct PathStack(Vec<(String, String)>);

impl PathStack {
    fn path(&self) -> String {
        self.0.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(".")
    }
    /// Decay only the weights of linear and convolution layers.
    fn decays(&self) -> bool {
        matches!(self.0.last(), Some((name, ty)) if name == "weight" && (ty == "Struct:Linear" || ty == "Struct:Conv2d"))
    }
}

struct LayoutVisitor {
    stack: PathStack,
    layout: ParamLayout,
}

impl ModuleVisitor for LayoutVisitor {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.stack.0.push((name.to_string(), container_type.to_string()));
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.stack.0.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let shape = param.shape().dims::<D>().to_vec();
        let module = self.stack.0.last().map(|(_, ty)| ty.trim_start_matches("Struct:").to_string()).unwrap_or_default();
        let spec = ParamSpec { path: self.stack.path(), offset: self.layout.total, decay: self.stack.decays(), shape, module };
        self.layout.total += spec.len();
        self.layout.params.push(spec);
    }
}

/// The layout of a module's float parameters.
pub fn layout<M: Module>(module: &M) -> ParamLayout {
    let mut v = LayoutVisitor { stack: PathStack::default(), layout: ParamLayout { params: vec![], total: 0 } };
    module.visit(&mut v);
    v.layout
}

struct ValueGatherer(Vec<f32>);

impl ModuleVisitor for ValueGatherer {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.extend(sampo_ops::device::download(param.val()));
    }
}

/// The module's parameter values, flat, in visit order.
pub fn gather_values<M: Module>(module: &M) -> Vec<f32> {
    let mut g = ValueGatherer(Vec::new());
    module.visit(&mut g);
    g.0
}

struct Scatter<'a> {
    values: &'a [f32],
    offset: usize,
}

impl ModuleMapper for Scatter<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let shape = tensor.shape();
        let n = shape.num_elements();
        let data = TensorData::new(self.values[self.offset..self.offset + n].to_vec(), shape);
        self.offset += n;
        let mut value = Tensor::<D>::from_data(data, &tensor.device());
        if tensor.is_require_grad() {
            value = value.require_grad();
        }
        Param::from_mapped_value(id, value, mapper)
    }
}

/// Writes flat values back into the module's parameters (same visit order as [`layout`]).
pub fn scatter_values<M: Module>(module: M, values: &[f32]) -> M {
    let mut s = Scatter { values, offset: 0 };
    let module = module.map(&mut s);
    assert_eq!(s.offset, values.len(), "flat buffer does not match the module");
    module
}

struct GradGatherer<'a> {
    grads: &'a GradientsParams,
    parts: Vec<Tensor<1>>,
    device: Device,
}

impl ModuleVisitor for GradGatherer<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let n = param.shape().num_elements();
        self.parts.push(match self.grads.get::<D>(param.id) {
            // Reduced-precision weights have reduced-precision gradients; the flat buffer
            // is f32 (`flat_f32` converts them).
            Some(g) => g.reshape([n]),
            None => Tensor::zeros([n], &self.device),
        });
    }
}

/// Gradients of the module's parameters as one flat f32 `[total]` tensor on `device`, in
/// visit order (zeros where the loss did not reach a parameter, e.g. an unused Phi).
pub fn gather_grads<M: Module>(module: &M, grads: &GradientsParams, device: &Device) -> Tensor<1> {
    let mut g = GradGatherer { grads, parts: Vec::new(), device: device.clone() };
    module.visit(&mut g);
    sampo_ops::adamw::flat_f32(g.parts)
}

struct ViewScatter {
    weights: Tensor<1>,
    offset: usize,
}

impl ModuleMapper for ViewScatter {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let shape = tensor.shape();
        let n = shape.num_elements();
        let mut value = self.weights.clone().slice(self.offset..self.offset + n).reshape(shape);
        self.offset += n;
        if tensor.is_require_grad() {
            // The flat buffer lives outside the autodiff graph; each parameter re-enters it.
            value = value.autodiff().require_grad();
        }
        Param::from_mapped_value(id, value, mapper)
    }
}

/// The module's parameters as views of `weights` (a flat buffer on their device, in their
/// precision and [`layout`]'s order), so that refilling `weights` in place updates them all
/// (see `sampo_ops::device::refill`). Cast once from f32 master weights, it makes bf16 weights
/// in one kernel where a cast per parameter would be one launch each.
pub fn scatter_views<M: Module>(module: M, weights: &Tensor<1>) -> M {
    module.map(&mut ViewScatter { weights: weights.clone(), offset: 0 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::FloatDType;

    /// The flat gather holds each parameter's gradient at its offset; both scatters write the
    /// values back where the gather of values reads them.
    #[test]
    fn gather_and_scatter_by_hand() {
        let _rng = crate::lock_backend_rng();
        let device = Device::flex().autodiff();
        let model: Linear = LinearConfig::new(3, 2).init(&device);
        let x = Tensor::<2>::from_data([[1.0f32, -2.0, 0.5], [0.3, 0.1, -1.0]], &device);
        let loss = model.forward(x).square().sum();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let flat: Vec<f32> = gather_grads(&model, &grads, &device).into_data().try_into_vec().unwrap();
        let weight: Vec<f32> = grads.get::<2>(model.weight.id).unwrap().into_data().try_into_vec().unwrap();
        let bias: Vec<f32> = grads.get::<1>(model.bias.as_ref().unwrap().id).unwrap().into_data().try_into_vec().unwrap();
        let by_param = [weight, bias].concat();
        assert_eq!(flat, by_param);
        assert!(flat.iter().any(|g| *g != 0.0));
        let values: Vec<f32> = (0..8).map(|i| i as f32 * 0.25).collect();
        // The optimiser's flat buffer lives on the device without autodiff.
        let flat = Tensor::<1>::from_data(TensorData::new(values.clone(), [8]), &Device::flex());
        let moved = scatter_views(model.clone(), &flat);
        assert_eq!(gather_values(&moved), values);
        assert_eq!(gather_values(&scatter_values(model.clone(), &values)), values);
        // Cast to bf16 as a whole, each parameter holds its slice rounded to the nearest bf16
        // (ties to even).
        let values: Vec<f32> = (0..8).map(|i| 0.1 + i as f32 * 0.37).collect();
        let flat = Tensor::<1>::from_data(TensorData::new(values.clone(), [8]), &Device::flex());
        let want: Vec<f32> = values.iter().map(|&x| crate::bf16_rounded(x)).collect();
        assert_ne!(want, values, "values bf16 does not hold exactly");
        assert_eq!(gather_values(&scatter_views(model, &flat.cast(FloatDType::BF16))), want);
    }

    /// Parameters scattered as views of a LibTorch buffer read whatever is refilled into it,
    /// converted to their precision.
    #[cfg(feature = "tch")]
    #[allow(deprecated)] // burn's LibTorch backend (see the trainer's `tch` feature)
    #[test]
    fn refilled_weights_reach_the_parameters() {
        let _rng = crate::lock_backend_rng();
        let device = Device::libtorch();
        let model: Linear = LinearConfig::new(3, 2).init(&device.clone().autodiff());
        let flat = |x: f32| Tensor::<1>::from_data(TensorData::new((0..8).map(|i| x + i as f32 * 0.37).collect::<Vec<f32>>(), [8]), &device);
        for dtype in [FloatDType::F32, FloatDType::BF16] {
            let weights = flat(0.1).cast(dtype);
            let model = scatter_views(model.clone(), &weights);
            let next = flat(-2.3);
            assert!(sampo_ops::device::refill(&weights, &next), "LibTorch refills in place");
            let want: Vec<f32> = next.cast(dtype).into_data().convert::<f32>().try_into_vec().unwrap();
            assert_eq!(gather_values(&model), want, "{dtype:?}");
        }
    }
}
