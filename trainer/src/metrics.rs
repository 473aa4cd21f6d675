//! `run_dir/metrics.jsonl`: one JSON object per line, flushed as written.

use std::io::Write;
use std::path::Path;

use serde_json::{Map, Value};

/// Appends metric lines to a file.
pub struct MetricsWriter {
    file: std::fs::File,
}

impl MetricsWriter {
    /// Opens (appending) `path`.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        Ok(MetricsWriter { file: std::fs::OpenOptions::new().create(true).append(true).open(path)? })
    }

    /// Writes one line.
    pub fn write(&mut self, fields: Map<String, Value>) -> std::io::Result<()> {
        let mut line = serde_json::to_vec(&Value::Object(fields)).expect("metrics serialise");
        line.push(b'\n');
        self.file.write_all(&line)?;
        self.file.flush()
    }
}

/// Reads every line of a metrics file (for tests and reports).
pub fn read_metrics(path: &Path) -> std::io::Result<Vec<Map<String, Value>>> {
    let text = std::fs::read_to_string(path)?;
    Ok(text.lines().filter_map(|l| serde_json::from_str::<Value>(l).ok()).filter_map(|v| v.as_object().cloned()).collect())
}
