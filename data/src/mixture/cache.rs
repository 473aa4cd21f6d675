//! The index cache (`data_index.json` in a run dir): every episode's size and frame count,
//! and every RLDS shard's records, so a rerun lists the datasets without reading them again;
//! an episode whose size changed is read again.

use super::*;

/// One episode's entry in the cached index: its size tells whether the file changed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(super) struct CachedEpisode {
    pub(super) size: u64,
    pub(super) len: usize,
    /// 0 in caches written before widths were checked: such entries are read again.
    #[serde(default)]
    pub(super) action_dim: usize,
}

/// One RLDS shard's entry in the cached index: its records' spans and step counts, and how
/// many records were unreadable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct CachedShard {
    pub(super) size: u64,
    /// The camera the steps were counted by: another layout reads the shard again.
    pub(super) camera: String,
    pub(super) records: Vec<(RecordSpan, usize)>,
    pub(super) bad: usize,
}

/// The on-disk index cache: episode lengths by store key, for one data root.
#[derive(Debug, Default, Serialize, Deserialize)]
pub(super) struct IndexCache {
    pub(super) root: String,
    pub(super) episodes: BTreeMap<String, CachedEpisode>,
    #[serde(default)]
    pub(super) shards: BTreeMap<String, CachedShard>,
}

impl IndexCache {
    /// The cache at `path` if it exists, is readable and describes `root`; else empty.
    pub(super) fn load(path: &Path, root: &str) -> Self {
        let cache = std::fs::read(path).ok().and_then(|bytes| match serde_json::from_slice::<IndexCache>(&bytes) {
            Ok(c) => Some(c),
            Err(e) => {
                tracing::warn!("{}: unreadable index cache ({e}); rebuilding it", path.display());
                None
            }
        });
        match cache {
            Some(c) if c.root == root => c,
            _ => IndexCache { root: root.to_string(), ..IndexCache::default() },
        }
    }

    /// Writes through a temporary file, so a crash never leaves a torn cache.
    pub(super) fn save(&self, path: &Path) -> Result<(), DataError> {
        let io = |source| DataError::Io { path: path.to_path_buf(), source };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        // Per-process temporary name: every rank of a run may refresh the cache at once.
        let tmp = path.with_extension(format!("json.tmp{}", std::process::id()));
        std::fs::write(&tmp, serde_json::to_vec(self).expect("index cache serialises")).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }
}
