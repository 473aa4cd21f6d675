//! A run's metrics log ([`crate::RunDir::metrics_file`]): one JSON object per line (`split` is `train` or `val`), flushed
//! as written; the trainer writes it, sweeps, reports and tests read it.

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

/// The lines of a run's metrics log whose `split` is `split`, in order; a torn last line (a
/// crash mid-write) is skipped.
pub fn read_metrics(run_dir: &Path, split: &str) -> std::io::Result<Vec<Map<String, Value>>> {
    let text = std::fs::read_to_string(crate::RunDir::new(run_dir).metrics_file())?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok()?.as_object().cloned())
        .filter(|m| m.get("split").and_then(Value::as_str) == Some(split))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_back_one_split_and_skips_a_torn_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = crate::RunDir::new(dir.path()).metrics_file();
        let mut w = MetricsWriter::open(&path).unwrap();
        for (step, split) in [(0, "val"), (10, "train"), (10, "val")] {
            w.write(serde_json::json!({ "step": step, "split": split }).as_object().unwrap().clone()).unwrap();
        }
        std::fs::OpenOptions::new().append(true).open(&path).unwrap().write_all(b"{\"step\": 2").unwrap();
        let val: Vec<u64> = read_metrics(dir.path(), "val").unwrap().iter().map(|m| m["step"].as_u64().unwrap()).collect();
        assert_eq!(val, vec![0, 10]);
    }
}
