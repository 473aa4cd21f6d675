//! `sampo-launch sweep`: one training per model size on the same data stream and token
//! budget, each in its own run dir, resumable, then a table and a fitted scaling law.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use sampo_checkpoint::metrics::{self, Metric};
use sampo_checkpoint::{RunDir, SweepRow};
use sampo_config::cli::Resume;
use sampo_config::RunConfig;
use serde_json::json;

use crate::fit::{fit_power_law, PowerLaw};
use crate::plan::World;
use crate::supervise::{supervise, Supervision};

/// What to sweep.
#[derive(Debug, Clone)]
pub struct SweepSpec {
    /// The run config every size starts from.
    pub config: PathBuf,
    /// Overrides applied to every size.
    pub overrides: Vec<String>,
    /// Size names (`configs/model/<name>.toml`) or model config paths.
    pub sizes: Vec<String>,
    /// Optimiser steps per size (exclusive with `tokens`).
    pub steps: Option<u64>,
    /// Token budget per size; steps = ceil(tokens / tokens per step).
    pub tokens: Option<u64>,
    /// Folder holding one run dir per size and the results.
    pub sweep_dir: PathBuf,
}

/// Finds a size's model config: a path as given, else `../model/<name>.toml` beside the run file.
fn size_file(spec: &SweepSpec, size: &str) -> anyhow::Result<PathBuf> {
    let direct = PathBuf::from(size);
    if direct.is_file() {
        return Ok(direct);
    }
    let dir = spec.config.parent().unwrap_or(Path::new("."));
    let named = dir.join("../model").join(format!("{size}.toml"));
    if named.is_file() {
        return Ok(named);
    }
    bail!("size `{size}`: neither a file nor {}", named.display())
}

/// `model.KEY=VALUE` overrides from a model config file.
fn size_overrides(path: &Path) -> anyhow::Result<Vec<String>> {
    let table: toml::Table = sampo_config::load_toml(path)?;
    Ok(table.iter().map(|(k, v)| format!("model.{k}={v}")).collect())
}

fn tokens_per_step(cfg: &RunConfig) -> u64 {
    (cfg.train.batch_size * cfg.tokens_per_clip()) as u64
}

fn parameters(run_dir: &Path) -> anyhow::Result<u64> {
    let dir = sampo_checkpoint::newest_valid(run_dir).context("no valid checkpoint after training")?;
    let state = sampo_checkpoint::TrainState::read(&dir.join(sampo_checkpoint::STATE_FILE))?;
    Ok(state.meta.layout.total as u64)
}

/// One row of `sweep.csv`, from the size's metrics log and newest checkpoint.
fn result_row(size: &str, run_dir: &Path, cfg: &RunConfig, steps: u64, wall: f64) -> anyhow::Result<SweepRow> {
    let train = metrics::train_lines(run_dir).unwrap_or_default();
    let val = metrics::val_lines(run_dir).unwrap_or_default();
    let last_val = &val.last().context("no validation line in the metrics log")?.metrics;
    let tokens_per_s: Vec<f64> = train.iter().map(|t| t.tokens_per_s).collect();
    Ok(SweepRow {
        size: size.to_string(),
        parameters: parameters(run_dir)?,
        tokens_seen: steps * tokens_per_step(cfg),
        train_loss: train.last().map(|t| t.loss),
        val_ce: last_val.get("ce").or_else(|| last_val.get("loss")).and_then(Metric::one),
        val_ce_scale: last_val.get("ce_scale").and_then(Metric::each).map_or(Vec::new(), |a| a.iter().flatten().copied().collect()),
        wall_s: wall,
        tokens_per_s: tokens_per_s.iter().sum::<f64>() / tokens_per_s.len().max(1) as f64,
    })
}

/// Runs every size not yet done, then writes `sweep.csv`, `fit.json` and `sweep.png`.
/// Returns the exit code (0 on success).
pub fn run_sweep(spec: &SweepSpec, world: &World, worker: &Path, sup: &Supervision) -> anyhow::Result<i32> {
    std::fs::create_dir_all(&spec.sweep_dir)?;
    let mut rows = Vec::new();
    for size in &spec.sizes {
        let run_dir = spec.sweep_dir.join(size);
        let run = RunDir::new(&run_dir);
        if let Some(row) = run.read_sweep_row()? {
            eprintln!("sweep: {size} already done, not rerun");
            rows.push(row);
            continue;
        }
        let mut overrides = spec.overrides.clone();
        overrides.extend(size_overrides(&size_file(spec, size)?)?);
        overrides.push(format!("run_dir={}", run_dir.display()));
        let cfg0 = RunConfig::load(&spec.config, &overrides)?;
        let steps = match (spec.steps, spec.tokens) {
            (Some(s), _) => s,
            (None, Some(t)) => t.div_ceil(tokens_per_step(&cfg0)).max(1),
            (None, None) => cfg0.train.steps,
        };
        overrides.push(format!("train.steps={steps}"));
        let cfg = RunConfig::load(&spec.config, &overrides)?;
        let mut args = vec!["--config".to_string(), spec.config.display().to_string()];
        for o in &overrides {
            args.extend(["--set".to_string(), o.clone()]);
        }
        eprintln!("sweep: training {size} for {steps} steps in {}", run_dir.display());
        let start = Instant::now();
        // An interrupted size resumes from its newest checkpoint (a fresh start if it has none).
        let code = supervise(world, worker, &args, &run_dir, &Supervision { start: Resume::Newest, ..sup.clone() });
        if code != 0 {
            eprintln!("sweep: {size} failed; rerun the same command to continue");
            return Ok(code);
        }
        let row = result_row(size, &run_dir, &cfg, steps, start.elapsed().as_secs_f64())?;
        run.write_sweep_row(&row)?;
        rows.push(row);
    }
    write_results(&spec.sweep_dir, &rows)?;
    Ok(0)
}

fn write_results(dir: &Path, rows: &[SweepRow]) -> anyhow::Result<()> {
    let k = rows.iter().map(|r| r.val_ce_scale.len()).max().unwrap_or(0);
    let mut csv = String::from("size,parameters,tokens_seen,train_loss,val_ce");
    for s in 1..=k {
        csv.push_str(&format!(",val_ce_scale_{s}"));
    }
    csv.push_str(",wall_s,tokens_per_s\n");
    for r in rows {
        let scales: Vec<String> = (0..k).map(|i| r.val_ce_scale.get(i).map_or(String::new(), f64::to_string)).collect();
        let or_blank = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
        csv.push_str(&format!(
            "{},{},{},{},{},{}{}{},{}\n",
            r.size,
            r.parameters,
            r.tokens_seen,
            or_blank(r.train_loss),
            or_blank(r.val_ce),
            scales.join(","),
            if k > 0 { "," } else { "" },
            r.wall_s,
            r.tokens_per_s
        ));
    }
    std::fs::write(dir.join("sweep.csv"), csv)?;
    let points: Vec<(f64, f64)> = rows.iter().filter_map(|r| Some((r.parameters as f64, r.val_ce?))).collect();
    let law = fit_power_law(&points);
    let fit = match &law {
        Some(PowerLaw { a, alpha, c, sse }) => {
            json!({ "law": "L(N) = a * N^(-alpha) + c", "a": a, "alpha": alpha, "c": c, "sse": sse, "points": points.len() })
        }
        None => json!({ "law": "L(N) = a * N^(-alpha) + c", "points": points.len(), "note": "fewer than 3 points: a 3-parameter fit is not meaningful" }),
    };
    eprintln!("sweep: fit {fit}");
    std::fs::write(dir.join("fit.json"), serde_json::to_vec_pretty(&fit)?)?;
    let eval = |n: f64| law.as_ref().map_or(f64::NAN, |l| l.eval(n));
    let name = law.as_ref().map(|l| format!("fit {:.3}·N^(−{:.3}) + {:.3}", l.a, l.alpha, l.c));
    let chart = sampo_plot::law_chart(&points, name.as_deref().map(|name| (name, &eval as &dyn Fn(f64) -> f64)));
    // The table and fit are written; a missing font costs the picture only.
    if let Err(err) = sampo_plot::write_png(&[chart], 1, &dir.join("sweep.png")) {
        eprintln!("sweep: no sweep.png: {err:#}");
    }
    Ok(())
}
