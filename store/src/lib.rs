//! One blocking interface over `object_store` for the data path and checkpoints.
//!
//! # Brief overview
//! [`Store::open`] takes a plain path or a URL (`file://`, `s3://`, `gs://`, `az://`); cloud
//! credentials and endpoints come from the usual environment (`AWS_ACCESS_KEY_ID`,
//! `AWS_ENDPOINT`, `AWS_ALLOW_HTTP`, `GOOGLE_SERVICE_ACCOUNT`, `AZURE_STORAGE_ACCOUNT_NAME`, ...).
//! Keys are `/`-separated and relative to the root the store was opened at.
//!
//! ```
//! let dir = tempfile::tempdir().unwrap();
//! let store = sampo_store::Store::open_or_create(dir.path().to_str().unwrap()).unwrap();
//! store.put("a/b.txt", b"hi".to_vec()).unwrap();
//! assert_eq!(store.get("a/b.txt").unwrap(), b"hi");
//! assert_eq!(store.get_range("a/b.txt", 1, 1).unwrap(), b"i");
//! assert_eq!(store.list("a").unwrap(), vec!["a/b.txt".to_string()]);
//! ```
#![deny(missing_docs)]

use std::sync::Arc;
use std::time::Duration;

use futures::TryStreamExt;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, PutPayload};

/// A store operation that failed, naming the URL and key.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// The root could not be turned into a store.
    #[error("{url}: {message}")]
    Open {
        /// The root as given.
        url: String,
        /// Why.
        message: String,
    },
    /// A read, write or listing failed (after retries for writes).
    #[error("{url}/{key}: {message}")]
    Op {
        /// The root.
        url: String,
        /// The key.
        key: String,
        /// Why.
        message: String,
    },
    /// The key does not exist.
    #[error("{url}/{key}: not found")]
    NotFound {
        /// The root.
        url: String,
        /// The key.
        key: String,
    },
}

/// Blocking access to an object store rooted at a URL or path.
#[derive(Clone)]
pub struct Store {
    url: String,
    inner: Arc<dyn ObjectStore>,
    prefix: ObjectPath,
    runtime: Arc<tokio::runtime::Runtime>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Store({})", self.url)
    }
}

/// `true` for `scheme://...` roots.
pub fn is_url(root: &str) -> bool {
    root.contains("://")
}

impl Store {
    /// Opens a URL or an existing local folder.
    pub fn open(root: &str) -> Result<Self, StoreError> {
        Self::open_with(root, false)
    }

    /// Opens a URL or a local folder, creating the folder if missing (for writers).
    pub fn open_or_create(root: &str) -> Result<Self, StoreError> {
        Self::open_with(root, true)
    }

    fn open_with(root: &str, create: bool) -> Result<Self, StoreError> {
        let open_err = |message: String| StoreError::Open { url: root.to_string(), message };
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().map_err(|e| open_err(e.to_string()))?;
        let (inner, prefix): (Arc<dyn ObjectStore>, ObjectPath) = if is_url(root) && !root.starts_with("file://") {
            let url = url::Url::parse(root).map_err(|e| open_err(e.to_string()))?;
            let options: Vec<(String, String)> = std::env::vars()
                .filter(|(k, _)| k.starts_with("AWS_") || k.starts_with("GOOGLE_") || k.starts_with("AZURE_"))
                .map(|(k, v)| (k.to_ascii_lowercase(), v))
                .collect();
            let (store, prefix) = object_store::parse_url_opts(&url, options).map_err(|e| open_err(e.to_string()))?;
            (Arc::from(store), prefix)
        } else {
            let path = root.strip_prefix("file://").unwrap_or(root);
            if create {
                std::fs::create_dir_all(path).map_err(|e| open_err(e.to_string()))?;
            } else if !std::path::Path::new(path).is_dir() {
                return Err(open_err("no such folder".into()));
            }
            let fs = object_store::local::LocalFileSystem::new_with_prefix(path).map_err(|e| open_err(e.to_string()))?;
            (Arc::new(fs), ObjectPath::default())
        };
        Ok(Store { url: root.trim_end_matches('/').to_string(), inner, prefix, runtime: Arc::new(runtime) })
    }

    /// The root as given.
    pub fn url(&self) -> &str {
        &self.url
    }

    fn key(&self, key: &str) -> ObjectPath {
        let mut path = self.prefix.clone();
        for part in key.split('/').filter(|p| !p.is_empty()) {
            path = path.child(part);
        }
        path
    }

    fn op_err(&self, key: &str, e: object_store::Error) -> StoreError {
        match e {
            object_store::Error::NotFound { .. } => StoreError::NotFound { url: self.url.clone(), key: key.to_string() },
            e => StoreError::Op { url: self.url.clone(), key: key.to_string(), message: e.to_string() },
        }
    }

    /// The bytes of `key`.
    pub fn get(&self, key: &str) -> Result<Vec<u8>, StoreError> {
        let path = self.key(key);
        self.runtime.block_on(async { self.inner.get(&path).await?.bytes().await }).map(|b| b.to_vec()).map_err(|e| self.op_err(key, e))
    }

    /// The `len` bytes of `key` from byte `offset` (one ranged request on an object store).
    pub fn get_range(&self, key: &str, offset: u64, len: u64) -> Result<Vec<u8>, StoreError> {
        let path = self.key(key);
        self.runtime.block_on(self.inner.get_range(&path, offset..offset + len)).map(|b| b.to_vec()).map_err(|e| self.op_err(key, e))
    }

    /// Writes `key` (whole-object put: readers never see part of it), retrying transient
    /// failures three times with backoff.
    pub fn put(&self, key: &str, bytes: Vec<u8>) -> Result<(), StoreError> {
        let path = self.key(key);
        let payload = PutPayload::from(bytes);
        let mut delay = Duration::from_millis(200);
        for attempt in 0.. {
            match self.runtime.block_on(self.inner.put(&path, payload.clone())) {
                Ok(_) => return Ok(()),
                Err(e) if attempt < 3 => {
                    tracing::warn!("{}/{key}: {e}; retrying in {delay:?}", self.url);
                    std::thread::sleep(delay);
                    delay *= 2;
                }
                Err(e) => return Err(self.op_err(key, e)),
            }
        }
        unreachable!()
    }

    /// Deletes `key` (missing keys are fine).
    pub fn delete(&self, key: &str) -> Result<(), StoreError> {
        match self.runtime.block_on(self.inner.delete(&self.key(key))) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.op_err(key, e)),
        }
    }

    /// Every key under `prefix`, relative to the root, sorted.
    pub fn list(&self, prefix: &str) -> Result<Vec<String>, StoreError> {
        Ok(self.list_sized(prefix)?.into_iter().map(|(key, _)| key).collect())
    }

    /// Every key under `prefix` with its size in bytes, sorted by key. One listing call:
    /// the size lets a cached index tell a changed file from an unchanged one without
    /// reading it.
    pub fn list_sized(&self, prefix: &str) -> Result<Vec<(String, u64)>, StoreError> {
        let path = self.key(prefix);
        let root = self.prefix.as_ref().to_string();
        let mut keys: Vec<(String, u64)> = self
            .runtime
            .block_on(async { self.inner.list(Some(&path)).map_ok(|m| (m.location.to_string(), m.size)).try_collect::<Vec<_>>().await })
            .map_err(|e| self.op_err(prefix, e))?
            .into_iter()
            .map(|(k, size)| (k.strip_prefix(&root).unwrap_or(&k).trim_start_matches('/').to_string(), size))
            .collect();
        keys.sort();
        Ok(keys)
    }
}
