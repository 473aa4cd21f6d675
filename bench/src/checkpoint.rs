//! Checkpoint save throughput for a SAMPO-B-sized state against the disk's own sequential
//! write speed, both measured in the same run, and the training stall of a background save
//! as a share of a synchronous one.
//!
//! `target/release/bench-checkpoint [out_dir]` (needs ~10 GB of RAM and disk)
//!
//! The disk baseline writes the same number of bytes from memory with plain I/O (one
//! `write_all` per buffer, then `fsync`): what any checkpoint format pays at least. The save
//! is what `sampo-train` runs: the bf16 conversion of the weights, both files streamed with
//! their sha256 computed on the way, fsync, the manifest, the atomic rename.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use burn::prelude::*;
use sampo_checkpoint::{self as ckpt, BackgroundWriter, ModelMeta, TrainMeta, TrainState};
use sampo_config::{load_toml, RunConfig, Stage, TokenizerConfig, TransformerConfig};
use sampo_model::transformer::transformer;
use sampo_trainer::flat;

fn main() -> anyhow::Result<()> {
    let out = std::env::args().nth(1).unwrap_or_else(|| "runs/bench_checkpoint".into());
    let out = Path::new(&out);
    let _ = std::fs::remove_dir_all(out);
    std::fs::create_dir_all(out)?;
    let cfg: TransformerConfig = load_toml(Path::new("configs/model/B.toml"))?;
    let tok: TokenizerConfig = load_toml(Path::new("configs/tokenizer/64px.toml"))?;
    let run = RunConfig::load(Path::new("configs/runs/tiny_transformer.toml"), &[])?;
    let model = transformer(&cfg, &tok, &Device::flex());
    let layout = flat::layout(&model);
    let master = flat::gather_values(&model);
    let (m, v) = (master.iter().map(|x| x * 0.1).collect::<Vec<_>>(), master.iter().map(|x| x * x).collect::<Vec<_>>());
    println!("SAMPO-B transformer: {} parameters", layout.total);

    // As the trainer does: the training thread copies the flat state; the bf16 conversion
    // and every write run in the closure.
    let files = |step: u64| {
        let meta = TrainMeta { step, adam_t: step, world_size: 1, global_batch: 8, layout: layout.clone(), config: run.clone() };
        let state = TrainState { meta, master: master.clone(), adam_m: m.clone(), adam_v: v.clone() };
        let model_meta = ModelMeta { stage: Stage::Transformer, step, tokenizer: tok.clone(), transformer: Some(cfg.clone()), tokenizer_sha256: None };
        move || ckpt::checkpoint_files(model_meta, state)
    };

    // Synchronous saves (everything on this thread) and the disk writing the same number of
    // bytes with plain I/O, interleaved, three rounds: the disk's speed on this VM varies
    // by a factor of two or more from one write to the next, so each side is its median.
    let bytes = 4 * 3 * layout.total as u64 + 2 * layout.total as u64;
    let (mut disk, mut save) = (Vec::new(), Vec::new());
    for round in 1..=3 {
        disk.push(plain_write(&out.join("plain.bin"), bytes, &[&master, &m, &v])?);
        let start = Instant::now();
        ckpt::publish_files(out, round, files(round)())?;
        save.push(start.elapsed().as_secs_f64());
        ckpt::prune(out, 1)?;
    }
    let bytes: u64 = ckpt::verify(&ckpt::step_dir(out, 3))?.files.iter().map(|f| f.size).sum();
    let (disk_s, sync) = (median(&disk), median(&save));

    // Background: the training thread pays for the copy of the flat state only.
    let mut writer = BackgroundWriter::default();
    let start = Instant::now();
    writer.submit(out, 4, 0, files(4))?;
    let stall = start.elapsed().as_secs_f64();
    writer.finish()?;
    let total = start.elapsed().as_secs_f64();

    let gb = bytes as f64 / 1e9;
    println!("checkpoint size: {gb:.2} GB (bf16 weights + f32 master, Adam m, v)");
    let list = |v: &[f64]| v.iter().map(|s| format!("{s:.2}")).collect::<Vec<_>>().join(", ");
    println!("disk, plain write + fsync of {gb:.2} GB: median {disk_s:.2} s ({:.2} GB/s; rounds {} s)", gb / disk_s, list(&disk));
    println!("synchronous save: median {sync:.2} s ({:.2} GB/s; rounds {} s)", gb / sync, list(&save));
    println!("save throughput / disk throughput: {:.3}", disk_s / sync);
    println!("background save:  {total:.2} s to land, training stalled {stall:.2} s");
    println!("stall share (background stall / synchronous save): {:.3}", stall / sync);
    std::fs::remove_dir_all(out)?;
    Ok(())
}

/// The middle value.
fn median(v: &[f64]) -> f64 {
    let mut sorted = v.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted[sorted.len() / 2]
}

/// Seconds to write `bytes` bytes (cycling through `buffers`' memory) to `path` and fsync.
fn plain_write(path: &Path, bytes: u64, buffers: &[&Vec<f32>]) -> std::io::Result<f64> {
    let start = Instant::now();
    let mut file = std::fs::File::create(path)?;
    let mut left = bytes as usize;
    for buffer in buffers.iter().cycle() {
        // SAFETY: f32 has no padding or invalid bit patterns; the length is the buffer's size.
        let raw = unsafe { std::slice::from_raw_parts(buffer.as_ptr().cast::<u8>(), std::mem::size_of_val(buffer.as_slice())) };
        let n = raw.len().min(left);
        file.write_all(&raw[..n])?;
        left -= n;
        if left == 0 {
            break;
        }
    }
    file.sync_all()?;
    let seconds = start.elapsed().as_secs_f64();
    std::fs::remove_file(path)?;
    Ok(seconds)
}
