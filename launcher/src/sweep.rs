//! `sampo-launch sweep`: one training per model size on the same data stream and token
//! budget, each in its own run dir, resumable, then a table and a fitted scaling law.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use sampo_checkpoint::metrics::{self, Metric};
use sampo_checkpoint::{RunDir, SweepRow, TrainState};
use sampo_config::cli::Resume;
use sampo_config::RunConfig;
use serde_json::json;

use crate::fit::{fit_log_log, fit_power_law, LogLogFit, PowerLaw};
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
    /// Seconds this call of the sweep may train for (a GPU lent in slices): each size gets
    /// what is left as its `train.time_limit_s`, and the sweep stops with [`UNFINISHED`]
    /// once it runs out; the same command continues it.
    pub time_limit_s: Option<f64>,
}

/// The exit code of a sweep stopped by its time limit before every size finished (EX_TEMPFAIL:
/// run the same command again).
pub const UNFINISHED: i32 = 75;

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

/// Training FLOPs of `steps` steps of a transformer run with `parameters` parameters:
/// 6 per parameter per token (forward and backward), plus attention's scores and weighted
/// sums, 4 FLOPs per head dimension per attended key in the forward pass, three times over
/// for training, in every block. A query attends to the keys the block-causal mask allows:
/// the prefix (context, prompt slot) to the prefix, a future token to the prefix, the
/// earlier frames and its own frame up to its scale.
pub fn training_flops(cfg: &RunConfig, parameters: u64, steps: u64) -> f64 {
    let clips = (steps * cfg.train.batch_size as u64) as f64;
    let dense = 6.0 * parameters as f64 * tokens_per_step(cfg) as f64 * steps as f64;
    let Some(model) = cfg.stage.model() else { return dense };
    let latent = cfg.tokenizer.latent_size().pow(2);
    let prompt = if model.motion_prompt { 1 + latent } else { 0 };
    let prefix = (cfg.data.context_frames * latent + prompt) as f64;
    let scales = &cfg.tokenizer.future_scales;
    let per_frame = scales.tokens() as f64;
    let mut keys = prefix * prefix;
    for frame in 0..cfg.future_frames() {
        let mut own = 0.0;
        for &pn in scales.iter() {
            own += (pn * pn) as f64;
            keys += (pn * pn) as f64 * (prefix + frame as f64 * per_frame + own);
        }
    }
    dense + 12.0 * (model.depth * model.width()) as f64 * keys * clips
}

/// The train state of the size's newest valid checkpoint, `None` before its first.
fn newest_state(run_dir: &Path) -> anyhow::Result<Option<TrainState>> {
    let Some(dir) = sampo_checkpoint::newest_valid(run_dir) else { return Ok(None) };
    Ok(Some(TrainState::read(&dir.join(sampo_checkpoint::STATE_FILE))?))
}

/// One row of `sweep.csv`, from the size's metrics log and the train state of its last step.
fn result_row(size: &str, run_dir: &Path, cfg: &RunConfig, steps: u64, last: &TrainState) -> anyhow::Result<SweepRow> {
    let train = metrics::train_lines(run_dir).unwrap_or_default();
    let val = metrics::val_lines(run_dir).unwrap_or_default();
    let last_val = &val.last().context("no validation line in the metrics log")?.metrics;
    let tokens_per_s: Vec<f64> = train.iter().map(|t| t.tokens_per_s).collect();
    let parameters = last.meta.layout.total as u64;
    Ok(SweepRow {
        size: size.to_string(),
        parameters,
        flops: training_flops(cfg, parameters, steps),
        tokens_seen: steps * tokens_per_step(cfg),
        train_loss: train.last().map(|t| t.loss),
        val_ce: last_val.get("ce").or_else(|| last_val.get("loss")).and_then(Metric::one),
        val_ce_scale: last_val.get("ce_scale").and_then(Metric::each).map_or(Vec::new(), |a| a.iter().flatten().copied().collect()),
        wall_s: train.iter().map(|t| t.window_steps as f64 * t.step_s).sum(),
        tokens_per_s: tokens_per_s.iter().sum::<f64>() / tokens_per_s.len().max(1) as f64,
    })
}

/// Runs every size not yet done, then writes `sweep.csv`, `fit.json` and `sweep.png`.
/// Returns the exit code (0 on success).
pub fn run_sweep(spec: &SweepSpec, world: &World, worker: &Path, sup: &Supervision) -> anyhow::Result<i32> {
    std::fs::create_dir_all(&spec.sweep_dir)?;
    let started = Instant::now();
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
        if let Some(limit) = spec.time_limit_s {
            let left = limit - started.elapsed().as_secs_f64();
            if left <= 0.0 {
                eprintln!("sweep: --time-limit reached before {size}: rerun the same command to continue");
                return Ok(UNFINISHED);
            }
            overrides.push(format!("train.time_limit_s={left:.0}"));
        }
        let mut args = vec!["--config".to_string(), spec.config.display().to_string()];
        for o in &overrides {
            args.extend(["--set".to_string(), o.clone()]);
        }
        eprintln!("sweep: training {size} for {steps} steps in {}", run_dir.display());
        // An interrupted size resumes from its newest checkpoint (a fresh start if it has none).
        let code = supervise(world, worker, &args, &run_dir, &Supervision { start: Resume::Newest, ..sup.clone() });
        if code != 0 {
            eprintln!("sweep: {size} failed; rerun the same command to continue");
            return Ok(code);
        }
        let last = match newest_state(&run_dir)? {
            Some(state) if state.meta.step >= steps => state,
            reached => {
                let reached = reached.map_or(0, |state| state.meta.step);
                eprintln!("sweep: {size} stopped at step {reached} of {steps} (--time-limit): rerun the same command to continue");
                return Ok(UNFINISHED);
            }
        };
        let row = result_row(size, &run_dir, &cfg, steps, &last)?;
        run.write_sweep_row(&row)?;
        rows.push(row);
    }
    write_results(&spec.sweep_dir, &rows)?;
    Ok(0)
}

fn write_results(dir: &Path, rows: &[SweepRow]) -> anyhow::Result<()> {
    std::fs::write(dir.join("sweep.csv"), csv_table(rows))?;
    let against = |x: fn(&SweepRow) -> f64| -> Vec<(f64, f64)> { rows.iter().filter_map(|r| Some((x(r), r.val_ce?))).collect() };
    let (by_size, by_compute) = (against(|r| r.parameters as f64), against(|r| r.flops));
    let fit = json!({ "parameters": fits_json(&by_size), "compute": fits_json(&by_compute) });
    eprintln!("sweep: fit {fit}");
    std::fs::write(dir.join("fit.json"), serde_json::to_vec_pretty(&fit)?)?;
    let charts = [law_chart(&by_size, "parameters"), law_chart(&by_compute, "training FLOPs")];
    // The table and fit are written; a missing font costs the picture only.
    if let Err(err) = sampo_plot::write_png(&charts, 2, &dir.join("sweep.png")) {
        eprintln!("sweep: no sweep.png: {err:#}");
    }
    Ok(())
}

fn csv_table(rows: &[SweepRow]) -> String {
    let k = rows.iter().map(|r| r.val_ce_scale.len()).max().unwrap_or(0);
    let mut csv = String::from("size,parameters,tokens_seen,train_loss,val_ce");
    for s in 1..=k {
        csv.push_str(&format!(",val_ce_scale_{s}"));
    }
    csv.push_str(",wall_s,tokens_per_s,flops\n");
    for r in rows {
        let scales: Vec<String> = (0..k).map(|i| r.val_ce_scale.get(i).map_or(String::new(), f64::to_string)).collect();
        let or_blank = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
        let mut cells = vec![r.size.clone(), r.parameters.to_string(), r.tokens_seen.to_string(), or_blank(r.train_loss), or_blank(r.val_ce)];
        cells.extend(scales);
        cells.extend([r.wall_s.to_string(), r.tokens_per_s.to_string(), format!("{:e}", r.flops)]);
        csv.push_str(&cells.join(","));
        csv.push('\n');
    }
    csv
}

/// Both laws fitted to `points`: the pure power law with its exponent's 90 % interval, and
/// the law with an irreducible term (no interval: with three sizes it fits them exactly).
fn fits_json(points: &[(f64, f64)]) -> serde_json::Value {
    let power = match fit_log_log(points) {
        Some(LogLogFit { a, alpha, alpha_se, alpha_ci90, .. }) => json!({ "a": a, "alpha": alpha, "alpha_se": alpha_se, "alpha_ci90": alpha_ci90 }),
        None => json!({ "note": "fewer than 3 points: no error to estimate" }),
    };
    let with_floor = match fit_power_law(points) {
        Some(PowerLaw { a, alpha, c, sse }) => json!({ "a": a, "alpha": alpha, "c": c, "sse": sse }),
        None => json!({ "note": "fewer than 3 points: a 3-parameter fit is not meaningful" }),
    };
    json!({ "points": points.len(), "power_law": power, "power_law_form": "L = a * x^(-alpha), least squares on (ln x, ln L)", "with_floor": with_floor, "with_floor_form": "L = a * x^(-alpha) + c" })
}

/// The points, the pure power law through them and the two laws at its interval's ends, each
/// through the fit's centre (the geometric means of x and L), where the three meet.
fn law_chart(points: &[(f64, f64)], quantity: &str) -> sampo_plot::Chart {
    let Some(fit) = fit_log_log(points) else { return sampo_plot::law_chart(points, quantity, &[]) };
    let centre = (points.iter().map(|p| p.0.ln()).sum::<f64>() / points.len() as f64).exp();
    let through_centre = move |alpha: f64| move |x: f64| fit.eval(centre) * (x / centre).powf(-alpha);
    let [lo, hi] = fit.alpha_ci90;
    let (line, low, high) = (through_centre(fit.alpha), through_centre(lo), through_centre(hi));
    let laws: [(String, &dyn Fn(f64) -> f64); 3] = [
        (format!("fit: α = {:.3} ± {:.3}", fit.alpha, fit.alpha_se), &line),
        (format!("90 % interval: α = {lo:.3}"), &low),
        (format!("90 % interval: α = {hi:.3}"), &high),
    ];
    sampo_plot::law_chart(points, quantity, &laws)
}
