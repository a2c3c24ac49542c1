//! Files from the Hugging Face hub, through `hf-hub` and its standard cache.
//!
//! The cache layout is the one Python's `huggingface_hub` writes:
//! `<cache>/models--<org>--<name>/refs/<revision>` holds a commit hash and
//! `snapshots/<hash>/<file>` the file. A cached file is used without any network access; with
//! `offline` (the caller maps `HF_HUB_OFFLINE=1` to it: `hf-hub` itself does not read that
//! variable) a file that is not cached is an error naming the repo, the revision and the file.
//! Otherwise `hf-hub` downloads it from `endpoint` into the cache, with a progress bar.
//! Nothing here reads environment variables; `gr1` builds [`HubOptions`] from them.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// Where the cache is and whether the network may be used.
#[derive(Debug, Clone)]
pub struct HubOptions {
    /// The hub cache folder (`$HF_HUB_CACHE`, or `$HF_HOME/hub`, or `~/.cache/huggingface/hub`).
    pub cache_dir: PathBuf,
    /// The hub URL (`$HF_ENDPOINT`, default `https://huggingface.co`).
    pub endpoint: Option<String>,
    /// Never download (`HF_HUB_OFFLINE=1`).
    pub offline: bool,
    /// Access token (`$HF_TOKEN`).
    pub token: Option<String>,
    /// Show a progress bar while downloading.
    pub progress: bool,
}

/// A file of a hub repo.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HubFile {
    /// `org/name`.
    pub repo: String,
    /// Branch, tag, `refs/pr/N` or commit hash.
    pub revision: String,
    /// Path inside the repo.
    pub file: String,
}

impl std::fmt::Display for HubFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}@{}:{}", self.repo, self.revision, self.file)
    }
}

fn hub_error(file: &HubFile, message: String) -> Error {
    Error::Format {
        path: PathBuf::from(format!("hf://{}", file)),
        message,
    }
}

/// The hub client of `opts` (cache, progress bar, token, endpoint).
fn client(opts: &HubOptions) -> std::result::Result<hf_hub::api::sync::Api, String> {
    let mut builder = hf_hub::api::sync::ApiBuilder::new()
        .with_cache_dir(opts.cache_dir.clone())
        .with_progress(opts.progress)
        .with_token(opts.token.clone());
    if let Some(endpoint) = &opts.endpoint {
        builder = builder.with_endpoint(endpoint.clone());
    }
    builder
        .build()
        .map_err(|e| format!("cannot set up the hub client: {e}"))
}

/// The cached copy of `file`, if there is one.
pub fn cached(file: &HubFile, opts: &HubOptions) -> Option<PathBuf> {
    let repo_dir = opts
        .cache_dir
        .join(format!("models--{}", file.repo.replace('/', "--")));
    let snapshot = |hash: &str| -> Option<PathBuf> {
        let p = repo_dir
            .join("snapshots")
            .join(hash.trim())
            .join(&file.file);
        p.exists().then_some(p)
    };
    if let Ok(hash) = std::fs::read_to_string(repo_dir.join("refs").join(&file.revision)) {
        if let Some(p) = snapshot(&hash) {
            return Some(p);
        }
    }
    // A commit hash given as the revision names the snapshot folder directly.
    snapshot(&file.revision)
}

/// The local path of `file`: from the cache, or downloaded into it unless offline.
pub fn fetch(file: &HubFile, opts: &HubOptions) -> Result<PathBuf> {
    if let Some(p) = cached(file, opts) {
        return Ok(p);
    }
    if opts.offline {
        return Err(hub_error(
            file,
            format!(
                "not in the hub cache {} and HF_HUB_OFFLINE is set, so it cannot be downloaded; \
                 fetch it on a connected machine (`huggingface-cli download {} {} --revision {}`) \
                 and copy the cache folder, or pass a local file",
                opts.cache_dir.display(),
                file.repo,
                file.file,
                file.revision
            ),
        ));
    }
    let api = client(opts).map_err(|e| hub_error(file, e))?;
    let repo = hf_hub::Repo::with_revision(
        file.repo.clone(),
        hf_hub::RepoType::Model,
        file.revision.clone(),
    );
    api.repo(repo).get(&file.file).map_err(|e| {
        hub_error(
            file,
            format!(
                "download from {} failed: {e} (offline machines: set HF_HUB_OFFLINE=1 and fill the cache {})",
                opts.endpoint.as_deref().unwrap_or("https://huggingface.co"),
                opts.cache_dir.display()
            ),
        )
    })
}

/// The first of `files` that is cached, or else the first that can be downloaded. The error
/// lists what was tried.
pub fn fetch_any(
    repo: &str,
    revision: &str,
    files: &[&str],
    opts: &HubOptions,
) -> Result<(HubFile, PathBuf)> {
    let candidates: Vec<HubFile> = files
        .iter()
        .map(|f| HubFile {
            repo: repo.to_string(),
            revision: revision.to_string(),
            file: f.to_string(),
        })
        .collect();
    for c in &candidates {
        if let Some(p) = cached(c, opts) {
            return Ok((c.clone(), p));
        }
    }
    let mut errors = Vec::new();
    for c in candidates {
        match fetch(&c, opts) {
            Ok(p) => return Ok((c, p)),
            Err(e) => errors.push(e.to_string()),
        }
    }
    Err(Error::Format {
        path: PathBuf::from(format!("hf://{repo}@{revision}")),
        message: format!(
            "none of [{}] could be had: {}",
            files.join(", "),
            errors.join("; ")
        ),
    })
}

/// Creates a cache entry for tests and air-gapped sites: `refs/<revision>` = `hash` and
/// `snapshots/<hash>/<file>` = `bytes` (a plain file; Python's cache uses a symlink to a blob).
pub fn write_cache_entry(
    cache_dir: &Path,
    repo: &str,
    revision: &str,
    hash: &str,
    file: &str,
    bytes: &[u8],
) -> std::io::Result<PathBuf> {
    let repo_dir = cache_dir.join(format!("models--{}", repo.replace('/', "--")));
    let ref_path = repo_dir.join("refs").join(revision);
    std::fs::create_dir_all(ref_path.parent().expect("refs folder"))?;
    std::fs::write(&ref_path, hash)?;
    let p = repo_dir.join("snapshots").join(hash).join(file);
    std::fs::create_dir_all(p.parent().expect("snapshot folder"))?;
    std::fs::write(&p, bytes)?;
    Ok(p)
}

/// The snapshot folder of dataset `repo` at `revision` in the cache, if it holds one that has
/// `marker` (a file every complete snapshot has, such as `meta/info.json`).
pub fn cached_dataset(
    repo: &str,
    revision: &str,
    marker: &str,
    opts: &HubOptions,
) -> Option<PathBuf> {
    let repo_dir = opts
        .cache_dir
        .join(format!("datasets--{}", repo.replace('/', "--")));
    let snapshot = |hash: &str| -> Option<PathBuf> {
        let p = repo_dir.join("snapshots").join(hash.trim());
        p.join(marker).exists().then_some(p)
    };
    std::fs::read_to_string(repo_dir.join("refs").join(revision))
        .ok()
        .and_then(|h| snapshot(&h))
        .or_else(|| snapshot(revision))
}

/// The local folder of dataset `repo` at `revision` (a hub snapshot: every file of the repo):
/// from the cache, or downloaded into it file by file unless offline. `marker` is a file that
/// a complete snapshot holds.
pub fn fetch_dataset(
    repo: &str,
    revision: &str,
    marker: &str,
    opts: &HubOptions,
) -> Result<PathBuf> {
    let what = HubFile {
        repo: repo.to_string(),
        revision: revision.to_string(),
        file: marker.to_string(),
    };
    if let Some(p) = cached_dataset(repo, revision, marker, opts) {
        return Ok(p);
    }
    if opts.offline {
        return Err(hub_error(
            &what,
            format!(
                "dataset {repo}@{revision} is not in the hub cache {} and HF_HUB_OFFLINE is set, \
                 so it cannot be downloaded; fetch it on a connected machine \
                 (`huggingface-cli download --repo-type dataset {repo} --revision {revision}`) \
                 and copy the cache folder, or pass the local folder",
                opts.cache_dir.display()
            ),
        ));
    }
    let api = client(opts).map_err(|e| hub_error(&what, e))?;
    let api = api.repo(hf_hub::Repo::with_revision(
        repo.to_string(),
        hf_hub::RepoType::Dataset,
        revision.to_string(),
    ));
    let endpoint = opts.endpoint.as_deref().unwrap_or("https://huggingface.co");
    let info = api.info().map_err(|e| {
        hub_error(
            &what,
            format!("cannot list the dataset's files at {endpoint}: {e}"),
        )
    })?;
    let mut root = None;
    for s in &info.siblings {
        let local = api.get(&s.rfilename).map_err(|e| {
            hub_error(
                &what,
                format!("download of {} from {endpoint} failed: {e}", s.rfilename),
            )
        })?;
        // snapshots/<commit>/<rfilename>: the snapshot folder is what is left of the path.
        let depth = Path::new(&s.rfilename).components().count();
        root = local.ancestors().nth(depth).map(Path::to_path_buf);
    }
    root.filter(|r| r.join(marker).exists())
        .ok_or_else(|| hub_error(&what, format!("the dataset has no {marker} after download")))
}

/// Creates a dataset cache entry for tests and air-gapped sites: `refs/<revision>` = `hash`,
/// and `snapshots/<hash>/` a copy of the folder `from`.
pub fn write_dataset_cache_entry(
    cache_dir: &Path,
    repo: &str,
    revision: &str,
    hash: &str,
    from: &Path,
) -> std::io::Result<PathBuf> {
    let repo_dir = cache_dir.join(format!("datasets--{}", repo.replace('/', "--")));
    let ref_path = repo_dir.join("refs").join(revision);
    std::fs::create_dir_all(ref_path.parent().expect("refs folder"))?;
    std::fs::write(&ref_path, hash)?;
    let root = repo_dir.join("snapshots").join(hash);
    fn copy(from: &Path, to: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(to)?;
        for e in std::fs::read_dir(from)? {
            let e = e?;
            let dst = to.join(e.file_name());
            if e.file_type()?.is_dir() {
                copy(&e.path(), &dst)?;
            } else {
                std::fs::copy(e.path(), dst)?;
            }
        }
        Ok(())
    }
    copy(from, &root)?;
    Ok(root)
}
