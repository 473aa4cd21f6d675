//! Line and point charts drawn with `plotters` into an RGB buffer and encoded as PNG: panels in
//! a grid, each with a title, labelled axes, ticks and a legend.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Context};
use plotters::prelude::*;

/// Where the charts' font is read from; `scripts/setup.sh` installs it (`fonts-dejavu-core`).
pub const FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

const PANEL: (u32, u32) = (640, 420);

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// Points joined in order.
    Line,
    /// One marker per point.
    Points,
}

/// A named set of `(x, y)` points.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// The legend's entry.
    pub name: String,
    /// The points, in drawing order.
    pub points: Vec<(f64, f64)>,
    /// Line or markers.
    pub style: Style,
}

/// One panel.
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    /// The caption above the panel.
    pub title: String,
    /// The x axis's label.
    pub x_label: String,
    /// The y axis's label.
    pub y_label: String,
    /// A logarithmic x axis (every x must be > 0); ticks still read in x's own units.
    pub log_x: bool,
    /// A logarithmic y axis, likewise: a power law is a straight line on two of them.
    pub log_y: bool,
    /// The series, each in its own colour.
    pub series: Vec<Series>,
}

/// `charts` as PNG bytes, `columns` panels to a row.
pub fn render_png(charts: &[Chart], columns: usize) -> anyhow::Result<Vec<u8>> {
    anyhow::ensure!(!charts.is_empty(), "nothing to plot");
    register_font()?;
    let columns = columns.clamp(1, charts.len());
    let rows = charts.len().div_ceil(columns);
    let (w, h) = (PANEL.0 * columns as u32, PANEL.1 * rows as u32);
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        for (chart, area) in charts.iter().zip(root.split_evenly((rows, columns))) {
            draw(chart, &area).map_err(|e| anyhow!("drawing `{}`: {e}", chart.title))?;
        }
        root.present().map_err(|e| anyhow!("drawing: {e}"))?;
    }
    encode_png(&rgb, w, h)
}

/// RGB bytes, `w × h`, as PNG.
pub(crate) fn encode_png(rgb: &[u8], w: u32, h: u32) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    // Charts are flat colour: the best compression makes them a fraction of the default's size.
    encoder.set_compression(png::Compression::Best);
    encoder.set_filter(png::FilterType::Paeth);
    encoder.write_header()?.write_image_data(rgb)?;
    Ok(out)
}

/// [`render_png`] written to `path`.
pub fn write_png(charts: &[Chart], columns: usize, path: &Path) -> anyhow::Result<()> {
    write_file(path, &render_png(charts, columns)?)
}

/// Writes rendered bytes to `path`, naming it on failure.
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Registers [`FONT`] as plotters' `sans-serif` once per process.
pub(crate) fn register_font() -> anyhow::Result<()> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    let registered = REGISTERED.get_or_init(|| {
        let bytes =
            std::fs::read(FONT).map_err(|e| format!("{FONT}: {e} (the charts' font: `apt-get install fonts-dejavu-core`, as scripts/setup.sh does)"))?;
        // plotters keeps the font for the process's life.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).map_err(|_| format!("{FONT}: not a font"))
    });
    registered.clone().map_err(|e| anyhow!(e))
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

fn draw(chart: &Chart, area: &Area<'_>) -> Result<(), Box<dyn std::error::Error>> {
    let axis = |log: bool| move |v: f64| if log { v.log10() } else { v };
    let (x, y) = (axis(chart.log_x), axis(chart.log_y));
    let placed = |s: &Series| -> Vec<(f64, f64)> { s.points.iter().map(|&(px, py)| (x(px), y(py))).filter(|p| p.0.is_finite() && p.1.is_finite()).collect() };
    let points: Vec<(f64, f64)> = chart.series.iter().flat_map(placed).collect();
    let (x_range, y_range) = (padded(points.iter().map(|p| p.0)), padded(points.iter().map(|p| p.1)));
    let mut cc = ChartBuilder::on(area)
        .caption(&chart.title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x_range, y_range)?;
    let log_tick = |v: &f64| tick(10f64.powf(*v));
    let linear_tick = |v: &f64| tick(*v);
    let formatter = |log: bool| -> &dyn Fn(&f64) -> String {
        if log {
            &log_tick
        } else {
            &linear_tick
        }
    };
    cc.configure_mesh()
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .x_label_formatter(formatter(chart.log_x))
        .y_label_formatter(formatter(chart.log_y))
        .draw()?;
    for (i, s) in chart.series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let pts = placed(s);
        let legend = move |(lx, ly): (i32, i32)| PathElement::new(vec![(lx, ly), (lx + 20, ly)], color.stroke_width(2));
        match s.style {
            Style::Line => cc.draw_series(LineSeries::new(pts, color.stroke_width(2)))?.label(s.name.as_str()).legend(legend),
            Style::Points => cc.draw_series(pts.into_iter().map(|p| Circle::new(p, 5, color.filled())))?.label(s.name.as_str()).legend(legend),
        };
    }
    cc.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).label_font(("sans-serif", 14)).draw()?;
    Ok(())
}

/// The range of `values` with a margin, never empty.
fn padded(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(hi.abs().max(1.0) * 1e-3);
    lo - pad..hi + pad
}

/// A tick label: as many digits as the magnitude needs, no trailing noise.
fn tick(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e5).contains(&a) {
        format!("{v:.1e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_read_as_numbers() {
        assert_eq!([tick(0.0), tick(0.25), tick(12.5), tick(1500.0), tick(2.5e6), tick(1e-4)], ["0", "0.25", "12.5", "1500", "2.5e6", "1.0e-4"]);
    }

    #[test]
    fn ranges_are_padded_and_never_empty() {
        assert_eq!(padded([].into_iter()), 0.0..1.0);
        let r = padded([2.0, 2.0].into_iter());
        assert!(r.start < 2.0 && r.end > 2.0);
        let r = padded([0.0, 10.0].into_iter());
        assert_eq!((r.start, r.end), (-0.5, 10.5));
    }
}
