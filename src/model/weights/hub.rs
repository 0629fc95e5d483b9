//! Where weights come from: a local path, the Hugging Face cache, or the hub (fetched once,
//! into the cache). Offline (`HF_HUB_OFFLINE=1`) and not cached is an error that says
//! exactly what to download and where to put it.

use hf_hub::api::sync::ApiBuilder;
use hf_hub::{Cache, Repo, RepoType};
use std::path::{Path, PathBuf};

/// The published decoder: `aomsg-s-4.pth` in the Hugging Face dataset `ai4ce/MSG`.
pub const DEFAULT_AOMSG: &str = "hf://datasets/ai4ce/MSG/chkpt/aomsg-s-4.pth";
/// The backbone the published decoder was trained on.
pub const DEFAULT_DINOV2: &str = "facebook/dinov2-base";
/// The paper's detector, at the revision whose `model.safetensors` digest the manifest
/// records (`weights/manifest.json`, entry `grounding-dino-tiny`).
pub const DEFAULT_DETECTOR: &str = "IDEA-Research/grounding-dino-tiny@a2bb814dd30d776dcf7e30523b00659f4f141c71";

#[derive(Debug, thiserror::Error)]
pub enum HubError {
    #[error("{spec:?} is neither an existing local path nor a Hugging Face id ({expected})")]
    BadSpec { spec: String, expected: &'static str },
    #[error("offline and {repo}/{file} is not in the Hugging Face cache at {cache}. Download it (e.g. `huggingface-cli download {cli}`) or pass a local path: {hint}")]
    NotCached { repo: String, file: String, cache: PathBuf, cli: String, hint: String },
    #[error("downloading {repo}/{file} failed: {msg}. Check network access, or download it yourself and pass a local path: {hint}")]
    Download { repo: String, file: String, msg: String, hint: String },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RepoKind {
    Model,
    Dataset,
}

impl From<RepoKind> for RepoType {
    fn from(k: RepoKind) -> Self {
        match k {
            RepoKind::Model => RepoType::Model,
            RepoKind::Dataset => RepoType::Dataset,
        }
    }
}

/// A file in a Hugging Face repository.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HubFile {
    pub repo: String,
    pub repo_type: RepoKind,
    pub revision: String,
    pub path: String,
}

fn is_offline() -> bool {
    std::env::var("HF_HUB_OFFLINE").is_ok_and(|v| !v.is_empty() && v != "0")
}

/// Parses `[hf://][datasets/]owner/name[@rev]/path/in/repo`.
pub fn parse_hub_file(spec: &str) -> Option<HubFile> {
    let rest = spec.strip_prefix("hf://").unwrap_or(spec);
    let (repo_type, rest) = match rest.strip_prefix("datasets/") {
        Some(r) => (RepoKind::Dataset, r),
        None => (RepoKind::Model, rest.strip_prefix("models/").unwrap_or(rest)),
    };
    let mut parts = rest.splitn(3, '/');
    let (owner, name, path) = (parts.next()?, parts.next()?, parts.next()?);
    let (name, revision) = name.split_once('@').unwrap_or((name, "main"));
    if owner.is_empty() || name.is_empty() || path.is_empty() {
        return None;
    }
    Some(HubFile { repo: format!("{owner}/{name}"), repo_type, revision: revision.to_string(), path: path.to_string() })
}

fn cli_args(f: &HubFile) -> String {
    let kind = if f.repo_type == RepoKind::Dataset { " --repo-type dataset" } else { "" };
    format!("{}{kind} {}", f.repo, f.path)
}

/// Returns the local path of a hub file, from the cache or downloaded into it.
pub fn fetch(file: &HubFile, hint: &str) -> Result<PathBuf, HubError> {
    let repo = Repo::with_revision(file.repo.clone(), file.repo_type.into(), file.revision.clone());
    let cache = Cache::from_env();
    if let Some(p) = cache.repo(repo.clone()).get(&file.path) {
        return Ok(p);
    }
    if is_offline() {
        return Err(HubError::NotCached {
            repo: file.repo.clone(),
            file: file.path.clone(),
            cache: cache.path().clone(),
            cli: cli_args(file),
            hint: hint.to_string(),
        });
    }
    tracing::info!(repo = %file.repo, file = %file.path, "downloading from the Hugging Face hub (once; cached afterwards)");
    let started = std::time::Instant::now();
    let download_err = |msg: String| HubError::Download {
        repo: file.repo.clone(),
        file: file.path.clone(),
        msg,
        hint: hint.to_string(),
    };
    let api = ApiBuilder::from_env().with_progress(false).build().map_err(|e| download_err(e.to_string()))?;
    let path = api.repo(repo).get(&file.path).map_err(|e| download_err(e.to_string()))?;
    tracing::info!(repo = %file.repo, file = %file.path, elapsed_s = started.elapsed().as_secs_f64(), "downloaded");
    Ok(path)
}

/// The AoMSG checkpoint: a local file, or a hub file spec (see [`parse_hub_file`]).
pub fn resolve_aomsg(spec: &str) -> Result<PathBuf, HubError> {
    let local = Path::new(spec);
    if local.is_file() {
        return Ok(local.to_path_buf());
    }
    let file = parse_hub_file(spec).filter(|_| !spec.starts_with('.') && !spec.starts_with('/')).ok_or_else(|| {
        HubError::BadSpec { spec: spec.into(), expected: "e.g. hf://datasets/ai4ce/MSG/chkpt/aomsg-s-4.pth" }
    })?;
    fetch(&file, "--aomsg path/to/aomsg-s-4.pth")
}

/// A model folder in Hugging Face layout: a local folder, or a hub model id
/// (`owner/name[@rev]`) whose `files` are fetched into one snapshot folder of the cache.
fn resolve_model_dir(spec: &str, files: &[&str], expected: &'static str, hint: &str) -> Result<PathBuf, HubError> {
    let local = Path::new(spec);
    if local.is_dir() {
        return Ok(local.to_path_buf());
    }
    let bad = || HubError::BadSpec { spec: spec.into(), expected };
    if spec.starts_with('.') || spec.starts_with('/') {
        return Err(bad());
    }
    let id = spec.strip_prefix("hf://").unwrap_or(spec);
    let first = parse_hub_file(&format!("{id}/{}", files[0])).ok_or_else(bad)?;
    let mut dir = None;
    for file in files {
        let path = fetch(&HubFile { path: file.to_string(), ..first.clone() }, hint)?;
        // Every file of one revision lands in the same snapshot folder of the cache.
        dir.get_or_insert_with(|| path.parent().map(Path::to_path_buf).unwrap_or_default());
    }
    Ok(dir.unwrap_or_default())
}

/// The DINOv2 folder (config.json + model.safetensors): a local folder, or a hub model id
/// like `facebook/dinov2-base[@rev]`.
pub fn resolve_dinov2(spec: &str) -> Result<PathBuf, HubError> {
    resolve_model_dir(
        spec,
        &["config.json", "model.safetensors"],
        "a folder with config.json + model.safetensors, or e.g. facebook/dinov2-base",
        "--dinov2 path/to/folder-with-config.json-and-model.safetensors",
    )
}

/// The GroundingDINO folder (config.json + model.safetensors + tokenizer.json): a local
/// folder, or a hub model id like [`DEFAULT_DETECTOR`] (pinned revision).
pub fn resolve_detector(spec: &str) -> Result<PathBuf, HubError> {
    resolve_model_dir(
        spec,
        &["config.json", "tokenizer.json", "model.safetensors"],
        "a folder with config.json + model.safetensors + tokenizer.json, or e.g. IDEA-Research/grounding-dino-tiny",
        "--detector path/to/grounding-dino-folder",
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_detector_is_pinned_to_the_manifest_revision() {
        let f = parse_hub_file(&format!("{DEFAULT_DETECTOR}/model.safetensors")).unwrap();
        let entry = crate::model::weights::Manifest::published().by_name("grounding-dino-tiny").unwrap();
        assert_eq!((f.repo.as_str(), Some(f.revision.as_str())), (entry.repo.as_str(), entry.revision.as_deref()));
        assert_eq!(f.path, entry.path);
    }

    #[test]
    fn parses_hub_specs() {
        let f = parse_hub_file(DEFAULT_AOMSG).unwrap();
        assert_eq!(
            (f.repo.as_str(), f.repo_type, f.path.as_str(), f.revision.as_str()),
            ("ai4ce/MSG", RepoKind::Dataset, "chkpt/aomsg-s-4.pth", "main")
        );
        let m = parse_hub_file("facebook/dinov2-base@abc/config.json").unwrap();
        assert_eq!(
            (m.repo.as_str(), m.repo_type, m.revision.as_str()),
            ("facebook/dinov2-base", RepoKind::Model, "abc")
        );
        assert!(parse_hub_file("justonepart").is_none());
    }

    #[test]
    fn missing_local_paths_are_bad_specs() {
        assert!(matches!(resolve_aomsg("./does/not/exist.pth"), Err(HubError::BadSpec { .. })));
        assert!(matches!(resolve_dinov2("/does/not/exist"), Err(HubError::BadSpec { .. })));
    }

    #[test]
    fn offline_and_uncached_says_what_to_download() {
        let dir = tempfile::tempdir().unwrap();
        // Only this test reads these variables in this process.
        std::env::set_var("HF_HOME", dir.path());
        std::env::set_var("HF_HUB_OFFLINE", "1");
        let err = resolve_aomsg(DEFAULT_AOMSG).unwrap_err().to_string();
        assert!(err.contains("ai4ce/MSG/chkpt/aomsg-s-4.pth") && err.contains("--repo-type dataset"), "{err}");
    }
}
