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

    // As the trainer does: the training thread copies the flat state and takes a handle on
    // the model; the bf16 conversion and every write run in the closure.
    let files = |step: u64| {
        let meta = TrainMeta { step, adam_t: step, world_size: 1, global_batch: 8, layout: layout.clone(), config: run.clone() };
        let state = TrainState { meta, master: master.clone(), adam_m: m.clone(), adam_v: v.clone() };
        let model_meta = ModelMeta { stage: Stage::Transformer, step, tokenizer: tok.clone(), transformer: Some(cfg.clone()) };
        ckpt::checkpoint_files(model.clone(), model_meta, state)
    };

    // Synchronous: everything on this thread; the disk, writing the same number of bytes
    // with plain I/O, timed before and after it (the page cache's state changes the speed).
    let bytes = 4 * 3 * layout.total as u64 + 2 * layout.total as u64;
    let disk_before = plain_write(&out.join("plain.bin"), bytes, &[&master, &m, &v])?;
    let start = Instant::now();
    let dir = ckpt::publish_files(out, 1, files(1)())?;
    let sync = start.elapsed().as_secs_f64();
    let disk_after = plain_write(&out.join("plain.bin"), bytes, &[&master, &m, &v])?;
    let disk = 0.5 * (disk_before + disk_after);
    let bytes: u64 = ckpt::verify(&dir)?.files.iter().map(|f| f.size).sum();

    // Background: the training thread pays for the copy out of the model only.
    let mut writer = BackgroundWriter::default();
    let start = Instant::now();
    writer.submit(out, 2, 0, files(2))?;
    let stall = start.elapsed().as_secs_f64();
    writer.finish()?;
    let total = start.elapsed().as_secs_f64();

    let gb = bytes as f64 / 1e9;
    println!("checkpoint size: {gb:.2} GB (bf16 weights + f32 master, Adam m, v)");
    println!("disk, plain write + fsync of {gb:.2} GB: {disk:.2} s ({:.2} GB/s; {disk_before:.2} s before the save, {disk_after:.2} s after)", gb / disk);
    println!("synchronous save: {sync:.2} s ({:.2} GB/s)", gb / sync);
    println!("save throughput / disk throughput: {:.3}", disk / sync);
    println!("background save:  {total:.2} s to land, training stalled {stall:.2} s");
    println!("stall share (background stall / synchronous save): {:.3}", stall / sync);
    std::fs::remove_dir_all(out)?;
    Ok(())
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
