//! Tests of `torch.rs`, beside it so that the module itself reads as the code alone.

//! Each island against burn's composed op (`attention::reference`, `LayerNorm::forward`,
//! `GroupNorm::forward` and `silu`, `Conv2d::forward`, `loss::token_nll_reference`,
//! `Linear::forward`) on LibTorch's CPU device and, where there
//! is one, its GPU: outputs and the gradients of every input, attention (whole and chunked)
//! with one mask for the batch and one per sample, f32 and bf16; on the GPU also chunked
//! attention against SDPA at the training shapes; the fused AdamW against the host loop. `bash scripts/test.sh` runs them on the CPU (CI), `bash
//! bench/gpu.sh test` on the GPU machine.
use super::*;
use crate::attention::reference;
use burn::tensor::{DType, Device, Int, TensorData};
use rand::{Rng, SeedableRng};

fn devices() -> Vec<Device> {
    let mut devices = vec![Device::libtorch()];
    if tch::Cuda::is_available() {
        devices.push(Device::libtorch_cuda(0));
    }
    devices
}

fn random(shape: [usize; 4], scale: f32, seed: u64, device: &Device, dtype: DType) -> Tensor<4> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..shape.iter().product()).map(|_| scale * (rng.random::<f32>() * 2.0 - 1.0)).collect();
    Tensor::<4>::from_data(TensorData::new(v, shape), device).cast(dtype)
}

/// Block-causal over blocks of 1, 3 and 5 tokens; with `per_sample`, sample 1 also may not
/// see keys 1..4 (a withheld prompt), so the two samples' masks differ.
fn blocked(len: usize, per_sample: bool, device: &Device) -> Tensor<3, Bool> {
    let block = |i: usize| [1, 4, 9].iter().position(|&end| i < end).unwrap();
    let samples = if per_sample { 2 } else { 1 };
    let mut v = Vec::new();
    for s in 0..samples {
        for i in 0..len {
            for j in 0..len {
                v.push(block(j) > block(i) || (s == 1 && i >= 4 && (1..4).contains(&j)));
            }
        }
    }
    Tensor::<3, Bool>::from_data(TensorData::new(v, [samples, len, len]), device)
}

fn max_rel(got: Tensor<4>, want: Tensor<4>) -> f32 {
    let got: Vec<f32> = got.cast(DType::F32).to_data().convert::<f32>().try_to_vec().unwrap();
    let want: Vec<f32> = want.cast(DType::F32).to_data().convert::<f32>().try_to_vec().unwrap();
    let scale = want.iter().fold(0f32, |m, w| m.max(w.abs()));
    got.iter().zip(&want).fold(0f32, |m, (g, w)| m.max((g - w).abs())) / scale
}

/// Output and the q, k, v gradients of `Σ w·(attend(q, k, v) + 1)²`: the `+ 1` is where
/// burn would write in place into the output buffer torch saved, were it not pinned.
fn run(attend: impl Fn(Tensor<4>, Tensor<4>, Tensor<4>) -> Tensor<4>, [q, k, v]: &[Tensor<4>; 3], w: &Tensor<4>) -> [Tensor<4>; 4] {
    let [q, k, v] = [q, k, v].map(|t| t.clone().autodiff().require_grad());
    let out = attend(q.clone(), k.clone(), v.clone());
    let loss = (out.clone().add_scalar(1.0).powi_scalar(2) * w.clone()).sum();
    let grads = loss.backward();
    [out.detach(), q.grad(&grads).unwrap(), k.grad(&grads).unwrap(), v.grad(&grads).unwrap()]
}

#[test]
fn fused_attention_matches_the_composed_one() {
    let [b, h, len, d] = [2, 3, 9, 16];
    for device in devices() {
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::BF16, 3e-2)] {
            for per_sample in [false, true] {
                let qkv = [0, 1, 2].map(|s| random([b, h, len, d], 2.0, s, &device, dtype));
                let w = random([b, h, len, d], 1.0, 3, &device, dtype);
                let mask = blocked(len, per_sample, &device);
                let fused = run(|q, k, v| attention(&q, &k, &v, Some(&mask)).expect("LibTorch tensors take the island"), &qkv, &w);
                let composed = run(|q, k, v| reference(q, k, v, Some(mask.clone())), &qkv, &w);
                for (name, (got, want)) in ["out", "dq", "dk", "dv"].iter().zip(fused.into_iter().zip(composed)) {
                    let err = max_rel(got, want);
                    assert!(err <= tol, "{device:?} {dtype:?} per_sample={per_sample} {name}: {err:.2e}");
                }
            }
        }
    }
}

/// `Σ w·(out + 1)²`, whose gradient depends on the output (and the `+ 1` is where burn
/// would write in place into a buffer torch saved, were it not pinned).
fn loss_of<const D: usize>(out: Tensor<D>, w: Tensor<D>) -> Tensor<1> {
    (out.add_scalar(1.0).powi_scalar(2) * w).sum()
}

fn flat<const D: usize>(t: Tensor<D>) -> Tensor<4> {
    let n = t.shape().num_elements();
    t.reshape([1, 1, 1, n])
}

#[test]
fn fused_layer_norm_matches_burns() {
    for device in devices() {
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::BF16, 3e-2)] {
            let x = random([2, 5, 3, 24], 3.0, 0, &device, dtype);
            let w = random([2, 5, 3, 24], 1.0, 1, &device, dtype);
            let mut ln = burn::nn::LayerNormConfig::new(24).init(&device.clone().autodiff());
            ln.gamma = ln.gamma.map(|_| random([1, 1, 1, 24], 1.0, 2, &device, DType::F32).reshape([24]).add_scalar(1.0).autodiff().require_grad());
            let run = |fused: bool| {
                let ln = ln.clone();
                let x = x.clone().autodiff().require_grad();
                let (gamma, beta) = (ln.gamma.val().cast(dtype), ln.beta.as_ref().unwrap().val().cast(dtype));
                let out = if fused {
                    layer_norm(&x, gamma, beta, 1e-5).expect("LibTorch tensors take the island")
                } else {
                    let mut cast = ln.clone();
                    cast.gamma = cast.gamma.map(|g| g.cast(dtype));
                    cast.beta = cast.beta.map(|b| b.map(|b| b.cast(dtype)));
                    cast.forward(x.clone())
                };
                let grads = loss_of(out.clone(), w.clone()).backward();
                let gamma = ln.gamma.val().grad(&grads).unwrap();
                let beta = ln.beta.as_ref().unwrap().val().grad(&grads).unwrap();
                [flat(out.detach()), flat(x.grad(&grads).unwrap()), flat(gamma), flat(beta)]
            };
            for (name, (got, want)) in ["out", "dx", "dgamma", "dbeta"].iter().zip(run(true).into_iter().zip(run(false))) {
                let err = max_rel(got, want);
                assert!(err <= tol, "{device:?} {dtype:?} {name}: {err:.2e}");
            }
        }
    }
}

/// Torch's group norm (4 groups of 3 channels) and SiLU against burn's `GroupNorm` and
/// `silu`, called directly: the public wrappers take them on a GPU only.
#[test]
fn fused_group_norm_and_silu_match_burns() {
    for device in devices() {
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::BF16, 3e-2)] {
            let x = random([2, 12, 5, 6], 3.0, 0, &device, dtype);
            let w = random([2, 12, 5, 6], 1.0, 1, &device, dtype);
            let mut gn = burn::nn::GroupNormConfig::new(4, 12).with_epsilon(1e-6).init(&device.clone().autodiff());
            gn.gamma = gn.gamma.map(|g| g.map(|_| random([1, 1, 1, 12], 1.0, 2, &device, DType::F32).reshape([12]).add_scalar(1.0).autodiff().require_grad()));
            gn.beta = gn.beta.map(|b| b.map(|_| random([1, 1, 1, 12], 1.0, 3, &device, DType::F32).reshape([12]).autodiff().require_grad()));
            let run = |fused: bool| {
                let x = x.clone().autodiff().require_grad();
                let (gamma, beta) = (gn.gamma.as_ref().unwrap().val(), gn.beta.as_ref().unwrap().val());
                let out = if fused {
                    let normed = group_norm(&x, 4, gamma.clone().cast(dtype), beta.clone().cast(dtype), 1e-6).expect("LibTorch tensors take the island");
                    silu(&normed).expect("LibTorch tensors take the island")
                } else {
                    let mut cast = gn.clone();
                    cast.gamma = cast.gamma.map(|g| g.map(|g| g.cast(dtype)));
                    cast.beta = cast.beta.map(|b| b.map(|b| b.cast(dtype)));
                    burn::tensor::activation::silu(cast.forward(x.clone()))
                };
                let grads = loss_of(out.clone(), w.clone()).backward();
                [out.detach(), x.grad(&grads).unwrap(), flat(gamma.grad(&grads).unwrap()), flat(beta.grad(&grads).unwrap())]
            };
            for (name, (got, want)) in ["out", "dx", "dgamma", "dbeta"].iter().zip(run(true).into_iter().zip(run(false))) {
                let err = max_rel(got, want);
                assert!(err <= tol, "{device:?} {dtype:?} {name}: {err:.2e}");
            }
        }
    }
}

/// Torch's `conv2d` against burn's `Conv2d` (3×3 padded by 1 at strides 1 and 2, and a 1×1
/// without bias), called directly: the public wrapper takes it on a GPU only.
#[test]
fn fused_conv2d_matches_burns() {
    let _rng = crate::testing::lock_backend_rng();
    for device in devices() {
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::BF16, 3e-2)] {
            for (kernel, stride, pad, bias) in [(3, 1, 1, true), (3, 2, 1, true), (1, 1, 0, false)] {
                let x = random([2, 6, 9, 8], 1.0, 0, &device, dtype);
                let conv = burn::nn::conv::Conv2dConfig::new([6, 4], [kernel, kernel])
                    .with_stride([stride, stride])
                    .with_padding(burn::nn::PaddingConfig2d::Explicit(pad, pad, pad, pad))
                    .with_bias(bias)
                    .init(&device.clone().autodiff());
                let run = |fused: bool| {
                    let x = x.clone().autodiff().require_grad();
                    let (weight, b) = (conv.weight.val(), conv.bias.as_ref().map(|b| b.val()));
                    let out = if fused {
                        let cast_bias = b.clone().map(|b| b.cast(dtype));
                        conv2d(&x, &weight.clone().cast(dtype), cast_bias.as_ref(), [stride; 2], [pad; 2], [1, 1], 1).expect("LibTorch tensors take the island")
                    } else {
                        let mut cast = conv.clone();
                        cast.weight = cast.weight.map(|w| w.cast(dtype));
                        cast.bias = cast.bias.map(|b| b.map(|b| b.cast(dtype)));
                        cast.forward(x.clone())
                    };
                    let w = random(out.dims(), 1.0, 1, &device, dtype);
                    let grads = loss_of(out.clone(), w).backward();
                    let db = b.map(|b| flat(b.grad(&grads).unwrap()));
                    [Some(out.detach()), Some(x.grad(&grads).unwrap()), Some(weight.grad(&grads).unwrap()), db]
                };
                for (name, (got, want)) in ["out", "dx", "dweight", "dbias"].iter().zip(run(true).into_iter().zip(run(false))) {
                    let (Some(got), Some(want)) = (got, want) else { continue };
                    let err = max_rel(got, want);
                    assert!(err <= tol, "{device:?} {dtype:?} {kernel}x{kernel} stride {stride} {name}: {err:.2e}");
                }
            }
        }
    }
}

/// The fused kernels' launches on `device` so far; `None` where it has none to run.
fn kernel_launches(device: &Device) -> Option<u64> {
    match crate::kernels::status(device)? {
        crate::kernels::FusedKernels::Compiled { launches } => Some(launches),
        crate::kernels::FusedKernels::Unavailable(why) => panic!("the fused kernels on {device:?}: {why}"),
    }
}

/// The loss and its gradient against burn's log-softmax on the same values (bf16 logits
/// against the f32 reference of their values: torch takes the log-softmax in f32 either
/// way), tracked and, for the loss, untracked; a vocabulary a thread takes one column of (33)
/// and one it takes several of (64). On a GPU build's GPU the backward is the fused kernel's.
#[test]
fn fused_cross_entropy_matches_burns() {
    for device in devices() {
        for ((dtype, grad_tol), vocab) in [(DType::F32, 1e-5), (DType::BF16, 1e-2)].into_iter().flat_map(|d| [(d, 33), (d, 64)]) {
            let logits = random([2, 7, 1, vocab], 4.0, 0, &device, dtype).reshape([2, 7, vocab]);
            let targets: Vec<i64> = (0..14).map(|i| (i * 5 % vocab) as i64).collect();
            let targets = Tensor::<2, Int>::from_data(TensorData::new(targets, [2, 7]), &device);
            let w = random([1, 1, 2, 7], 1.0, 1, &device, DType::F32).reshape([2, 7]);
            let run = |fused: bool| {
                let logits = if fused { logits.clone() } else { logits.clone().cast(DType::F32) }.autodiff().require_grad();
                let nll = if fused {
                    token_nll(&logits, &targets).expect("LibTorch tensors take the node")
                } else {
                    crate::loss::token_nll_reference(logits.clone(), targets.clone())
                };
                let launched = kernel_launches(&device);
                let grads = loss_of(nll.clone(), w.clone()).backward();
                let dlogits = logits.grad(&grads).unwrap();
                if fused {
                    assert_eq!(dlogits.dtype(), dtype, "the gradient comes back in the logits' precision");
                    assert!(launched.is_none_or(|before| kernel_launches(&device) > Some(before)), "the backward ran the fused kernel");
                }
                [flat(nll.detach()), flat(dlogits)]
            };
            let [nll, dlogits] = run(true);
            let [want_nll, want_dlogits] = run(false);
            let untracked = token_nll(&logits, &targets).expect("plain LibTorch tensors take the node");
            for (name, got, want, tol) in
                [("nll", nll, want_nll.clone(), 1e-5), ("dlogits", dlogits, want_dlogits, grad_tol), ("untracked nll", flat(untracked), want_nll, 1e-5)]
            {
                let err = max_rel(got, want);
                assert!(err <= tol, "{device:?} {dtype:?} vocab {vocab} {name}: {err:.2e}");
            }
        }
    }
}

#[test]
fn untracked_tensors_take_the_island_too() {
    for device in devices() {
        let [q, k, v] = [0, 1, 2].map(|s| random([2, 2, 9, 8], 2.0, s, &device, DType::F32));
        let mask = blocked(9, true, &device);
        let fused = attention(&q, &k, &v, Some(&mask)).expect("plain LibTorch tensors take the island");
        assert!(max_rel(fused, reference(q, k, v, Some(mask))) <= 1e-5, "{device:?}");
    }
}

/// Three AdamW steps of torch's fused kernel against the host loop (itself tested against
/// torch.optim.AdamW), with weight decay on part of the buffer: master weights and both
/// moments within float rounding.
#[test]
fn torch_adamw_matches_the_host_update() {
    // The second step's gradient clipped (torch's kernel unscales it), the third's clipped
    // while another tensor shares its buffer (scaled into a new one first) and the state in
    // new buffers, the fourth's scaled up (a factor above 1 is applied too, not taken for "no
    // factor"). The steps in between update the same buffers through the views kept.
    let factor = |t| match t {
        1 => 1.0,
        4 => 2.0,
        _ => 0.3,
    };
    let step = |t| AdamWStep { lr: 1e-2, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1, t, grad_factor: factor(t) };
    let on_flex = |t: &Tensor<1>| Tensor::<1>::from_data(t.to_data(), &Device::flex());
    for device in devices() {
        let buffer = |seed, scale| random([1, 1, 4, 25], scale, seed, &device, DType::F32).reshape([100]);
        // Decay on two runs with a gap between: two groups, three views for torch's kernel.
        let flags: Vec<f32> = (0..100).map(|i| if i < 40 || (70..90).contains(&i) { 1.0 } else { 0.0 }).collect();
        let decay = DecayMask::new(&flags, &device);
        let host_decay = DecayMask::new(&flags, &Device::flex());
        let zeros = Tensor::<1>::zeros([100], &device);
        let mut fused = [buffer(0, 1.0), zeros.clone(), zeros];
        let mut host = fused.each_ref().map(on_flex);
        for t in 1..=4 {
            let g = buffer(t, 0.5);
            let on_host = on_flex(&g);
            let sharer = (t == 3).then(|| g.clone());
            if t == 3 {
                // As from a checkpoint: the same values in new buffers, which the views kept
                // from the updates before are not views of.
                fused = fused.map(|b| Tensor::<1>::from_data(b.to_data(), &device));
            }
            let Ok(updated) = adamw(fused, g, &decay, step(t)) else { panic!("LibTorch tensors take torch's update") };
            drop(sharer);
            fused = updated;
            host = crate::adamw::update(host, on_host, &host_decay, step(t));
        }
        let host = host.map(|t| Tensor::<1>::from_data(t.into_data(), &device));
        for (name, (got, want)) in ["master", "m", "v"].iter().zip(fused.into_iter().zip(host)) {
            let err = max_rel(flat(got), flat(want));
            assert!(err <= 1e-6, "{device:?} {name}: {err:.2e}");
        }
    }
    let flex = Tensor::<1>::zeros([3], &Device::flex());
    assert!(adamw([flex.clone(), flex.clone(), flex.clone()], flex, &DecayMask::new(&[1.0; 3], &Device::flex()), step(1)).is_err());
}

/// Torch's dropout as a node: each output is 0 or `x / (1 − p)`, about `p` of them 0;
/// the gradient of `Σ w·y` is `w / (1 − p)` where `x` was kept and 0 where it was dropped;
/// a seed draws one mask. Through the layer, a plain tensor or a frozen layer pass `x` on
/// unchanged.
#[test]
fn torch_dropout_keeps_scales_and_drops_as_defined() {
    let _rng = crate::testing::lock_backend_rng();
    let p = 0.25;
    let scale = 1.0 / (1.0 - p as f32);
    for device in devices() {
        for (dtype, tol) in [(DType::F32, 1e-6), (DType::BF16, 1e-2)] {
            let x = random([4, 8, 32, 64], 2.0, 0, &device, dtype);
            let w = random([4, 8, 32, 64], 1.0, 1, &device, dtype);
            let run = |seed| {
                crate::device::seed(&device, seed);
                let x = x.clone().autodiff().require_grad();
                let y = dropout(&x, p).expect("LibTorch tensors take the node");
                let grads = (y.clone() * w.clone()).sum().backward();
                (y.detach(), x.grad(&grads).unwrap())
            };
            let ((y, dx), (again, _)) = (run(3), run(3));
            let values = |t: Tensor<4>| t.cast(DType::F32).to_data().convert::<f32>().try_to_vec::<f32>().unwrap();
            assert_eq!(values(y.clone()), values(again), "{dtype:?}: one seed, two masks");
            let (xs, ws, ys, dxs) = (values(x.clone()), values(w), values(y), values(dx));
            let mut dropped = 0;
            for (((x, w), y), dx) in xs.iter().zip(&ws).zip(&ys).zip(&dxs) {
                if *y == 0.0 && *x != 0.0 {
                    dropped += 1;
                    assert_eq!(*dx, 0.0, "{dtype:?}: a dropped value passed a gradient");
                } else {
                    assert!((y - x * scale).abs() <= tol * (x * scale).abs(), "{dtype:?}: kept {x} became {y}");
                    assert!((dx - w * scale).abs() <= tol * (w * scale).abs().max(1e-3), "{dtype:?}: gradient {dx} for weight {w}");
                }
            }
            let share = dropped as f64 / xs.len() as f64;
            // 65 536 draws: the share's standard deviation is 0.0017.
            assert!((share - p).abs() < 0.01, "{dtype:?}: dropped {share}");

            let layer = burn::nn::DropoutConfig::new(p).init();
            let untouched = |out: Tensor<4>| assert_eq!(values(out), xs, "{dtype:?}: dropout outside training");
            untouched(crate::dropout::forward(&layer, x.clone()));
            untouched(crate::dropout::forward(&burn::module::Module::freeze(layer.clone()), x.clone().autodiff()).inner());
        }
    }
}

/// torch's `linear` against burn's `Linear::forward`: output and the gradients of input,
/// weight and bias, with and without a bias, f32 and bf16.
#[test]
fn torch_linear_matches_burns() {
    let _rng = crate::testing::lock_backend_rng();
    for device in devices() {
        for (dtype, tol) in [(DType::F32, 1e-5), (DType::BF16, 3e-2)] {
            for with_bias in [true, false] {
                let tracked = device.clone().autodiff();
                let mut layer: burn::nn::Linear = burn::nn::LinearConfig::new(24, 10).with_bias(with_bias).init(&tracked);
                layer.weight = layer.weight.map(|_| random([1, 1, 24, 10], 0.5, 2, &device, dtype).reshape([24, 10]).autodiff().require_grad());
                layer.bias = layer.bias.map(|b| b.map(|_| random([1, 1, 1, 10], 0.5, 3, &device, dtype).reshape([10]).autodiff().require_grad()));
                let x = random([2, 3, 5, 24], 2.0, 0, &device, dtype);
                let w = random([2, 3, 5, 10], 1.0, 1, &device, dtype);
                let run = |fused: bool| {
                    let x = x.clone().autodiff().require_grad();
                    let out = if fused {
                        linear(&x, &layer.weight.val(), layer.bias.as_ref().map(|b| b.val()).as_ref()).expect("LibTorch tensors take the island")
                    } else {
                        layer.forward(x.clone())
                    };
                    let grads = loss_of(out.clone(), w.clone()).backward();
                    let mut got = vec![flat(out.detach()), flat(x.grad(&grads).unwrap()), flat(layer.weight.val().grad(&grads).unwrap())];
                    got.extend(layer.bias.as_ref().map(|b| flat(b.val().grad(&grads).unwrap())));
                    got
                };
                for (name, (got, want)) in ["out", "dx", "dweight", "dbias"].iter().zip(run(true).into_iter().zip(run(false))) {
                    let err = max_rel(got, want);
                    assert!(err <= tol, "{device:?} {dtype:?} bias={with_bias} {name}: {err:.2e}");
                }
            }
        }
    }
}

/// Chunked attention in one torch island against burn's composed attention under the
/// whole mask, outputs and gradients, f32 and bf16, a mask for the batch and one per sample.
#[test]
fn chunked_attention_matches_the_whole_mask() {
    use crate::mask::{token_levels, SequenceMask};
    let levels = token_levels(4, &[1, 2, 3], 3);
    let len = levels.len();
    for device in devices() {
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::BF16, 3e-2)] {
            for hidden in [0..0, 1..3] {
                let mask = SequenceMask::block_causal(&levels, &[4, 4 + 14, 4 + 28], &device).hide_keys(hidden.clone(), &[true, false]);
                assert_eq!(mask.chunks.len(), 4, "the context and three frames");
                let qkv = [0, 1, 2].map(|s| random([2, 3, len, 16], 2.0, s, &device, dtype));
                let w = random([2, 3, len, 16], 1.0, 3, &device, dtype);
                let chunked = run(|q, k, v| chunked_attention(&q, &k, &v, &mask.chunks).expect("LibTorch tensors take the island"), &qkv, &w);
                let whole = run(|q, k, v| reference(q, k, v, Some(mask.blocked.clone())), &qkv, &w);
                for (name, (got, want)) in ["out", "dq", "dk", "dv"].iter().zip(chunked.into_iter().zip(whole)) {
                    let err = max_rel(got, want);
                    assert!(err <= tol, "{device:?} {dtype:?} hidden {hidden:?} {name}: {err:.2e}");
                }
            }
        }
    }
}

/// The packed island (heads split, attended and merged by torch from the fused projection)
/// against burn's slices of it under the whole mask: output and the projection's gradient,
/// under one chunk with a per-sample mask, and under four chunks with a hidden key.
#[test]
fn qkv_attention_matches_burns_slices() {
    use crate::attention::{merge_heads, unpack_heads};
    use crate::mask::{token_levels, SequenceMask};
    let levels = token_levels(4, &[1, 2, 3], 3);
    let len = levels.len();
    let (heads, width) = (3, 48);
    for device in devices() {
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::BF16, 3e-2)] {
            let whole = SequenceMask::block_causal(&levels, &[], &device).hide_keys(1..3, &[true, false]);
            let chunked = SequenceMask::block_causal(&levels, &[4, 4 + 14, 4 + 28], &device).hide_keys(1..3, &[true, false]);
            for mask in [whole, chunked] {
                let qkv = random([1, 2, len, 3 * width], 2.0, 5, &device, dtype).reshape([2, len, 3 * width]);
                let w = random([1, 2, len, width], 1.0, 6, &device, dtype).reshape([2, len, width]);
                let run = |attend: &dyn Fn(Tensor<3>) -> Tensor<3>| {
                    let qkv = qkv.clone().autodiff().require_grad();
                    let out = attend(qkv.clone());
                    let grads = loss_of(out.clone(), w.clone()).backward();
                    [flat(out.detach()), flat(qkv.grad(&grads).unwrap())]
                };
                let got = run(&|qkv| qkv_attention(&qkv, heads, &mask.chunks).expect("LibTorch tensors take the island"));
                let want = run(&|qkv| {
                    let [q, k, v] = unpack_heads(qkv, heads);
                    merge_heads(reference(q, k, v, Some(mask.blocked.clone())))
                });
                for (name, (got, want)) in ["out", "dqkv"].iter().zip(got.into_iter().zip(want)) {
                    let err = max_rel(got, want);
                    assert!(err <= tol, "{device:?} {dtype:?} {} chunks {name}: {err:.2e}", mask.chunks.len());
                }
            }
        }
    }
}

/// The same at SAMPO's training shapes (the 64 px layout: 2 × 256 context tokens, 14
/// frames of 91; 12 heads of 64) on the GPU, against torch's SDPA under the whole mask,
/// with chunks of 1 and 3 future frames and with all future frames in one.
#[test]
fn chunked_attention_matches_sdpa_at_training_shapes() {
    use crate::mask::{token_levels, SequenceMask};
    if !tch::Cuda::is_available() {
        return;
    }
    let device = Device::libtorch_cuda(0);
    let levels = token_levels(512, &[1, 2, 3, 4, 5, 6], 14);
    let len = levels.len();
    for (dtype, tol) in [(DType::F32, 1e-3), (DType::BF16, 3e-2)] {
        for frames in [1, 3, 14] {
            let cuts: Vec<usize> = std::iter::once(512).chain((frames..14).step_by(frames).map(|f| 512 + 91 * f)).collect();
            let mask = SequenceMask::block_causal(&levels, &cuts, &device);
            let qkv = [0, 1, 2].map(|s| random([2, 12, len, 64], 2.0, s, &device, dtype));
            let w = random([2, 12, len, 64], 1.0, 3, &device, dtype);
            let chunked = run(|q, k, v| chunked_attention(&q, &k, &v, &mask.chunks).expect("CUDA tensors take the island"), &qkv, &w);
            let sdpa = run(|q, k, v| attention(&q, &k, &v, Some(&mask.blocked)).expect("CUDA tensors take the island"), &qkv, &w);
            for (name, (got, want)) in ["out", "dq", "dk", "dv"].iter().zip(chunked.into_iter().zip(sdpa)) {
                let err = max_rel(got, want);
                assert!(err <= tol, "{dtype:?} {frames} frames per chunk {name}: {err:.2e}");
            }
        }
    }
}

/// The gather of bf16 and f32 parts (runs of each) into an f32 buffer equals casting each and
/// concatenating.
#[test]
fn cat_f32_converts_as_it_copies() {
    for device in devices() {
        let parts = vec![
            random([1, 1, 1, 7], 1.0, 0, &device, DType::BF16).reshape([7]),
            random([1, 1, 1, 4], 1.0, 4, &device, DType::BF16).reshape([4]),
            random([1, 1, 1, 5], 1.0, 1, &device, DType::F32).reshape([5]),
            random([1, 1, 1, 6], 1.0, 5, &device, DType::F32).reshape([6]),
            random([1, 1, 1, 3], 1.0, 2, &device, DType::BF16).reshape([3]),
        ];
        let want = Tensor::cat(parts.iter().map(|p| p.clone().cast(DType::F32)).collect(), 0);
        let got = cat_f32(&parts).expect("plain LibTorch tensors");
        assert_eq!(got.dtype(), DType::F32);
        assert_eq!(got.to_data().try_to_vec::<f32>().unwrap(), want.to_data().try_to_vec::<f32>().unwrap());
    }
}

/// What another thread queues on its side stream, uploads included, behind a long matmul
/// there, and waits for there, is whole when this thread reads it on its own idle stream
/// (without the wait the read would race the side stream); and it is what the same ops
/// make on this thread's stream.
#[test]
fn side_stream_work_is_whole_once_waited_for() {
    for device in devices() {
        let values: Vec<f32> = (0..1 << 20).map(|i| (i % 977) as f32 * 1e-3).collect();
        // Elementwise only: a scan or a matmul may round differently from run to run.
        let ops = |x: Tensor<1>| x.clone().exp() * x.clone().sin() + x.sqrt();
        let want = ops(crate::device::upload(&values, [values.len()], &device)).to_data();
        let side = device.clone();
        // About a millisecond of the GPU's time; little on the CPU, where nothing races.
        let len = if device == Device::libtorch() { 64 } else { 1024 };
        let (got, busy) = std::thread::spawn(move || {
            crate::device::use_side_stream(&side);
            let busy = random([16, 8, len, 64], 1.0, 0, &side, DType::F32);
            let busy = busy.clone().matmul(busy.swap_dims(2, 3)).sum();
            let got = ops(crate::device::upload(&values, [values.len()], &side));
            crate::device::sync_queued(&side);
            (got, busy)
        })
        .join()
        .unwrap();
        assert_eq!(got.to_data(), want, "{device:?}");
        assert!(busy.into_scalar::<f32>().is_finite());
    }
}

/// An upload equals `from_data`'s tensor: on the GPU through pinned memory, queued behind
/// a matmul and unaffected by the host buffer changing right after; on an autodiff device
/// a graph constant; on LibTorch's CPU device plain `from_data`.
#[test]
fn uploads_match_from_data() {
    for device in devices() {
        let mut values: Vec<f32> = (0..6000).map(|i| i as f32 * 0.5 - 7.0).collect();
        let want = Tensor::<3>::from_data(TensorData::new(values.clone(), [10, 20, 30]), &device).to_data();
        let busy = random([4, 4, 256, 64], 1.0, 0, &device, DType::F32);
        let busy = busy.clone().matmul(busy.swap_dims(2, 3));
        assert_eq!(upload(&values, [10, 20, 30], &device).is_some(), device != Device::libtorch(), "the pinned path on the GPU only");
        let got = crate::device::upload(&values, [10, 20, 30], &device);
        let tracked = crate::device::upload(&values, [10, 20, 30], &device.clone().autodiff());
        values.fill(f32::NAN);
        assert!(tracked.is_autodiff());
        assert_eq!(got.to_data(), want);
        assert_eq!(tracked.inner().to_data(), want);
        assert!(busy.slice([0..1, 0..1, 0..1, 0..1]).into_scalar::<f32>().is_finite());
    }
}

/// The clipping norm on LibTorch (torch's f32 norm, read back with the riders) against
/// flex's f64 sum of squares, the riders unchanged by the trip.
#[test]
fn clip_norm_comes_back_with_its_riders() {
    let values: Vec<f32> = (0..5000).map(|i| ((i * 37) % 101) as f32 * 0.01 - 0.5).collect();
    let on = |device: &Device| {
        let grad = Tensor::<1>::from_data(TensorData::new(values.clone(), [values.len()]), device);
        let riders = vec![Tensor::<1>::from_data([2.5f32], device), Tensor::<1>::from_data([-1.0f32, 0.125], device)];
        crate::adamw::clip_factor(&grad, 1.0, 1.0, riders)
    };
    let want = on(&Device::flex());
    for device in devices() {
        assert!(l2_norm(&Tensor::<1>::zeros([3], &device)).is_some(), "torch's norm on {device:?}");
        let got = on(&device);
        assert!((got.norm - want.norm).abs() < 1e-5 * want.norm, "{got:?} vs {want:?}");
        assert_eq!(got.riders, vec![2.5, -1.0, 0.125]);
    }
}

#[test]
fn other_backends_are_left_to_burn() {
    let device = Device::flex();
    let [q, k, v] = [0, 1, 2].map(|s| random([1, 1, 9, 4], 1.0, s, &device, DType::F32));
    assert!(attention(&q, &k, &v, None).is_none());
}

/// Work handed to torch's autograd thread gives its value back and a panic in it resumes in
/// the caller; on a GPU it runs on another thread, and a backward through islands (the fused
/// qkv attention, torch's linear) run there gives the caller's own gradients. On the CPU,
/// whose autograd runs on the calling thread, it runs here, through the same calls.
#[test]
fn backward_on_the_autograd_thread_is_the_callers() {
    let _rng = crate::testing::lock_backend_rng();
    let gpus: &[Option<usize>] = if tch::Cuda::is_available() { &[None, Some(0)] } else { &[None] };
    for &gpu in gpus {
        let here = std::thread::current().id();
        assert_eq!(on_autograd_thread(gpu, || std::thread::current().id()) == here, gpu.is_none(), "{gpu:?}");
        assert_eq!(on_autograd_thread(gpu, || 6 * 7), 42);
        let panic = std::panic::catch_unwind(|| on_autograd_thread(gpu, || panic!("inside the work"))).expect_err("the panic resumes");
        assert_eq!(panic.downcast_ref::<&str>(), Some(&"inside the work"), "{gpu:?}");
    }
    use crate::mask::{token_levels, SequenceMask};
    for device in devices() {
        let levels = token_levels(4, &[1, 2, 3], 3);
        let len = levels.len();
        let mask = SequenceMask::block_causal(&levels, &[4, 4 + 14, 4 + 28], &device);
        let qkv = random([1, 2, len, 3 * 48], 2.0, 5, &device, DType::F32).reshape([2, len, 3 * 48]);
        let proj = random([1, 1, 48, 48], 0.5, 6, &device, DType::F32).reshape([48, 48]);
        let w = random([1, 2, len, 48], 1.0, 7, &device, DType::F32).reshape([2, len, 48]);
        let run = |handed_over: bool| {
            let (qkv, proj) = (qkv.clone().autodiff().require_grad(), proj.clone().autodiff().require_grad());
            let attended = qkv_attention(&qkv, 3, &mask.chunks).expect("LibTorch tensors take the island");
            let out = linear(&attended, &proj, None).expect("LibTorch tensors take the island");
            let loss = loss_of(out, w.clone());
            // On the CPU through the shim too (`device::backward` takes it on a GPU only).
            let grads = if handed_over { on_autograd_thread(gpu_of(&device), move || loss.backward()) } else { loss.backward() };
            [flat(qkv.grad(&grads).unwrap()), flat(proj.grad(&grads).unwrap())]
        };
        for (name, (got, want)) in ["dqkv", "dproj"].iter().zip(run(true).into_iter().zip(run(false))) {
            let err = max_rel(got, want);
            assert!(err <= 1e-6, "{device:?} {name}: {err:.2e}");
        }
    }
}

/// Random feed-forward layers `width → hidden → width` of `dtype`, tracked.
fn mlp_layers(width: usize, hidden: usize, device: &Device, dtype: DType) -> [burn::nn::Linear; 2] {
    let tracked = device.clone().autodiff();
    let layer = |d_in: usize, d_out: usize, seed: u64| {
        let mut layer: burn::nn::Linear = burn::nn::LinearConfig::new(d_in, d_out).init(&tracked);
        layer.weight = layer.weight.map(|_| random([1, 1, d_in, d_out], 0.5, seed, device, dtype).reshape([d_in, d_out]).autodiff().require_grad());
        layer.bias = layer.bias.map(|b| b.map(|_| random([1, 1, 1, d_out], 0.5, seed + 1, device, dtype).reshape([d_out]).autodiff().require_grad()));
        layer
    };
    [layer(width, hidden, 2), layer(hidden, width, 4)]
}

/// The feed-forward node's output for `x` through `fc1` and `fc2`.
fn mlp_node(fc1: &burn::nn::Linear, fc2: &burn::nn::Linear, x: &Tensor<3>) -> Tensor<3> {
    let [w1, w2] = [fc1, fc2].map(|l| l.weight.val());
    let [b1, b2] = [fc1, fc2].map(|l| l.bias.as_ref().unwrap().val());
    mlp(x, [&w1, &w2], [&b1, &b2]).expect("LibTorch tensors take the node")
}

/// The feed-forward node against the two linear layers and burn's GELU composed: the output
/// and the gradients of the input and of all four weights, f32 and bf16, with the input
/// tracked and untracked (only the weights' gradients wanted). On the GPU the node's backward
/// is the fused kernel's.
#[test]
fn mlp_node_matches_the_composed_layer() {
    let _rng = crate::testing::lock_backend_rng();
    let [b, len, width, hidden] = [2, 5, 8, 32];
    for device in devices() {
        for (dtype, tol) in [(DType::F32, 1e-5), (DType::BF16, 3e-2)] {
            let [fc1, fc2] = mlp_layers(width, hidden, &device, dtype);
            let x = random([1, b, len, width], 2.0, 0, &device, dtype).reshape([b, len, width]);
            let w = random([1, b, len, width], 1.0, 1, &device, dtype).reshape([b, len, width]);
            for input_tracked in [true, false] {
                let run = |node: bool| {
                    let x = if input_tracked { x.clone().autodiff().require_grad() } else { x.clone().autodiff() };
                    let out = if node { mlp_node(&fc1, &fc2, &x) } else { crate::mlp::composed(&fc1, &fc2, x.clone()) };
                    let grads = loss_of(out.clone(), w.clone()).backward();
                    let mut got = vec![flat(out.detach())];
                    got.extend(input_tracked.then(|| flat(x.grad(&grads).unwrap())));
                    for l in [&fc1, &fc2] {
                        got.push(flat(l.weight.val().grad(&grads).unwrap()));
                        got.push(flat(l.bias.as_ref().unwrap().val().grad(&grads).unwrap()));
                    }
                    got
                };
                let names: &[&str] = if input_tracked { &["out", "dx", "dw1", "db1", "dw2", "db2"] } else { &["out", "dw1", "db1", "dw2", "db2"] };
                let (node, composed) = (run(true), run(false));
                assert_eq!(node.len(), names.len());
                for (name, (got, want)) in names.iter().zip(node.into_iter().zip(composed)) {
                    let err = max_rel(got, want);
                    assert!(err <= tol, "{device:?} {dtype:?} input tracked={input_tracked} {name}: {err:.2e}");
                }
            }
        }
    }
}

/// On the GPU, the bytes still allocated after the node's forward are at least GELU's output
/// fewer than after the composed layer's: what the node exists for.
#[test]
fn mlp_node_keeps_less_than_the_composed_layer() {
    let [b, len, width, hidden] = [2, 5, 8, 32];
    for device in devices() {
        let Some(index) = gpu_of(&device) else { continue };
        for dtype in [DType::F32, DType::BF16] {
            let [fc1, fc2] = mlp_layers(width, hidden, &device, dtype);
            let x = random([1, b, len, width], 2.0, 0, &device, dtype).reshape([b, len, width]).autodiff().require_grad();
            // Taking the peak resets it to what is allocated now, so a second take reads that.
            let allocated = || {
                let _ = take_memory_peak(index);
                take_memory_peak(index)
            };
            let kept = |node: bool| {
                let before = allocated();
                let out = if node { mlp_node(&fc1, &fc2, &x) } else { crate::mlp::composed(&fc1, &fc2, x.clone()) };
                let kept = allocated() - before;
                drop(out);
                kept
            };
            let gelu_output = (b * len * hidden * dtype.size()) as u64;
            // The first run of each allocates what stays for every later one: on an H200 the
            // node's first bf16 run came to 122.6 MB and the composed layer's to 23.3 MB, for
            // a layer of 320 values (workspaces, not activations).
            let _ = (kept(true), kept(false));
            let (node, composed) = (kept(true), kept(false));
            assert!(node + gelu_output <= composed, "{dtype:?}: the node keeps {node} bytes, the composed layer {composed}");
        }
    }
}
