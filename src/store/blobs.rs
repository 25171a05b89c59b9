//! Where scan files live: a directory of this machine (the default, `DATA_DIR/scans`), or a
//! bucket of an object store (`s3://bucket/prefix`, any S3-compatible server, through the
//! `object_store` crate) that API nodes write and workers on any machine read. A scan row's
//! `path` is its location: a file path, or the object's `s3://` URL.
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::SystemTime;

use object_store::aws::{AmazonS3, AmazonS3Builder};
use object_store::path::Path as Key;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload, WriteMultipart};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::error::{Error, Result};

/// Parts of a multipart upload, and the ranges a worker fetches: S3 wants ≥ 5 MiB parts.
const CHUNK: usize = 16 << 20;
/// Parts in flight at once during an upload.
const PARALLEL_PARTS: usize = 4;
/// A worker's cache of fetched scans is trimmed, oldest first, to this size.
const CACHE_BYTES: u64 = 20 << 30;

/// The scan store.
#[derive(Clone, Debug)]
pub enum Blobs {
    /// Files under this directory.
    Dir(PathBuf),
    /// Objects under `prefix` of a bucket; fetched copies in `cache`.
    Bucket {
        /// The bucket's client.
        store: Arc<AmazonS3>,
        /// `s3://bucket/prefix`, the start of every location.
        url: String,
        /// The keys' common start, without slashes at its ends.
        prefix: String,
        /// Where this process keeps fetched copies (`DATA_DIR/cache`).
        cache: PathBuf,
    },
}

impl Blobs {
    /// The store `spec` names (`s3://bucket/prefix`, or a directory), else `DATA_DIR/scans`.
    /// Credentials, region and endpoint of a bucket come from the usual `AWS_*` variables
    /// (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`, `AWS_ENDPOINT` for an
    /// S3-compatible server, `AWS_ALLOW_HTTP=true` for one without TLS).
    pub fn open(spec: Option<&str>, data_dir: &Path) -> Result<Blobs> {
        let Some(spec) = spec.filter(|s| !s.is_empty()) else {
            return Ok(Blobs::Dir(data_dir.join("scans")));
        };
        let Some(rest) = spec.strip_prefix("s3://") else {
            if spec.contains("://") {
                return Err(Error::invalid(format!(
                    "store {spec:?}: give s3://bucket/prefix or a directory"
                )));
            }
            return Ok(Blobs::Dir(PathBuf::from(spec)));
        };
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(Error::invalid(format!("store {spec:?}: no bucket named")));
        }
        crate::client::init_tls();
        let store = AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            .build()
            .map_err(|e| Error::invalid(format!("store {spec:?}: {e}")))?;
        let prefix = prefix.trim_matches('/').to_string();
        Ok(Blobs::Bucket {
            store: Arc::new(store),
            url: format!("s3://{bucket}/{prefix}")
                .trim_end_matches('/')
                .to_string(),
            prefix,
            cache: data_dir.join("cache"),
        })
    }

    /// Stores the file `src` as `name` (`PLOT/SHA.EXT`) and returns its location; `src` is
    /// gone afterwards (moved, or uploaded and removed). Large files go up in parts.
    pub async fn put_file(&self, src: &Path, name: &str) -> Result<String> {
        match self {
            Blobs::Dir(root) => {
                let dest = root.join(name);
                if let Some(dir) = dest.parent() {
                    tokio::fs::create_dir_all(dir).await?;
                }
                tokio::fs::rename(src, &dest).await?;
                Ok(dest.to_string_lossy().into_owned())
            }
            Blobs::Bucket {
                store, url, prefix, ..
            } => {
                let key = key(prefix, name);
                upload(store.as_ref(), src, &key).await?;
                let _ = tokio::fs::remove_file(src).await;
                Ok(format!("{url}/{name}"))
            }
        }
    }

    /// Removes what `location` holds (a scan whose record could not be written).
    pub async fn remove(&self, location: &str) {
        let gone = match self.key_of(location) {
            Some((store, key)) => store.delete(&key).await.map_err(|e| e.to_string()),
            None => tokio::fs::remove_file(location)
                .await
                .map_err(|e| e.to_string()),
        };
        if let Err(e) = gone {
            tracing::warn!(location, error = %e, "could not remove a stored scan");
        }
    }

    /// A file on this machine with the bytes at `location`: the path itself, or this worker's
    /// cached copy, fetched by range requests when missing.
    pub async fn local(&self, location: &str) -> Result<PathBuf> {
        let Some((store, key)) = self.key_of(location) else {
            if location.contains("://") {
                return Err(Error::invalid(format!(
                    "scan at {location}: this process has no store for it (--store)"
                )));
            }
            return Ok(PathBuf::from(location));
        };
        let Blobs::Bucket { cache, .. } = self else {
            return Err(Error::internal("a bucket location without a bucket"));
        };
        let name = key.filename().unwrap_or("scan");
        let dest = cache.join(name);
        let size = store
            .head(&key)
            .await
            .map_err(|e| Error::from(std::io::Error::other(format!("{location}: {e}"))))?
            .size;
        if tokio::fs::metadata(&dest)
            .await
            .is_ok_and(|m| m.len() == size)
        {
            return Ok(dest);
        }
        tokio::fs::create_dir_all(cache).await?;
        fetch(store, &key, size, &dest).await?;
        trim_cache(cache, &dest, CACHE_BYTES);
        Ok(dest)
    }

    /// Whether locations are objects of a bucket that every node reaches (else files of this
    /// machine).
    pub fn is_bucket(&self) -> bool {
        matches!(self, Blobs::Bucket { .. })
    }

    /// The locations of the bucket's objects named `dir/…` (one level), in name order; none
    /// for a directory store.
    pub async fn list(&self, dir: &str) -> Result<Vec<String>> {
        let Blobs::Bucket {
            store, url, prefix, ..
        } = self
        else {
            return Ok(Vec::new());
        };
        let listed = store
            .list_with_delimiter(Some(&key(prefix, dir)))
            .await
            .map_err(|e| Error::from(std::io::Error::other(format!("{url}/{dir}: {e}"))))?;
        let mut names: Vec<String> = listed
            .objects
            .iter()
            .filter_map(|o| o.location.filename().map(|f| format!("{url}/{dir}/{f}")))
            .collect();
        names.sort();
        Ok(names)
    }

    /// Appends the bytes at `location` (an object of the bucket) to the open file `out`.
    pub async fn append_to(&self, location: &str, out: &mut tokio::fs::File) -> Result<()> {
        let Some((store, key)) = self.key_of(location) else {
            return Err(Error::internal(format!("{location} is not in the bucket")));
        };
        let fail =
            |e: object_store::Error| Error::from(std::io::Error::other(format!("{key}: {e}")));
        let size = store.head(&key).await.map_err(fail)?.size;
        let mut at = 0u64;
        while at < size {
            let end = (at + CHUNK as u64).min(size);
            out.write_all(&store.get_range(&key, at..end).await.map_err(fail)?)
                .await?;
            at = end;
        }
        Ok(())
    }

    /// The bucket and key behind a location of this store.
    fn key_of(&self, location: &str) -> Option<(&AmazonS3, Key)> {
        let Blobs::Bucket {
            store, url, prefix, ..
        } = self
        else {
            return None;
        };
        let name = location.strip_prefix(url.as_str())?.trim_start_matches('/');
        Some((store.as_ref(), key(prefix, name)))
    }
}

/// The object key of `name` under `prefix` (which may be empty).
fn key(prefix: &str, name: &str) -> Key {
    Key::from(format!("{prefix}/{name}").trim_start_matches('/'))
}

/// Sends `src` to `key`: one request for a small file, parts of [`CHUNK`] otherwise.
async fn upload(store: &AmazonS3, src: &Path, key: &Key) -> Result<()> {
    let fail = |e: object_store::Error| Error::from(std::io::Error::other(format!("{key}: {e}")));
    let len = tokio::fs::metadata(src).await?.len();
    if len <= CHUNK as u64 {
        let bytes = tokio::fs::read(src).await?;
        store
            .put(key, PutPayload::from(bytes))
            .await
            .map_err(fail)?;
        return Ok(());
    }
    let mut parts =
        WriteMultipart::new_with_chunk_size(store.put_multipart(key).await.map_err(fail)?, CHUNK);
    let mut file = tokio::fs::File::open(src).await?;
    let mut buf = vec![0u8; CHUNK];
    loop {
        let n = read_full(&mut file, &mut buf).await?;
        if n == 0 {
            break;
        }
        parts
            .wait_for_capacity(PARALLEL_PARTS)
            .await
            .map_err(fail)?;
        parts.write(&buf[..n]);
    }
    parts.finish().await.map_err(fail)?;
    Ok(())
}

/// Reads until `buf` is full or the file ends.
async fn read_full(file: &mut tokio::fs::File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match file.read(&mut buf[n..]).await? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

/// Writes the object to `dest` by ranges, through a temp file renamed when complete, so a cut
/// fetch never leaves a short file that looks cached.
async fn fetch(store: &AmazonS3, key: &Key, size: u64, dest: &Path) -> Result<()> {
    let tmp = dest.with_extension(format!("part-{}", uuid::Uuid::new_v4().simple()));
    let mut out = tokio::fs::File::create(&tmp).await?;
    let mut at = 0u64;
    while at < size {
        let end = (at + CHUNK as u64).min(size);
        let bytes = match store.get_range(key, at..end).await {
            Ok(b) => b,
            Err(e) => {
                let _ = tokio::fs::remove_file(&tmp).await;
                return Err(Error::from(std::io::Error::other(format!("{key}: {e}"))));
            }
        };
        out.write_all(&bytes).await?;
        at = end;
    }
    out.sync_all().await?;
    tokio::fs::rename(&tmp, dest).await?;
    Ok(())
}

/// Deletes the least recently fetched files of `cache` until it holds at most `cap` bytes;
/// `keep` (the file a job is about to read) stays.
fn trim_cache(cache: &Path, keep: &Path, cap: u64) {
    let Ok(entries) = std::fs::read_dir(cache) else {
        return;
    };
    let mut files: Vec<(SystemTime, u64, PathBuf)> = entries
        .flatten()
        .filter_map(|e| {
            let m = e.metadata().ok()?;
            Some((m.modified().ok()?, m.len(), e.path()))
        })
        .filter(|(_, _, p)| p != keep)
        .collect();
    let mut total: u64 =
        files.iter().map(|f| f.1).sum::<u64>() + std::fs::metadata(keep).map_or(0, |m| m.len());
    files.sort();
    for (_, len, path) in files {
        if total <= cap {
            break;
        }
        if std::fs::remove_file(&path).is_ok() {
            total -= len;
        }
    }
}
