//! Checkpoint save throughput for a SAMPO-B-sized state, and the training stall of a
//! background save as a share of a synchronous one, in the same run.
//!
//! `target/release/bench-checkpoint [out_dir]` (needs ~10 GB of RAM and disk)

use std::collections::HashMap;
use std::time::Instant;

use burn::prelude::*;
use sampo_checkpoint::{self as ckpt, BackgroundWriter, TrainState};
use sampo_config::{TokenizerConfig, TransformerConfig};
use sampo_model::transformer::transformer;
use sampo_trainer::flat;

fn main() -> anyhow::Result<()> {
    let out = std::env::args().nth(1).unwrap_or_else(|| "runs/bench_checkpoint".into());
    let out = std::path::Path::new(&out);
    let _ = std::fs::remove_dir_all(out);
    let cfg: TransformerConfig = toml::from_str(&std::fs::read_to_string("configs/model/B.toml")?)?;
    let tok: TokenizerConfig = toml::from_str(&std::fs::read_to_string("configs/tokenizer/64px.toml")?)?;
    let model = transformer(&cfg, &tok, &Device::flex());
    let layout = flat::layout(&model);
    let master = flat::gather_values(&model);
    let (m, v) = (master.iter().map(|x| x * 0.1).collect::<Vec<_>>(), master.iter().map(|x| x * x).collect::<Vec<_>>());
    println!("SAMPO-B transformer: {} parameters", layout.total);

    // As the trainer does: the training thread copies the flat state and takes a handle on
    // the model; bf16 conversion and serialisation run in the closure (on the writer thread).
    let files = |step: u64| {
        let model = model.clone();
        let state = TrainState {
            buffers: vec![("adam_m".into(), m.clone()), ("adam_v".into(), v.clone()), ("master".into(), master.clone())],
            meta: serde_json::json!({ "step": step, "layout": layout }),
        };
        move || {
            let meta = HashMap::from([("step".to_string(), step.to_string())]);
            let weights = ckpt::model_safetensors(&model, &meta).unwrap();
            vec![(ckpt::MODEL_FILE.to_string(), weights), (ckpt::STATE_FILE.to_string(), state.to_bytes())]
        }
    };

    // Synchronous: everything on the training thread.
    let start = Instant::now();
    let f = files(1)();
    let refs: Vec<(&str, &[u8])> = f.iter().map(|(n, b)| (n.as_str(), b.as_slice())).collect();
    ckpt::publish(out, 1, &refs)?;
    let sync = start.elapsed().as_secs_f64();
    let bytes: usize = f.iter().map(|(_, b)| b.len()).sum();
    drop(f);

    // Background: the training thread pays for the copy out of the model only.
    let mut writer = BackgroundWriter::default();
    let start = Instant::now();
    writer.submit(out, 2, 0, files(2))?;
    let stall = start.elapsed().as_secs_f64();
    writer.finish()?;
    let total = start.elapsed().as_secs_f64();

    let gb = bytes as f64 / 1e9;
    println!("checkpoint size: {gb:.2} GB (bf16 weights + f32 master, Adam m, v)");
    println!("synchronous save: {sync:.2} s ({:.2} GB/s)", gb / sync);
    println!("background save:  {total:.2} s to land, training stalled {stall:.2} s");
    println!("stall share (background stall / synchronous save): {:.3}", stall / sync);
    Ok(())
}
