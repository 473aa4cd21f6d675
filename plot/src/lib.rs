//! Charts of SAMPO runs as PNG, through `plotters`.
//!
//! - [`RunCurves`] / [`curve_charts`]: a run dir's training loss and judged validation metric
//!   over steps (PSNR for a tokenizer, cross-entropy for a transformer), runs of one stage on
//!   one chart; `sampo-plot RUN_DIR…` draws them and prints each run's [`RunCurves::summary`].
//! - [`law_chart`]: a sweep's validation loss against parameters or compute with its fitted laws.
//! - [`Chart`], [`render_png`], [`write_png`]: the panels underneath, with titles, labelled
//!   axes, ticks and legends.
//! - [`FrameSheet`]: video frames in labelled rows, observed and predicted columns marked,
//!   numbers under a row (the evaluator's `grid.png`).
#![deny(missing_docs)]

mod chart;
mod runs;
mod sheet;

pub use chart::{render_png, write_png, Chart, Series, Style, FONT};
pub use runs::{curve_charts, RunCurves};
pub use sheet::{FrameRow, FrameSheet};

/// A sweep's chart: each size's validation loss against `quantity` (parameters, FLOPs) on a
/// log-log axes, and `laws` (legend name, function) drawn across them.
pub fn law_chart(points: &[(f64, f64)], quantity: &str, laws: &[(String, &dyn Fn(f64) -> f64)]) -> Chart {
    let mut series = vec![Series { name: "model sizes".into(), points: points.to_vec(), style: Style::Points }];
    let (lo, hi) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.0), hi.max(p.0)));
    let (lo, hi) = (lo.log10() - 0.1, hi.log10() + 0.1);
    for (name, law) in laws {
        let curve = (0..=100).map(|i| 10f64.powf(lo + (hi - lo) * i as f64 / 100.0)).map(|n| (n, law(n))).collect();
        series.push(Series { name: name.clone(), points: curve, style: Style::Line });
    }
    Chart {
        title: format!("validation loss against {quantity}"),
        x_label: format!("{quantity} (log scale)"),
        y_label: "validation loss (log scale)".into(),
        log_x: true,
        log_y: true,
        series,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The sweep's chart: the sizes as points and the law as a line over their span, on a log
    /// axis; it renders as one 640×420 panel.
    #[test]
    fn a_law_chart_draws_the_sizes_and_the_fit_across_them() {
        let points = [(1e5, 4.0), (1e6, 3.0), (1e7, 2.5)];
        let law = |n: f64| 10.0 * n.powf(-0.2) + 2.0;
        let chart = law_chart(&points, "parameters", &[("fit".to_string(), &law)]);
        assert_eq!(chart.series[0].points, points);
        let curve = &chart.series[1].points;
        assert!(curve[0].0 < 1e5 && curve[curve.len() - 1].0 > 1e7 && curve.iter().all(|&(n, l)| l == law(n)));
        let png = render_png(&[chart], 1).unwrap();
        std::fs::write(std::env::temp_dir().join("sampo_law_chart.png"), &png).unwrap();
        let dims = |at: usize| u32::from_be_bytes(png[at..at + 4].try_into().unwrap());
        assert_eq!((dims(16), dims(20)), (640, 420));
        assert!(law_chart(&points, "parameters", &[]).series.len() == 1);
    }
}
