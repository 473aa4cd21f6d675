//! The transformer training step on one GPU: tokens/s, MFU and peak memory of our step
//! (forward, backward, flat device AdamW — what `sampo-train` runs with `device = "cuda"`)
//! for SAMPO-S and -B at 64 px (the 64 px tokenizer's code layout), 16-frame sequences.
//! `bench/gpu.sh` runs it beside the PyTorch reference (`bench/python/torch_step.py`, same
//! model and shapes) and prints the ratio.
//!
//! `bench-gpu [--device cuda:0] [--sizes S,B] [--precision f32,bf16] [--batch 16] [--frames 16] [--steps 20] [--reduce nccl]`
//!
//! `--reduce nccl` (feature `nccl`) adds the data-parallel all-reduce to every step, as
//! `sampo-train` runs it with several GPU ranks: one process per GPU under `mpirun` (`--device
//! cuda` binds each to its local rank's GPU; a build with `--features nccl,mpi`), or one rank
//! alone for the 1-GPU baseline of the scaling efficiency. It reports the reduction's share of
//! the step and, after the last step, whether every rank holds bit-identical weights.
//!
//! `bf16`: bf16 weights (cast from the f32 master weights at every update), activations and
//! gradients, f32 master weights, moments, gradient sum and softmax — mixed precision.

use std::time::Instant;

use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::{Distribution, FloatDType};
use sampo_config::{TokenizerConfig, TransformerConfig};
use sampo_model::transformer::{transformer, TransformerBatch};
use sampo_trainer::device_optim::{clip_grad_norm_device, DeviceAdamW};
use sampo_trainer::flat;

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned().unwrap_or_else(|| default.to_string())
}

fn main() -> anyhow::Result<()> {
    let gpu_spec = arg("--device", "cuda:0");
    let collective = reduction(&arg("--reduce", "none"), &gpu_spec)?;
    let base = sampo_trainer::device::select(&gpu_spec, sampo_trainer::device::local_rank())?;
    let device = base.clone().autodiff();
    let batch: usize = arg("--batch", "16").parse()?;
    let frames: usize = arg("--frames", "16").parse()?;
    let steps: usize = arg("--steps", "20").parse()?;
    let tok: TokenizerConfig = toml::from_str(&std::fs::read_to_string("configs/tokenizer/64px.toml")?)?;
    let optim: sampo_config::OptimConfig = toml::from_str("lr = 1e-4\nbeta2 = 0.95\nweight_decay = 0.05\n")?;
    let sizes = arg("--sizes", "S,B");
    let precisions = arg("--precision", "f32,bf16");
    let runs = sizes.split(',').flat_map(|s| precisions.split(',').map(move |p| (s.to_string(), p.to_string())));
    for (size, precision) in runs {
        let dtype = match precision.as_str() {
            "f32" => FloatDType::F32,
            "bf16" => FloatDType::BF16,
            other => anyhow::bail!("--precision {other}: expected f32 or bf16"),
        };
        let mut cfg: TransformerConfig = toml::from_str(&std::fs::read_to_string(format!("configs/model/{size}.toml"))?)?;
        cfg.dropout = Some(0.0); // as the reference
        let mut model = transformer(&cfg, &tok, &device);
        let layout = flat::layout(&model);
        let master = flat::gather_values(&model);
        let zeros = vec![0.0; layout.total];
        let mut adam = DeviceAdamW::upload(&optim, &layout, &master, &zeros, &zeros, 0, &base);
        model = flat::scatter_device_as(model, &adam.master, dtype);
        let (tc, tf) = (2, frames - 2);
        let (n_lat, n) = (tok.latent_size().pow(2), tok.future_tokens());
        let len = tc * n_lat + tf * n;
        let normal = Distribution::Normal(0.0, 1.0);
        let b = TransformerBatch {
            context_f_hat: Tensor::<4>::random([batch, tc, n_lat, tok.embed_dim], normal, &device).cast(dtype),
            teacher_forcing: Tensor::<4>::random([batch, tf, n - 1, tok.embed_dim], normal, &device).cast(dtype),
            actions: Tensor::<3>::random([batch, tf, cfg.action_dim], normal, &device).cast(dtype),
            targets: Tensor::<2>::random([batch, tf * n], Distribution::Uniform(0.0, tok.codebook_size as f64 - 1.0), &base).int().autodiff(),
            rewards: None,
            prompt: None,
        };
        // The timed steps sync only where `sampo-train` does (reading the loss, and the
        // gradient norm for the finiteness check); a second, profiled pass ends each phase on a
        // one-element read-back, so its time is the GPU's, not the launch queue's: forward (to
        // the loss), backward (to the flat gradient), all-reduce (with `--reduce`), clipping
        // and AdamW. torch_step.py times its steps the same two ways.
        let world = collective.as_ref().map_or(1, |c| c.world_size());
        let sync = |t: &Tensor<1>| {
            let _: f32 = t.clone().slice(0..1).into_scalar();
        };
        let mut step = |model: sampo_model::transformer::SampoTransformer, mut phases: Option<&mut [f64; 4]>| {
            let profiled = phases.is_some();
            let mut marks = [Instant::now(); 5];
            let mut mark = |i: usize, t: &Tensor<1>| {
                if profiled {
                    sync(t);
                    marks[i] = Instant::now();
                }
            };
            let loss = model.loss(&b).total();
            let value: f32 = loss.clone().into_scalar();
            mark(1, &loss);
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            let mut g = flat::gather_grads_device(&model, &grads, &base);
            mark(2, &g);
            if let Some(c) = &collective {
                g = c.all_reduce_sum_device(g).div_scalar(world as f32);
            }
            mark(3, &g);
            let (g, _) = clip_grad_norm_device(g, 1.0);
            adam.step(g, 1e-4);
            let model = flat::scatter_device_as(model, &adam.master, dtype);
            mark(4, &adam.master);
            if let Some(p) = phases.as_mut() {
                for (i, p) in p.iter_mut().enumerate() {
                    *p += (marks[i + 1] - marks[i]).as_secs_f64();
                }
            }
            // The updated weights, for the timed loop's closing sync.
            (model, value, adam.master.clone())
        };
        for _ in 0..3 {
            model = step(model, None).0;
        }
        let start = Instant::now();
        let mut loss = 0.0;
        let mut master = None;
        for _ in 0..steps {
            let updated;
            (model, loss, updated) = step(model, None);
            master = Some(updated);
        }
        master.iter().for_each(sync);
        let dt = start.elapsed().as_secs_f64() / steps as f64;
        let mut phases = [0.0f64; 4];
        for _ in 0..steps {
            model = step(model, Some(&mut phases)).0;
        }
        let [forward_s, backward_s, reduce_s, update_s] = phases.map(|p| p / steps as f64);
        let params_equal = collective.as_ref().map(|c| same_on_every_rank(c.as_ref(), &adam.master));
        if collective.as_ref().is_some_and(|c| c.rank() != 0) {
            continue;
        }
        let embeddings: usize = layout
            .params
            .iter()
            .filter(|p| ["level_embed", "pos_context", "pos_future", "start_token"].iter().any(|e| p.path.starts_with(e)))
            .map(|p| p.len())
            .sum();
        let (w, d) = (cfg.width(), cfg.depth);
        let flops = 6.0 * (layout.total - embeddings) as f64 * (batch * len) as f64 + 12.0 * (d * batch * len * len * w) as f64;
        println!(
            "{}",
            serde_json::json!({
                "impl": "sampo", "size": size, "precision": precision, "depth": d, "batch": batch, "seq_len": len, "params": layout.total,
                "ranks": world, "step_s": dt, "forward_s": forward_s, "backward_s": backward_s, "reduce_s": reduce_s, "update_s": update_s,
                "params_equal_across_ranks": params_equal, "tokens_per_s": (batch * len) as f64 / dt, "flops_per_step": flops, "loss": loss,
            })
        );
    }
    Ok(())
}

/// The collective `--reduce` asks for: none, or NCCL over the ranks this process was
/// launched into.
#[cfg_attr(not(feature = "nccl"), allow(unused_variables))]
fn reduction(kind: &str, gpu_spec: &str) -> anyhow::Result<Option<Box<dyn sampo_trainer::Collective>>> {
    match kind {
        "none" => Ok(None),
        #[cfg(feature = "nccl")]
        "nccl" => {
            let host = sampo_trainer::collective::launched()?;
            let gpu = sampo_trainer::device::gpu_index(gpu_spec, sampo_trainer::device::local_rank())?
                .ok_or_else(|| anyhow::anyhow!("--reduce nccl needs a cuda device"))?;
            Ok(Some(Box::new(sampo_trainer::nccl::NcclCollective::init(host, gpu)?)))
        }
        other => anyhow::bail!("--reduce {other}: expected none or nccl (nccl needs a build with the nccl feature)"),
    }
}

/// Whether every rank's weights equal rank 0's, bit for bit (rank 0's copy broadcast over the
/// host collective).
fn same_on_every_rank(c: &dyn sampo_trainer::Collective, master: &Tensor<1>) -> bool {
    let mine: Vec<f32> = master.clone().into_data().convert::<f32>().try_into_vec().expect("f32 weights");
    let mut rank0 = mine.clone();
    c.broadcast(&mut rank0);
    let same = mine.iter().zip(&rank0).all(|(a, b)| a.to_bits() == b.to_bits());
    let mut agree = [if same { 0.0 } else { 1.0 }];
    c.all_reduce_sum(&mut agree);
    agree[0] == 0.0
}
