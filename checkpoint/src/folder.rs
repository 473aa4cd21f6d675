use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// A checkpoint that cannot be written or used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckpointError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The folder has no readable manifest (torn write).
    #[error("{path}: no valid manifest.json ({message}); the checkpoint is incomplete")]
    NoManifest {
        /// The checkpoint folder.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// A file's size or hash differs from the manifest.
    #[error("{path}: {what} differs from manifest.json (expected {expected}, found {found})")]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// `size` or `sha256`.
        what: &'static str,
        /// Per the manifest.
        expected: String,
        /// On disk.
        found: String,
    },
    /// The remote copy could not be read or written.
    #[error(transparent)]
    Store(#[from] sampo_store::StoreError),
    /// Tensors in a file do not fit the module or state.
    #[error("{path}: {message}")]
    Content {
        /// The file.
        path: PathBuf,
        /// What does not fit.
        message: String,
    },
    /// No checkpoint where one was named.
    #[error("{path}: {message}")]
    Missing {
        /// What was named.
        path: PathBuf,
        /// What is there instead.
        message: String,
    },
    /// A valid checkpoint this run cannot continue from or load (another model or batch).
    #[error("{path}: {message}")]
    Incompatible {
        /// The file.
        path: PathBuf,
        /// What differs.
        message: String,
    },
    /// `--resume-from` named something other than one of the run's own valid checkpoints.
    #[error("--resume-from {path}: {message}")]
    NotAResumePoint {
        /// What was named.
        path: PathBuf,
        /// Why it cannot be resumed from.
        message: String,
    },
    /// A run started afresh in a run dir where an earlier run left checkpoints.
    #[error("{run_dir} holds an earlier run's checkpoints (newest {newest}): pass --resume to continue it, or choose another run_dir")]
    UsedRunDir {
        /// The run dir.
        run_dir: PathBuf,
        /// Its newest checkpoint folder.
        newest: PathBuf,
    },
}

impl CheckpointError {
    /// Whether the user's input is at fault (a run dir in use, a checkpoint of another kind or
    /// structure than asked for), not the machine or a damaged file: such a run exits 2, as a
    /// bad config does.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, CheckpointError::UsedRunDir { .. } | CheckpointError::Incompatible { .. } | CheckpointError::NotAResumePoint { .. })
    }
}

/// Refuses a fresh start (no `--resume`) in a run dir an earlier run left checkpoints in: its
/// logs would mix with the new run's, and a restart would continue whichever is newest.
pub fn ensure_unused(run_dir: &Path) -> Result<(), CheckpointError> {
    match step_dirs(run_dir).pop() {
        Some(newest) => Err(CheckpointError::UsedRunDir { run_dir: run_dir.to_path_buf(), newest }),
        None => Ok(()),
    }
}

/// One file of a checkpoint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ManifestEntry {
    /// File name inside the folder.
    pub file: String,
    /// Bytes.
    pub size: u64,
    /// Hex sha256.
    pub sha256: String,
}

/// `manifest.json`: the last file written; its presence means the folder is complete.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Manifest {
    /// Optimiser step of the checkpoint.
    pub step: u64,
    /// Every other file of the folder.
    pub files: Vec<ManifestEntry>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_path_buf(), source }
}

pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

fn hex(digest: &[u8]) -> String {
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = std::fs::File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))
}

/// `run_dir/checkpoints/step_XXXXXXXX`.
pub fn step_dir(run_dir: &Path, step: u64) -> PathBuf {
    crate::RunDir::new(run_dir).checkpoints().join(format!("step_{step:08}"))
}

/// Writes its contents into the stream it is given.
pub type WriteFn<'a> = Box<dyn FnOnce(&mut dyn Write) -> std::io::Result<()> + Send + 'a>;

/// One file of a checkpoint: its name and what writes it. Large files stream straight from
/// their buffers into the file; nothing is serialised into memory first.
pub struct CheckpointFile<'a> {
    /// File name inside the step folder.
    pub name: String,
    /// Writes the file's bytes.
    pub write: WriteFn<'a>,
}

impl<'a> CheckpointFile<'a> {
    /// A file whose bytes are already in memory.
    pub fn bytes(name: &str, bytes: impl AsRef<[u8]> + Send + 'a) -> Self {
        CheckpointFile { name: name.to_string(), write: Box::new(move |out| out.write_all(bytes.as_ref())) }
    }
}

/// A file being written: counts and hashes the bytes on their way to the disk, so the
/// manifest costs no second read, and keeps the disk busy from the first chunk on. Each chunk
/// is handed to writeback as soon as it is written and the one before it is waited for and
/// dropped from the page cache, so a checkpoint several times the dirty-page limit streams at
/// the disk's speed instead of stalling in the kernel's throttling, and the hashing of one
/// chunk overlaps the writing of the last.
struct StreamingFile {
    file: std::fs::File,
    hasher: Sha256,
    size: u64,
    /// Bytes handed to writeback so far.
    started: u64,
    /// Bytes on the disk and out of the page cache.
    settled: u64,
}

/// Bytes per write and per writeback request.
const CHUNK: u64 = 32 << 20;

impl StreamingFile {
    fn new(file: std::fs::File) -> Self {
        StreamingFile { file, hasher: Sha256::new(), size: 0, started: 0, settled: 0 }
    }

    #[cfg(target_os = "linux")]
    fn writeback(&mut self, last: bool) {
        use std::os::fd::AsRawFd;
        let fd = self.file.as_raw_fd();
        if self.size - self.started < CHUNK && !last {
            return;
        }
        // SAFETY: plain syscalls on our own open descriptor; failures only lose the hint.
        unsafe {
            libc::sync_file_range(fd, self.started as i64, (self.size - self.started) as i64, libc::SYNC_FILE_RANGE_WRITE);
            if self.started > self.settled {
                let flags = libc::SYNC_FILE_RANGE_WAIT_BEFORE | libc::SYNC_FILE_RANGE_WRITE | libc::SYNC_FILE_RANGE_WAIT_AFTER;
                let len = (self.started - self.settled) as i64;
                libc::sync_file_range(fd, self.settled as i64, len, flags);
                libc::posix_fadvise(fd, self.settled as i64, len, libc::POSIX_FADV_DONTNEED);
                self.settled = self.started;
            }
        }
        self.started = self.size;
    }

    #[cfg(not(target_os = "linux"))]
    fn writeback(&mut self, _: bool) {}
}

impl Write for StreamingFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(&buf[..buf.len().min(CHUNK as usize)])?;
        self.hasher.update(&buf[..n]);
        self.size += n as u64;
        self.writeback(false);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// Streams one file to `path` (through a buffer, so small writes of a header coalesce),
/// fsyncs it and returns its manifest entry.
fn write_hashed(path: &Path, name: &str, write: WriteFn<'_>) -> Result<ManifestEntry, CheckpointError> {
    let file = std::fs::File::create(path).map_err(io(path))?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, StreamingFile::new(file));
    write(&mut out).map_err(io(path))?;
    let mut streamed = out.into_inner().map_err(|e| io(path)(e.into_error()))?;
    streamed.writeback(true);
    streamed.file.sync_all().map_err(io(path))?;
    let sha256 = hex(&streamed.hasher.finalize());
    Ok(ManifestEntry { file: name.to_string(), size: streamed.size, sha256 })
}

/// Publishes a checkpoint atomically: files into a temporary folder, the manifest last, one
/// rename into place, then the `latest` pointer. A crash at any point leaves either the old
/// state or the complete new folder.
pub fn publish(run_dir: &Path, step: u64, files: &[(&str, &[u8])]) -> Result<PathBuf, CheckpointError> {
    publish_files(run_dir, step, files.iter().map(|(name, bytes)| CheckpointFile::bytes(name, *bytes)).collect())
}

/// [`publish`] with each file streamed by its writer.
pub fn publish_files(run_dir: &Path, step: u64, files: Vec<CheckpointFile<'_>>) -> Result<PathBuf, CheckpointError> {
    let root = crate::RunDir::new(run_dir).checkpoints();
    std::fs::create_dir_all(&root).map_err(io(&root))?;
    let final_dir = step_dir(run_dir, step);
    let tmp = root.join(format!("step_{step:08}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let mut entries = Vec::with_capacity(files.len());
    for file in files {
        entries.push(write_hashed(&tmp.join(&file.name), &file.name, file.write)?);
        fault_injection_point(step);
    }
    let manifest = serde_json::to_vec_pretty(&Manifest { step, files: entries }).expect("manifest serialises");
    write_synced(&tmp.join("manifest.json"), &manifest)?;
    if final_dir.exists() {
        std::fs::remove_dir_all(&final_dir).map_err(io(&final_dir))?;
    }
    std::fs::rename(&tmp, &final_dir).map_err(io(&final_dir))?;
    point_latest_at(run_dir, &final_dir)?;
    Ok(final_dir)
}

/// Rewrites `checkpoints/latest` to name the folder `dir`, atomically.
fn point_latest_at(run_dir: &Path, dir: &Path) -> Result<(), CheckpointError> {
    let root = crate::RunDir::new(run_dir).checkpoints();
    let latest_tmp = root.join("latest.tmp");
    write_synced(&latest_tmp, dir.file_name().unwrap_or_default().to_string_lossy().as_bytes())?;
    std::fs::rename(&latest_tmp, root.join("latest")).map_err(io(&root))
}

/// Deletes all but the newest `keep_last` published checkpoints (0 keeps all). Only complete
/// folders count, so a retention pass can never leave the run without a valid checkpoint.
pub fn prune(run_dir: &Path, keep_last: usize) -> Result<(), CheckpointError> {
    if keep_last == 0 {
        return Ok(());
    }
    let mut dirs = published(run_dir);
    let excess = dirs.len().saturating_sub(keep_last);
    for dir in dirs.drain(..excess) {
        std::fs::remove_dir_all(&dir).map_err(io(&dir))?;
    }
    Ok(())
}

/// Published step folders (with a manifest), oldest first.
fn published(run_dir: &Path) -> Vec<PathBuf> {
    let mut dirs = step_dirs(run_dir);
    dirs.retain(|d| d.join("manifest.json").exists());
    dirs
}

/// Every `step_XXXXXXXX` folder (not `.tmp`), oldest first.
fn step_dirs(run_dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(crate::RunDir::new(run_dir).checkpoints()) else { return Vec::new() };
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            p.is_dir() && name.starts_with("step_") && !name.ends_with(".tmp")
        })
        .collect();
    dirs.sort();
    dirs
}

/// Crash tests: `SAMPO_FAULT_KILL_DURING_CHECKPOINT=<step>` makes the process SIGKILL itself
/// after the first file of that step's checkpoint is written, i.e. mid-write.
fn fault_injection_point(step: u64) {
    if std::env::var("SAMPO_FAULT_KILL_DURING_CHECKPOINT").ok().and_then(|v| v.parse::<u64>().ok()) == Some(step) {
        // SAFETY: kill(2) on our own pid; no memory is touched.
        unsafe { libc::kill(libc::getpid(), libc::SIGKILL) };
    }
}

fn read_manifest(dir: &Path) -> Result<Manifest, CheckpointError> {
    let text = std::fs::read(dir.join("manifest.json")).map_err(|e| CheckpointError::NoManifest { path: dir.to_path_buf(), message: e.to_string() })?;
    serde_json::from_slice(&text).map_err(|e| CheckpointError::NoManifest { path: dir.to_path_buf(), message: e.to_string() })
}

/// Checks `bytes`, read from `path`, against its manifest entry.
pub(crate) fn check_entry(path: PathBuf, bytes: &[u8], entry: &ManifestEntry) -> Result<(), CheckpointError> {
    if bytes.len() as u64 != entry.size {
        return Err(CheckpointError::Mismatch { path, what: "size", expected: entry.size.to_string(), found: bytes.len().to_string() });
    }
    let found = sha256_hex(bytes);
    if found != entry.sha256 {
        return Err(CheckpointError::Mismatch { path, what: "sha256", expected: entry.sha256.clone(), found });
    }
    Ok(())
}

/// Checks every file of a checkpoint folder against its manifest.
pub fn verify(dir: &Path) -> Result<Manifest, CheckpointError> {
    let manifest = read_manifest(dir)?;
    for entry in &manifest.files {
        let path = dir.join(&entry.file);
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        check_entry(path, &bytes, entry)?;
    }
    Ok(manifest)
}

/// Checks one file of a checkpoint folder against its manifest (an evaluator reads only
/// the model weights, not the much larger train state); returns its entry, whose sha256 the
/// file now has.
pub fn verify_file(dir: &Path, file: &str) -> Result<ManifestEntry, CheckpointError> {
    let manifest = read_manifest(dir)?;
    let entry = manifest
        .files
        .into_iter()
        .find(|e| e.file == file)
        .ok_or_else(|| CheckpointError::NoManifest { path: dir.to_path_buf(), message: format!("the manifest lists no {file}") })?;
    let path = dir.join(file);
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    check_entry(path, &bytes, &entry)?;
    Ok(entry)
}

/// The checkpoint folder of `run_dir` that `chosen` names (its path, or its folder name
/// `step_XXXXXXXX`), checked against its manifest: a resume from it continues exactly that
/// run, so a folder of another run dir, or a damaged one, is refused.
pub fn resume_point(run_dir: &Path, chosen: &Path) -> Result<PathBuf, CheckpointError> {
    let refuse = |message: String| CheckpointError::NotAResumePoint { path: chosen.to_path_buf(), message };
    let by_name = crate::RunDir::new(run_dir).checkpoints().join(chosen);
    let named = if chosen.components().count() == 1 { by_name } else { chosen.to_path_buf() };
    let canonical = |p: &Path| p.canonicalize().map_err(|e| refuse(format!("{}: {e}", p.display())));
    let dir = canonical(&named)?;
    let ours: Vec<PathBuf> = step_dirs(run_dir).iter().filter_map(|d| d.canonicalize().ok()).collect();
    if !ours.contains(&dir) {
        return Err(refuse(format!(
            "not a checkpoint folder of {} (its checkpoints/step_XXXXXXXX folders; train.init_from starts a new run from another run's weights)",
            run_dir.display()
        )));
    }
    verify(&dir).map_err(|e| refuse(e.to_string()))?;
    Ok(dir)
}

/// Moves every checkpoint folder of `run_dir` newer than `dir` into `checkpoints/superseded/`
/// and points `latest` at `dir`: after a resume from `dir` they belong to an abandoned line,
/// and a later `--resume` must not continue it. Returns the folders moved.
pub fn supersede_newer(run_dir: &Path, dir: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let run = crate::RunDir::new(run_dir);
    let name = dir.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    let newer: Vec<PathBuf> = step_dirs(run_dir).into_iter().filter(|d| d.file_name().is_some_and(|n| n > name.as_os_str())).collect();
    let aside = run.superseded_checkpoints();
    let mut moved = Vec::with_capacity(newer.len());
    for d in newer {
        std::fs::create_dir_all(&aside).map_err(io(&aside))?;
        let mut to = aside.join(d.file_name().expect("a step folder"));
        // An earlier resume may have set aside a folder of the same step.
        for n in 1.. {
            if !to.exists() {
                break;
            }
            to = aside.join(format!("{}.{n}", d.file_name().expect("a step folder").to_string_lossy()));
        }
        std::fs::rename(&d, &to).map_err(io(&d))?;
        moved.push(to);
    }
    point_latest_at(run_dir, dir)?;
    Ok(moved)
}

/// The newest checkpoint folder of a run that passes [`verify`]; invalid ones are skipped
/// with a warning naming them.
pub fn newest_valid(run_dir: &Path) -> Option<PathBuf> {
    step_dirs(run_dir).into_iter().rev().find(|d| match verify(d) {
        Ok(_) => true,
        Err(err) => {
            tracing::warn!("skipping checkpoint: {err}");
            false
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flipped_byte_is_detected_and_the_previous_checkpoint_used() {
        let run = tempfile::tempdir().unwrap();
        publish(run.path(), 1, &[("a.bin", b"first")]).unwrap();
        let second = publish(run.path(), 2, &[("a.bin", b"second")]).unwrap();
        assert_eq!(newest_valid(run.path()), Some(second.clone()));
        std::fs::write(second.join("a.bin"), b"secopd").unwrap();
        let err = verify(&second).unwrap_err().to_string();
        assert!(err.contains("sha256 differs"), "{err}");
        assert_eq!(newest_valid(run.path()), Some(step_dir(run.path(), 1)));
    }

    #[test]
    fn retention_keeps_the_newest_complete_folders() {
        let run = tempfile::tempdir().unwrap();
        for step in 1..=4 {
            publish(run.path(), step, &[("a.bin", b"x")]).unwrap();
        }
        prune(run.path(), 2).unwrap();
        assert_eq!(published(run.path()), vec![step_dir(run.path(), 3), step_dir(run.path(), 4)]);
    }

    #[test]
    fn torn_folder_without_manifest_is_skipped() {
        let run = tempfile::tempdir().unwrap();
        publish(run.path(), 1, &[("a.bin", b"ok")]).unwrap();
        let torn = step_dir(run.path(), 5);
        std::fs::create_dir_all(&torn).unwrap();
        std::fs::write(torn.join("a.bin"), b"half").unwrap();
        assert!(matches!(verify(&torn), Err(CheckpointError::NoManifest { .. })));
        assert_eq!(newest_valid(run.path()), Some(step_dir(run.path(), 1)));
        assert_eq!(std::fs::read_to_string(run.path().join("checkpoints/latest")).unwrap(), "step_00000001");
    }
}
