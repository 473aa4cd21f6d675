//! Run dirs as curves: each run's training loss and the validation metric its stage is judged
//! by, over steps, from its metrics log; runs of one stage share a chart. And the one-line
//! summary of what a run's validation found.

use std::path::{Path, PathBuf};

use anyhow::Context;
use sampo_checkpoint::metrics::{self, number, TrainLine, ValLine};
use sampo_checkpoint::RunDir;
use sampo_config::Stage;

use crate::chart::{Chart, Series, Style};

/// A run's metric lines, with what it trained.
#[derive(Debug, Clone)]
pub struct RunCurves {
    /// The run dir, as given.
    pub dir: PathBuf,
    /// The stage from the run's config (`None` where the run dir has no config).
    pub stage: Option<Stage>,
    /// Its train lines, in order.
    pub train: Vec<TrainLine>,
    /// Its validation lines, in order.
    pub val: Vec<ValLine>,
}

impl RunCurves {
    /// Reads the run dir's config and metrics log.
    pub fn read(dir: &Path) -> anyhow::Result<Self> {
        let run = RunDir::new(dir);
        let stage = run.read_config()?.map(|c| c.stage.kind());
        let lines = metrics::read_metrics(dir).with_context(|| format!("{}: no readable metrics log (is it a run dir?)", dir.display()))?;
        let (train, val) = metrics::partition(lines);
        Ok(RunCurves { dir: dir.to_path_buf(), stage, train, val })
    }

    /// The validation metric the run's stage is judged by, and its axis label.
    fn judged_by(&self) -> (&'static str, &'static str) {
        match self.stage {
            Some(Stage::Tokenizer) => ("psnr", "validation PSNR (dB)"),
            Some(Stage::Transformer) => ("ce", "validation cross-entropy (nats, summed over scales)"),
            None => ("loss", "validation loss"),
        }
    }

    fn stage_name(&self) -> &'static str {
        self.stage.map_or("run", Stage::name)
    }

    /// `dir (stage): validation M first (step a) → last (step b), ±x %; at step b: the rest`.
    pub fn summary(&self) -> String {
        let (key, _) = self.judged_by();
        let head = format!("{} ({})", self.dir.display(), self.stage_name());
        let values: Vec<(&ValLine, f64)> = self.val.iter().filter_map(|v| Some((v, v.metrics.get(key)?.one()?))).collect();
        let (Some(&(start, first)), Some(&(end, last))) = (values.first(), values.last()) else {
            return format!("{head}: no validation line with `{key}`");
        };
        let rest: Vec<String> = end.metrics.iter().filter(|(k, _)| k.as_str() != key).map(|(k, m)| format!("{k} {m}")).collect();
        let change = if first != 0.0 { format!(", {:+.0} %", 100.0 * (last - first) / first.abs()) } else { String::new() };
        let (s0, s1) = (start.step, end.step);
        format!("{head}: validation {key} {} (step {s0}) → {} (step {s1}){change}; at step {s1}: {}", number(first), number(last), rest.join(", "))
    }
}

/// Two charts per stage among `runs`, in the order the stages first appear: the training loss
/// and the judged validation metric, each with one line per run of that stage.
pub fn curve_charts(runs: &[RunCurves]) -> Vec<Chart> {
    let mut stages: Vec<Option<Stage>> = Vec::new();
    for r in runs {
        if !stages.contains(&r.stage) {
            stages.push(r.stage);
        }
    }
    let mut charts = Vec::new();
    for stage in stages {
        let of_stage: Vec<&RunCurves> = runs.iter().filter(|r| r.stage == stage).collect();
        let (key, y_label) = of_stage[0].judged_by();
        let name = of_stage[0].stage_name();
        let line = |r: &RunCurves, points: Vec<(f64, f64)>| Series { name: r.dir.display().to_string(), points, style: Style::Line };
        charts.push(Chart {
            title: format!("{name}: training loss"),
            x_label: "step".into(),
            y_label: "training loss".into(),
            log_x: false,
            log_y: false,
            series: of_stage.iter().map(|r| line(r, r.train.iter().map(|t| (t.step as f64, t.loss)).collect())).collect(),
        });
        charts.push(Chart {
            title: format!("{name}: validation {key}"),
            x_label: "step".into(),
            y_label: y_label.into(),
            log_x: false,
            log_y: false,
            series: of_stage.iter().map(|r| line(r, r.val.iter().filter_map(|v| Some((v.step as f64, v.metrics.get(key)?.one()?))).collect())).collect(),
        });
    }
    charts
}

#[cfg(test)]
mod tests {
    use super::*;
    use sampo_checkpoint::metrics::{Metric, Metrics};

    fn val(step: u64, ce: f64) -> ValLine {
        let metrics: Metrics = [("ce".to_string(), Metric::One(Some(ce))), ("ce_scale".to_string(), Metric::Each(vec![Some(1.5), None]))].into();
        ValLine { step, metrics }
    }

    #[test]
    fn a_summary_gives_the_judged_metric_first_to_last_and_the_rest_at_the_end() {
        let run = RunCurves { dir: "runs/x".into(), stage: Some(Stage::Transformer), train: vec![], val: vec![val(0, 40.0), val(300, 30.0)] };
        assert_eq!(run.summary(), "runs/x (transformer): validation ce 40.00 (step 0) → 30.00 (step 300), -25 %; at step 300: ce_scale [1.50, –]");
        let none = RunCurves { val: vec![], ..run };
        assert_eq!(none.summary(), "runs/x (transformer): no validation line with `ce`");
    }

    #[test]
    fn runs_of_one_stage_share_their_charts() {
        let run = |dir: &str, stage| RunCurves { dir: dir.into(), stage: Some(stage), train: vec![], val: vec![val(0, 1.0)] };
        let charts = curve_charts(&[run("a", Stage::Transformer), run("b", Stage::Tokenizer), run("c", Stage::Transformer)]);
        let titles: Vec<&str> = charts.iter().map(|c| c.title.as_str()).collect();
        assert_eq!(titles, ["transformer: training loss", "transformer: validation ce", "tokenizer: training loss", "tokenizer: validation psnr"]);
        let names: Vec<&str> = charts[1].series.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["a", "c"]);
        assert_eq!(charts[1].series[0].points, [(0.0, 1.0)]);
        assert!(charts[3].series[0].points.is_empty(), "a tokenizer is judged by psnr, which these lines lack");
    }
}
