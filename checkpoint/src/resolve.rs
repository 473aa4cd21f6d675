//! One answer to "which checkpoint does this name?", for the trainer, the evaluator and the
//! sweeps alike.

use std::path::{Path, PathBuf};

use crate::{mirror, newest_valid, verify_file, CheckpointError, MODEL_FILE};

/// A checkpoint found from what a user named.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Located {
    /// The checkpoint folder (for a URL: the local copy of its weights).
    pub dir: PathBuf,
    /// The run dir it belongs to, when it is a local run's checkpoint.
    pub run_dir: Option<PathBuf>,
    /// The sha256 of its `model.safetensors`, as its manifest lists it and the file was
    /// checked to have.
    pub model_sha256: String,
}

impl Located {
    /// Its `model.safetensors`.
    pub fn model_file(&self) -> PathBuf {
        self.dir.join(MODEL_FILE)
    }
}

/// The checkpoint `source` names, its weights checked against its manifest: a checkpoint
/// folder; a run dir (its newest valid checkpoint); or an object-store URL of either, whose
/// `model.safetensors` alone is downloaded into `scratch`.
pub fn resolve(source: &str, scratch: &Path) -> Result<Located, CheckpointError> {
    if sampo_store::is_url(source) && !source.starts_with("file://") {
        let store = sampo_store::Store::open(source)?;
        let (file, entry) = mirror::fetch_model(&store, scratch)?;
        return Ok(Located { dir: file.parent().expect("a folder per step").to_path_buf(), run_dir: None, model_sha256: entry.sha256 });
    }
    let path = Path::new(source.strip_prefix("file://").unwrap_or(source));
    let missing = |message: &str| CheckpointError::Missing { path: path.to_path_buf(), message: message.to_string() };
    if !path.is_dir() {
        return Err(missing("no such checkpoint folder or run dir"));
    }
    let dir = if path.join("manifest.json").exists() {
        path.to_path_buf()
    } else {
        newest_valid(path).ok_or_else(|| missing("no valid checkpoint in this run dir"))?
    };
    let entry = verify_file(&dir, MODEL_FILE)?;
    let run_dir = dir.parent().and_then(Path::parent).filter(|r| crate::RunDir::new(r).checkpoints().is_dir()).map(Path::to_path_buf);
    Ok(Located { dir, run_dir, model_sha256: entry.sha256 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{publish, step_dir};

    /// A folder, its run dir and a `file://` URL of the folder all name the same checkpoint;
    /// a run dir without one and a missing path are errors naming the path.
    #[test]
    fn folders_run_dirs_and_urls_resolve_alike() {
        let run = tempfile::tempdir().unwrap();
        publish(run.path(), 3, &[(MODEL_FILE, b"w3")]).unwrap();
        let newest = publish(run.path(), 5, &[(MODEL_FILE, b"w5")]).unwrap();
        let scratch = run.path().join("scratch");
        let model_sha256 = crate::folder::sha256_hex(b"w5");
        let expected = Located { dir: newest.clone(), run_dir: Some(run.path().to_path_buf()), model_sha256 };
        assert_eq!(resolve(run.path().to_str().unwrap(), &scratch).unwrap(), expected);
        assert_eq!(resolve(newest.to_str().unwrap(), &scratch).unwrap(), expected);
        assert_eq!(resolve(&format!("file://{}", newest.display()), &scratch).unwrap(), expected);
        assert_eq!(resolve(step_dir(run.path(), 3).to_str().unwrap(), &scratch).unwrap().dir, step_dir(run.path(), 3));
        let empty = tempfile::tempdir().unwrap();
        let err = resolve(empty.path().to_str().unwrap(), &scratch).unwrap_err().to_string();
        assert!(err.contains("no valid checkpoint in this run dir"), "{err}");
        let err = resolve("/no/such/run", &scratch).unwrap_err().to_string();
        assert_eq!(err, "/no/such/run: no such checkpoint folder or run dir");
    }
}
