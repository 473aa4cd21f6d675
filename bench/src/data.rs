//! Clips/s of 16-frame 64×64 clips read from local `.npz` on one core, against the rate at
//! which the tiny model consumes them in training, measured in the same run; and the same
//! episodes read from RLDS shards (JPEG frames, as Open X-Embodiment ships them) beside the
//! `.npz` reader; both again on long episodes (where `.npz` inflates up to the clip's last
//! frame, well before the episode's, and RLDS decodes the clip's frames alone); and a fresh index of the mixture (every episode read
//! once) on one thread against all of the machine's.
//!
//! `target/release/bench-data [work_dir]` (writes a synthetic mixture and two short runs
//! there; needs `sampo-data` built beside it).

use std::path::Path;
use std::time::Instant;

use sampo_config::{DatasetSource, MixtureConfig, RldsSpec, RunConfig};
use sampo_data::rlds::{encode_example, write_record, FeatureValues, Features};
use sampo_data::{read_episode, IndexOptions, MixtureIndex, Split};
use sampo_trainer::collective::SingleProcess;

const FRAMES: usize = 16;
const SIZE: usize = 64;
/// Frames of a short episode, and of a long one (as many Open X-Embodiment episodes are).
const SHORT_EPISODE: usize = 32;
const LONG_EPISODE: usize = 256;

fn main() -> anyhow::Result<()> {
    let work = std::env::args().nth(1).unwrap_or_else(|| "runs/bench_data".into());
    let work = Path::new(&work);
    let _ = std::fs::remove_dir_all(work);
    let data = work.join("data");
    synth(&data, 16, SHORT_EPISODE)?;

    let tok = RunConfig::load(Path::new("configs/runs/tiny_tokenizer.toml"), &overrides(work, "tok"))?;
    let reader = |augment| {
        let opts = IndexOptions { augment, ..Default::default() };
        MixtureIndex::build_with(data.to_str().unwrap(), &tok.data.mixture, opts)
    };
    let plain = clips_per_s(&reader(None)?)?;
    let augmented = clips_per_s(&reader(tok.data.augment.clone())?)?;
    println!("data, one core: {plain:.1} clips/s plain, {augmented:.1} clips/s with crop + jitter ({FRAMES} frames, {SIZE} px, from .npz)");
    let (one, all) = (index_s(&data, &tok.data.mixture, 1)?, index_s(&data, &tok.data.mixture, 0)?);
    let threads = rayon::current_num_threads();
    println!("indexing the mixture afresh: {one:.3} s on one thread, {all:.3} s on {threads}: {:.2}x", one / all);
    let rlds_root = work.join("rlds");
    let rlds_mixture = write_rlds_copy(&data, &rlds_root, &tok.data.mixture)?;
    let rlds = clips_per_s(&MixtureIndex::build(rlds_root.to_str().unwrap(), &rlds_mixture)?)?;
    println!("the same episodes as RLDS shards (JPEG q95), one core: {rlds:.1} clips/s plain; RLDS / .npz: {:.2}", rlds / plain);
    let long = work.join("long");
    synth(&long, 4, LONG_EPISODE)?;
    let long_npz = clips_per_s(&MixtureIndex::build(long.to_str().unwrap(), &tok.data.mixture)?)?;
    let long_rlds_root = work.join("long_rlds");
    let long_rlds_mixture = write_rlds_copy(&long, &long_rlds_root, &tok.data.mixture)?;
    let long_rlds = clips_per_s(&MixtureIndex::build(long_rlds_root.to_str().unwrap(), &long_rlds_mixture)?)?;
    println!(
        "{LONG_EPISODE}-frame episodes, one core: .npz {long_npz:.1} clips/s ({:.2} of {SHORT_EPISODE}-frame), RLDS {long_rlds:.1} clips/s ({:.2} of {SHORT_EPISODE}-frame); RLDS / .npz: {:.2}",
        long_npz / plain,
        long_rlds / rlds,
        long_rlds / long_npz
    );

    // The tiny models on the same 16-frame clips, one worker: clips consumed per second.
    let tokenizer = consumption(&tok)?;
    let trans_overrides = [overrides(work, "trans"), vec![format!("tokenizer_checkpoint={}", work.join("tok").display())]].concat();
    let trans = RunConfig::load(Path::new("configs/runs/tiny_transformer.toml"), &trans_overrides)?;
    let transformer = consumption(&trans)?;
    println!("tiny tokenizer step: {tokenizer:.2} clips/s; tiny transformer step: {transformer:.2} clips/s");
    let fastest = tokenizer.max(transformer);
    println!("ratio data / fastest consumer: {:.1}x (target >= 10x)", augmented / fastest);
    Ok(())
}

/// `sampo-data synth` of the synthetic mixture into `out`: `episodes` training episodes (and 2
/// test ones) per dataset of `frames` frames at 64 px.
fn synth(out: &Path, episodes: usize, frames: usize) -> anyhow::Result<()> {
    let exe = std::env::current_exe()?.with_file_name("sampo-data");
    let status = std::process::Command::new(&exe)
        .args(["synth", "--out", out.to_str().unwrap(), "--mixture", "configs/mixtures/synthetic.toml"])
        .args(["--episodes", &episodes.to_string(), "--test-episodes", "2", "--frames", &frames.to_string(), "--size", &SIZE.to_string()])
        .status()?;
    anyhow::ensure!(status.success(), "{} synth failed", exe.display());
    Ok(())
}

fn overrides(work: &Path, run: &str) -> Vec<String> {
    vec![
        format!("run_dir={}", work.join(run).display()),
        format!("data.root={}", work.join("data").display()),
        format!("data.sequence_length={FRAMES}"),
        "train.steps=4".into(),
        "train.log_every=1".into(),
        "train.eval_every=1000".into(),
        "train.eval_batches=1".into(),
    ]
}

/// The episodes under `npz_root` rewritten as one RLDS version folder per dataset (`1.0.0/`:
/// `features.json` as TFDS writes it, 4 training shards and 1 test shard, frames JPEG at
/// quality 95, TFDS's default), and the mixture that reads them.
fn write_rlds_copy(npz_root: &Path, rlds_root: &Path, mixture: &MixtureConfig) -> anyhow::Result<MixtureConfig> {
    let mut rlds_mixture = mixture.clone();
    for d in &mut rlds_mixture.datasets {
        let dir = rlds_root.join(&d.name).join("1.0.0");
        std::fs::create_dir_all(&dir)?;
        let mut action_dim = 0;
        for (split, shards) in [("train", 4), ("test", 1)] {
            let mut files: Vec<_> = std::fs::read_dir(npz_root.join(&d.name))?
                .map(|e| e.unwrap().path())
                .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with(&format!("{split}_eps_")))
                .collect();
            files.sort();
            let mut out = vec![Vec::new(); shards];
            for (i, file) in files.iter().enumerate() {
                let ep = read_episode(file)?;
                action_dim = ep.action_dim;
                let mut encoder_out = Vec::new();
                let images = (0..ep.len)
                    .map(|t| {
                        encoder_out.clear();
                        let encoder = jpeg_encoder::Encoder::new(&mut encoder_out, 95);
                        encoder.encode(ep.frame(t), ep.width as u16, ep.height as u16, jpeg_encoder::ColorType::Rgb)?;
                        Ok(encoder_out.clone())
                    })
                    .collect::<Result<Vec<_>, jpeg_encoder::EncodingError>>()?;
                let mut features = Features::new();
                features.insert("steps/observation/image".into(), FeatureValues::Bytes(images));
                features.insert("steps/action".into(), FeatureValues::Floats(ep.actions.clone()));
                write_record(&mut out[i % shards], &encode_example(&features));
            }
            for (s, bytes) in out.iter().enumerate() {
                std::fs::write(dir.join(format!("{}-{split}.tfrecord-{s:05}-of-{shards:05}", d.name)), bytes)?;
            }
        }
        let tensor = |dims: Vec<String>| {
            serde_json::json!({
            "pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
            "tensor": {"dtype": "float32", "encoding": "none", "shape": {"dimensions": dims}}})
        };
        let image = serde_json::json!({
            "pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
            "image": {"dtype": "uint8", "encodingFormat": "jpeg", "shape": {"dimensions": [SIZE.to_string(), SIZE.to_string(), "3"]}}});
        let features = serde_json::json!({"featuresDict": {"features": {"steps": {
            "pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
            "sequence": {"length": "-1", "feature": {"featuresDict": {"features": {
                "observation": {"featuresDict": {"features": {"image": image}}},
                "action": tensor(vec![action_dim.to_string()])}}}}}}}});
        std::fs::write(dir.join("features.json"), serde_json::to_vec_pretty(&features)?)?;
        d.source = DatasetSource::Rlds(RldsSpec {
            version: "1.0.0".into(),
            image: "observation/image".into(),
            action: vec!["action".into()],
            reward: None,
            test_split: "test".into(),
        });
    }
    Ok(rlds_mixture)
}

/// Seconds to index `mixture` under `root` with no cache, on a pool of `threads` (0: one per
/// core); the best of three, the first of which also warms the page cache.
fn index_s(root: &Path, mixture: &MixtureConfig, threads: usize) -> anyhow::Result<f64> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let start = Instant::now();
        pool.install(|| MixtureIndex::build(root.to_str().unwrap(), mixture))?;
        best = best.min(start.elapsed().as_secs_f64());
    }
    Ok(best)
}

/// Single-thread clip reads for about three seconds.
fn clips_per_s(index: &MixtureIndex) -> anyhow::Result<f64> {
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < 3.0 {
        index.load_slot(Split::Train, 0, n / 64, n % 64, FRAMES, SIZE, 8)?;
        n += 1;
    }
    Ok(n as f64 / start.elapsed().as_secs_f64())
}

/// Clips per second of training, from the steady-state step time (steps after the first).
fn consumption(cfg: &RunConfig) -> anyhow::Result<f64> {
    sampo_trainer::train(cfg, &SingleProcess, &sampo_config::cli::Resume::Fresh)?;
    let train = sampo_checkpoint::metrics::train_lines(&cfg.run_dir)?;
    let steps: Vec<f64> = train.iter().map(|t| t.step_s).skip(1).collect();
    anyhow::ensure!(!steps.is_empty(), "{}: no train lines", cfg.run_dir.display());
    let step_s = steps.iter().sum::<f64>() / steps.len() as f64;
    Ok(cfg.train.batch_size as f64 / step_s)
}
