//! PNG sheets of frames for people to look at: rows of planar RGB frames in `[-1, 1]`.

use std::io;
use std::path::Path;

/// Writes `rows` (each `columns` planar `[3, size, size]` frames in `[-1, 1]`, back to back)
/// as one RGB PNG on white, 2 pixels between frames and a wider gap after every `group` rows
/// (`group = 0`: no wider gaps).
pub fn write_frame_rows(path: &Path, rows: &[&[f32]], columns: usize, size: usize, group: usize) -> io::Result<()> {
    let gap = 2;
    let groups = if group == 0 { 1 } else { rows.len().div_ceil(group) };
    let width = columns * (size + gap) + gap;
    let height = rows.len() * (size + gap) + gap + groups.saturating_sub(1) * 3 * gap;
    let mut img = vec![255u8; width * height * 3];
    let n = size * size;
    for (r, row) in rows.iter().enumerate() {
        let y0 = gap + r * (size + gap) + r.checked_div(group).unwrap_or(0) * 3 * gap;
        for col in 0..columns {
            let frame = &row[col * 3 * n..(col + 1) * 3 * n];
            let x0 = gap + col * (size + gap);
            for i in 0..n {
                for c in 0..3 {
                    img[((y0 + i / size) * width + x0 + i % size) * 3 + c] = ((frame[c * n + i] + 1.0) * 127.5).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    let file = std::fs::File::create(path)?;
    let mut enc = png::Encoder::new(io::BufWriter::new(file), width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header().map_err(io::Error::other)?.write_image_data(&img).map_err(io::Error::other)
}
