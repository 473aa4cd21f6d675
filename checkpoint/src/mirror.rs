//! A copy of the checkpoints in an object store (`s3://`, `gs://`, `az://`, `file://`).
//!
//! Uploads put every file of a step, then its `manifest.json`, then `latest`: a reader that
//! trusts only steps with a manifest never sees a partial checkpoint.

use std::path::{Path, PathBuf};

use sampo_store::Store;

use crate::folder::{check_entry, CheckpointError, Manifest, ManifestEntry};
use crate::{newest_valid, publish, verify};

/// Uploads a published checkpoint folder to `store/step_XXXXXXXX/`.
pub fn upload(store: &Store, dir: &Path) -> Result<(), CheckpointError> {
    let manifest = verify(dir)?;
    let name = dir.file_name().expect("step folder").to_string_lossy().into_owned();
    let read = |file: &str| {
        let path = dir.join(file);
        std::fs::read(&path).map_err(|source| CheckpointError::Io { path, source })
    };
    for entry in &manifest.files {
        store.put(&format!("{name}/{}", entry.file), read(&entry.file)?)?;
    }
    store.put(&format!("{name}/manifest.json"), read("manifest.json")?)?;
    store.put("latest", name.into_bytes())?;
    Ok(())
}

fn step_of(name: &str) -> Option<u64> {
    name.strip_prefix("step_")?.parse().ok()
}

/// Makes the newest remote checkpoint available locally when it is newer than every valid
/// local one: downloads it, checks every file against its manifest, publishes it into
/// `run_dir`. Returns the local folder of the newest valid checkpoint either way.
pub fn sync_newest(store: &Store, run_dir: &Path) -> Result<Option<PathBuf>, CheckpointError> {
    let local = newest_valid(run_dir);
    let local_step = local.as_ref().and_then(|d| step_of(&d.file_name()?.to_string_lossy()));
    for (step, dir) in remote_steps(store)?.into_iter().rev() {
        if local_step.is_some_and(|l| l >= step) {
            break;
        }
        match fetch(store, &dir, step) {
            Ok(files) => {
                let refs: Vec<(&str, &[u8])> = files.iter().map(|(n, b)| (n.as_str(), b.as_slice())).collect();
                let published = publish(run_dir, step, &refs)?;
                tracing::info!("checkpoint {}/{dir} downloaded to {}", store.url(), published.display());
                return Ok(Some(published));
            }
            Err(err) => tracing::warn!("skipping remote checkpoint {}/{dir}: {err}", store.url()),
        }
    }
    Ok(local)
}

/// Remote steps with a manifest, oldest first.
fn remote_steps(store: &Store) -> Result<Vec<(u64, String)>, CheckpointError> {
    let mut remote: Vec<(u64, String)> = store
        .list("")?
        .into_iter()
        .filter_map(|key| {
            let (dir, file) = key.split_once('/')?;
            (file == "manifest.json").then(|| Some((step_of(dir)?, dir.to_string()))).flatten()
        })
        .collect();
    remote.sort();
    Ok(remote)
}

/// Downloads only `model.safetensors` of a remote checkpoint into `local/<step>/`, checked
/// against its manifest: of the step folder `store` names, or of its newest step when it
/// names a mirror of a whole run. Returns the local file and its manifest entry.
pub fn fetch_model(store: &Store, local: &Path) -> Result<(PathBuf, ManifestEntry), CheckpointError> {
    let (prefix, name) = match store.get("manifest.json") {
        Ok(_) => (String::new(), store.url().rsplit('/').next().unwrap_or("step").to_string()),
        Err(_) => {
            let (_, dir) = remote_steps(store)?
                .pop()
                .ok_or_else(|| CheckpointError::NoManifest { path: store.url().into(), message: "no step_*/manifest.json under it".into() })?;
            (format!("{dir}/"), dir)
        }
    };
    let manifest: Manifest = serde_json::from_slice(&store.get(&format!("{prefix}manifest.json"))?)
        .map_err(|e| CheckpointError::NoManifest { path: store.url().into(), message: e.to_string() })?;
    let entry = manifest
        .files
        .into_iter()
        .find(|e| e.file == crate::MODEL_FILE)
        .ok_or_else(|| CheckpointError::NoManifest { path: store.url().into(), message: format!("the manifest lists no {}", crate::MODEL_FILE) })?;
    let bytes = store.get(&format!("{prefix}{}", crate::MODEL_FILE))?;
    let url = PathBuf::from(format!("{}/{prefix}{}", store.url(), crate::MODEL_FILE));
    check_entry(url, &bytes, &entry)?;
    let dir = local.join(name);
    std::fs::create_dir_all(&dir).map_err(|source| CheckpointError::Io { path: dir.clone(), source })?;
    // Written under a temporary name and renamed: ranks that fetch the same checkpoint into
    // the same folder never read a file another is still writing.
    let path = dir.join(crate::MODEL_FILE);
    let partial = dir.join(format!("{}.{}.partial", crate::MODEL_FILE, std::process::id()));
    let io = |source| CheckpointError::Io { path: path.clone(), source };
    std::fs::write(&partial, bytes).map_err(io)?;
    std::fs::rename(&partial, &path).map_err(io)?;
    Ok((path, entry))
}

/// Downloads one remote step and checks it against its manifest.
fn fetch(store: &Store, dir: &str, step: u64) -> Result<Vec<(String, Vec<u8>)>, CheckpointError> {
    let manifest: Manifest = serde_json::from_slice(&store.get(&format!("{dir}/manifest.json"))?)
        .map_err(|e| CheckpointError::NoManifest { path: dir.into(), message: e.to_string() })?;
    if manifest.step != step {
        return Err(CheckpointError::NoManifest { path: dir.into(), message: format!("manifest says step {}", manifest.step) });
    }
    manifest
        .files
        .iter()
        .map(|entry| {
            let bytes = store.get(&format!("{dir}/{}", entry.file))?;
            check_entry(format!("{}/{dir}/{}", store.url(), entry.file).into(), &bytes, entry)?;
            Ok((entry.file.clone(), bytes))
        })
        .collect()
}
