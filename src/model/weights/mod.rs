//! Finding, verifying and loading weights: `.safetensors` (memory-mapped), the published
//! nested `.pth` checkpoint (read directly, see `weights/pth.rs`), and DINOv2 from a Hugging Face
//! layout folder. Every failure is a typed error naming the file and what is wrong; a
//! checkpoint is checked against the full list of tensors the model needs, so all missing
//! or mis-shaped tensors are reported at once.

pub mod hub;
pub mod pth;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::SystemTime;

use super::aomsg::{self, Aomsg, AomsgConfig};
use super::dinov2::{self, Dinov2, Dinov2Config};
use super::kernels::gemm::Numerics;

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a valid safetensors file: {msg}")]
    Safetensors { path: PathBuf, msg: String },
    #[error("{path}: {source}")]
    /// Boxed: a `PthError` names file, entry and key path, which would make every
    /// `Result` of this module that large.
    Pth { path: PathBuf, source: Box<pth::PthError> },
    #[error("{path}: unsupported weights format (expected .safetensors or a PyTorch .pth/.pt/.bin)")]
    UnknownFormat { path: PathBuf },
    #[error("{path}: bad config: {msg}")]
    Config { path: PathBuf, msg: String },
    #[error("{path}: checkpoint does not fit the model: {}", describe_mismatch(.missing, .misshaped))]
    Mismatch { path: PathBuf, missing: Vec<String>, misshaped: Vec<Misshaped> },
    #[error("{path}: sha256 {actual} differs from the published {expected} ({name}): the file is corrupt or not the published one")]
    Checksum { path: PathBuf, name: String, expected: String, actual: String },
    #[error("{path}: size {actual} differs from the published {expected} bytes ({name}): truncated or not the published file")]
    Size { path: PathBuf, name: String, expected: u64, actual: u64 },
    #[error("{path}: building the model failed: {msg}")]
    Model { path: PathBuf, msg: String },
}

#[derive(Clone, Debug, PartialEq)]
pub struct Misshaped {
    pub name: String,
    pub expected: Vec<usize>,
    pub found: Vec<usize>,
}

fn describe_mismatch(missing: &[String], misshaped: &[Misshaped]) -> String {
    let mut parts = Vec::new();
    if !missing.is_empty() {
        parts.push(format!("missing tensors: {}", missing.join(", ")));
    }
    if !misshaped.is_empty() {
        let m: Vec<String> = misshaped
            .iter()
            .map(|m| format!("{} has shape {:?}, expected {:?}", m.name, m.found, m.expected))
            .collect();
        parts.push(format!("wrong shapes: {}", m.join("; ")));
    }
    parts.join("; ")
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> WeightsError + '_ {
    move |source| WeightsError::Io { path: path.to_path_buf(), source }
}

/// One published file of `weights/manifest.json`.
#[derive(Clone, Debug, serde::Deserialize)]
pub struct ManifestEntry {
    pub name: String,
    pub repo: String,
    pub repo_type: String,
    pub path: String,
    /// The pinned hub revision, where the manifest pins one.
    #[serde(default)]
    pub revision: Option<String>,
    pub size: Option<u64>,
    pub sha256: String,
}

#[derive(Clone, Debug, serde::Deserialize)]
pub struct Manifest {
    pub files: Vec<ManifestEntry>,
}

impl Manifest {
    /// The manifest compiled into the binary.
    pub fn published() -> &'static Manifest {
        static M: std::sync::OnceLock<Manifest> = std::sync::OnceLock::new();
        M.get_or_init(|| {
            serde_json::from_str(include_str!("../../../weights/manifest.json"))
                .expect("weights/manifest.json is valid")
        })
    }

    pub fn by_name(&self, name: &str) -> Option<&ManifestEntry> {
        self.files.iter().find(|e| e.name == name)
    }

    /// The entry a local file is a copy of: same file name, and either the published size
    /// or a path inside that repository's Hugging Face cache folder.
    pub fn entry_for(&self, path: &Path) -> Option<&ManifestEntry> {
        let file_name = path.file_name()?.to_str()?;
        let size = std::fs::metadata(path).ok()?.len();
        let shown = path.to_string_lossy();
        self.files.iter().find(|e| {
            let published_name = e.path.rsplit('/').next().unwrap_or(&e.path);
            let cache_folder = format!("{}s--{}", e.repo_type, e.repo.replace('/', "--"));
            published_name == file_name && (e.size == Some(size) || shown.contains(&cache_folder))
        })
    }
}

pub fn sha256_file(path: &Path) -> Result<String, WeightsError> {
    let mut f = std::fs::File::open(path).map_err(io_err(path))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(io_err(path))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hex::encode(hasher.finalize()))
}

/// The digest of a set of model files, labelled by role (e.g. `dinov2`, `aomsg`): files of
/// the same content give the same digest wherever they are.
pub fn weights_digest(files: &[(&str, &Path)]) -> Result<String, WeightsError> {
    let mut hasher = Sha256::new();
    for (role, path) in files {
        hasher.update(format!("{role} {}\n", file_digest(path)?));
    }
    Ok(hex::encode(hasher.finalize()))
}

/// SHA-256 of a file, remembered by path, size and modification time: the published
/// files are already hashed once when they are verified, and a second full read of a
/// 350 MB file at start would cost a second.
pub fn file_digest(path: &Path) -> Result<String, WeightsError> {
    type Key = (PathBuf, u64, Option<SystemTime>);
    static CACHE: Mutex<Option<HashMap<Key, String>>> = Mutex::new(None);
    let meta = std::fs::metadata(path).map_err(|e| WeightsError::Io { path: path.into(), source: e })?;
    let key = (path.to_path_buf(), meta.len(), meta.modified().ok());
    if let Some(d) = CACHE.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert_with(HashMap::new).get(&key) {
        return Ok(d.clone());
    }
    let digest = sha256_file(path)?;
    CACHE.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert_with(HashMap::new).insert(key, digest.clone());
    Ok(digest)
}

/// Verifies `path` against its manifest entry when it is a published file.
pub fn verify_if_published(path: &Path) -> Result<(), WeightsError> {
    let Some(entry) = Manifest::published().entry_for(path) else { return Ok(()) };
    let actual_size = std::fs::metadata(path).map_err(io_err(path))?.len();
    if let Some(expected) = entry.size {
        if expected != actual_size {
            return Err(WeightsError::Size {
                path: path.into(),
                name: entry.name.clone(),
                expected,
                actual: actual_size,
            });
        }
    }
    let started = std::time::Instant::now();
    let actual = file_digest(path)?;
    tracing::info!(file = %path.display(), name = %entry.name, elapsed_ms = started.elapsed().as_millis() as u64, "verified sha256");
    if actual != entry.sha256 {
        return Err(WeightsError::Checksum {
            path: path.into(),
            name: entry.name.clone(),
            expected: entry.sha256.clone(),
            actual,
        });
    }
    Ok(())
}

/// Tensors by name, as loaded from a file.
pub type TensorMap = HashMap<String, Tensor>;

fn safetensors_dtype(path: &Path, d: safetensors::Dtype) -> Result<DType, WeightsError> {
    use safetensors::Dtype as S;
    Ok(match d {
        S::F32 => DType::F32,
        S::F16 => DType::F16,
        S::BF16 => DType::BF16,
        S::F64 => DType::F64,
        S::I64 => DType::I64,
        S::U8 => DType::U8,
        S::U32 => DType::U32,
        other => {
            return Err(WeightsError::Safetensors { path: path.into(), msg: format!("unsupported dtype {other:?}") })
        }
    })
}

/// Loads every tensor of a `.safetensors` file through a memory map. The header and every
/// data offset are validated by the `safetensors` crate before any tensor is read.
pub fn load_safetensors(path: &Path, device: &Device) -> Result<TensorMap, WeightsError> {
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    // SAFETY: the map is read-only and dropped before return; a file changed underneath
    // us while loading can give wrong values but not unsafety in the parser, which checks
    // all offsets against the map length.
    let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(io_err(path))?;
    let st = safetensors::SafeTensors::deserialize(&mmap)
        .map_err(|e| WeightsError::Safetensors { path: path.into(), msg: e.to_string() })?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let dtype = safetensors_dtype(path, view.dtype())?;
        let t = Tensor::from_raw_buffer(view.data(), dtype, view.shape(), device)
            .map_err(|e| WeightsError::Safetensors { path: path.into(), msg: format!("{name}: {e}") })?;
        out.insert(name, t);
    }
    Ok(out)
}

fn raw_to_tensor(path: &Path, name: &str, raw: pth::RawTensor, device: &Device) -> Result<Tensor, WeightsError> {
    use pth::DType as P;
    let dtype = match raw.dtype {
        P::F32 => DType::F32,
        P::F64 => DType::F64,
        P::F16 => DType::F16,
        P::BF16 => DType::BF16,
        P::I64 => DType::I64,
        P::U8 | P::Bool => DType::U8,
        // candle has no narrow signed integer types: widen them to i64.
        P::I32 | P::I16 | P::I8 => {
            let width = match raw.dtype {
                P::I32 => 4,
                P::I16 => 2,
                _ => 1,
            };
            let values: Vec<i64> = raw
                .data
                .chunks_exact(width)
                .map(|c| match width {
                    4 => i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64,
                    2 => i16::from_le_bytes([c[0], c[1]]) as i64,
                    _ => c[0] as i8 as i64,
                })
                .collect();
            return Tensor::from_vec(values, raw.shape.as_slice(), device)
                .map_err(|e| WeightsError::Model { path: path.into(), msg: format!("{name}: {e}") });
        }
    };
    Tensor::from_raw_buffer(&raw.data, dtype, &raw.shape, device)
        .map_err(|e| WeightsError::Model { path: path.into(), msg: format!("{name}: {e}") })
}

/// Loads the tensors of a PyTorch checkpoint found at `key_path` inside the pickled dict.
pub fn load_pth(path: &Path, key_path: &[&str], device: &Device) -> Result<TensorMap, WeightsError> {
    let tensors = pth::read_pth_tensors(path, key_path)
        .map_err(|source| WeightsError::Pth { path: path.into(), source: Box::new(source) })?;
    tensors.into_iter().map(|(name, raw)| Ok((name.clone(), raw_to_tensor(path, &name, raw, device)?))).collect()
}

fn is_safetensors(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "safetensors")
}

fn is_pytorch(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "pth" || e == "pt" || e == "bin" || e == "ckpt")
}

/// The AoMSG tensors from either form: flat `.safetensors`, the published nested `.pth`
/// (`state_dict -> association_model`), or a plain `.pth` state dict.
pub fn load_aomsg_tensors(path: &Path, device: &Device) -> Result<TensorMap, WeightsError> {
    if is_safetensors(path) {
        return load_safetensors(path, device);
    }
    if !is_pytorch(path) {
        return Err(WeightsError::UnknownFormat { path: path.into() });
    }
    let has_state_dict = pth::list_keys(path, &[])
        .map_err(|source| WeightsError::Pth { path: path.into(), source: Box::new(source) })?
        .iter()
        .any(|k| k == "state_dict");
    if has_state_dict {
        load_pth(path, &["state_dict", "association_model"], device)
    } else {
        load_pth(path, &[], device)
    }
}

/// Compares what a checkpoint holds with what the model needs; unused extra tensors are
/// fine (the published file carries a loss buffer).
pub fn check_tensors(path: &Path, tensors: &TensorMap, expected: &[(String, Vec<usize>)]) -> Result<(), WeightsError> {
    let mut missing = Vec::new();
    let mut misshaped = Vec::new();
    for (name, shape) in expected {
        match tensors.get(name) {
            None => missing.push(name.clone()),
            Some(t) if t.dims() != shape.as_slice() => {
                misshaped.push(Misshaped { name: name.clone(), expected: shape.clone(), found: t.dims().to_vec() })
            }
            Some(_) => {}
        }
    }
    if missing.is_empty() && misshaped.is_empty() {
        Ok(())
    } else {
        Err(WeightsError::Mismatch { path: path.into(), missing, misshaped })
    }
}

fn dim_of(tensors: &TensorMap, name: &str, axis: usize) -> Option<usize> {
    tensors.get(name).and_then(|t| t.dims().get(axis).copied())
}

/// Reads the decoder dimensions off the tensor shapes. The head count is not stored in
/// the published checkpoint: it comes from `num_heads` when given (a `config.json` beside
/// the file, or the caller), else hidden/64 as in every published variant (S: 384/6,
/// B: 768/12).
pub fn aomsg_config_from_tensors(
    path: &Path,
    tensors: &TensorMap,
    num_heads: Option<usize>,
) -> Result<AomsgConfig, WeightsError> {
    let need = |name: &str, axis: usize| {
        dim_of(tensors, name, axis).ok_or_else(|| WeightsError::Mismatch {
            path: path.into(),
            missing: vec![name.to_string()],
            misshaped: vec![],
        })
    };
    let hidden_dim = need("box_emb.weight", 0)?;
    let feature_dim = need("object_proj.weight", 1)?;
    let output_dim = need("object_head.weight", 0)?;
    let num_positions = need("pos_embed", 1)?;
    let num_layers = tensors
        .keys()
        .filter_map(|k| k.strip_prefix("decoder.layers.")?.split('.').next()?.parse::<usize>().ok())
        .max()
        .map_or(0, |m| m + 1);
    let num_heads = match num_heads {
        Some(h) => h,
        None if hidden_dim % 64 == 0 => hidden_dim / 64,
        None => {
            return Err(WeightsError::Config {
                path: path.into(),
                msg: format!("hidden size {hidden_dim} does not imply a head count; put {{\"num_heads\": N}} in a config.json beside the checkpoint"),
            })
        }
    };
    if num_heads == 0 || hidden_dim % num_heads != 0 {
        return Err(WeightsError::Config {
            path: path.into(),
            msg: format!("num_heads {num_heads} does not divide hidden size {hidden_dim}"),
        });
    }
    Ok(AomsgConfig { hidden_dim, num_heads, num_layers, output_dim, feature_dim, num_positions })
}

/// `num_heads` from a `config.json` next to the checkpoint, if there is one.
fn sidecar_num_heads(path: &Path) -> Result<Option<usize>, WeightsError> {
    let Some(dir) = path.parent() else { return Ok(None) };
    let cfg = dir.join("config.json");
    if !cfg.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&cfg).map_err(io_err(&cfg))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| WeightsError::Config { path: cfg.clone(), msg: e.to_string() })?;
    Ok(v.get("num_heads").and_then(|h| h.as_u64()).map(|h| h as usize))
}

/// Loads the AoMSG decoder from a checkpoint file (either form), verified when published.
pub fn load_aomsg(path: &Path, device: &Device, dtype: DType) -> Result<Aomsg, WeightsError> {
    let started = std::time::Instant::now();
    verify_if_published(path)?;
    let tensors = load_aomsg_tensors(path, device)?;
    let cfg = aomsg_config_from_tensors(path, &tensors, sidecar_num_heads(path)?)?;
    check_tensors(path, &tensors, &aomsg::expected_tensors(&cfg))?;
    let vb = VarBuilder::from_tensors(tensors, dtype, device);
    let model = Aomsg::new(vb, &cfg).map_err(|e| WeightsError::Model { path: path.into(), msg: e.to_string() })?;
    tracing::info!(file = %path.display(), ?cfg, elapsed_ms = started.elapsed().as_millis() as u64, "loaded AoMSG");
    Ok(model)
}

pub fn read_dinov2_config(dir: &Path) -> Result<Dinov2Config, WeightsError> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    let cfg: Dinov2Config =
        serde_json::from_str(&text).map_err(|e| WeightsError::Config { path: path.clone(), msg: e.to_string() })?;
    cfg.validate().map_err(|msg| WeightsError::Config { path, msg })?;
    Ok(cfg)
}

/// The weights file inside a Hugging Face DINOv2 folder (`model.safetensors` preferred).
pub fn dinov2_weights_file(dir: &Path) -> Result<PathBuf, WeightsError> {
    for name in ["model.safetensors", "pytorch_model.bin"] {
        let p = dir.join(name);
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(WeightsError::Io {
        path: dir.join("model.safetensors"),
        source: std::io::Error::new(
            std::io::ErrorKind::NotFound,
            "no model.safetensors or pytorch_model.bin in the folder",
        ),
    })
}

/// Loads DINOv2 from a folder with `config.json` and `model.safetensors` (or
/// `pytorch_model.bin`), HF tensor names; `dinov2.` / `model.` name prefixes are accepted.
pub fn load_dinov2(dir: &Path, device: &Device, numerics: impl Into<Numerics>) -> Result<Dinov2, WeightsError> {
    let Numerics { dtype, gemm } = numerics.into();
    let started = std::time::Instant::now();
    let cfg = read_dinov2_config(dir)?;
    let file = dinov2_weights_file(dir)?;
    verify_if_published(&file)?;
    let raw = if is_safetensors(&file) { load_safetensors(&file, device)? } else { load_pth(&file, &[], device)? };
    let tensors: TensorMap = raw
        .into_iter()
        .map(|(k, v)| {
            let k = k.strip_prefix("dinov2.").or_else(|| k.strip_prefix("model.")).map(str::to_string).unwrap_or(k);
            (k, v)
        })
        .collect();
    check_tensors(&file, &tensors, &dinov2::expected_tensors(&cfg))?;
    let vb = VarBuilder::from_tensors(tensors, dtype, device);
    let model = Dinov2::with_gemm(vb, &cfg, gemm)
        .map_err(|e| WeightsError::Model { path: file.clone(), msg: e.to_string() })?;
    tracing::info!(dir = %dir.display(), hidden = cfg.hidden_size, layers = cfg.num_hidden_layers, ?gemm, elapsed_ms = started.elapsed().as_millis() as u64, "loaded DINOv2");
    Ok(model)
}

/// Writes tensors as a flat `.safetensors` file (the fixture layout for embeddings, and
/// generated test weights).
pub fn save_safetensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<(), WeightsError> {
    candle_core::safetensors::save(tensors, path)
        .map_err(|e| WeightsError::Model { path: path.into(), msg: e.to_string() })
}

#[cfg(test)]
mod digest_tests {
    use super::*;

    #[test]
    fn the_digest_follows_content_and_role_not_place() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
        std::fs::write(&a, b"weights one").unwrap();
        std::fs::write(&b, b"weights one").unwrap();
        std::fs::write(&c, b"weights two").unwrap();
        let d = |files: &[(&str, &Path)]| weights_digest(files).unwrap();
        assert_eq!(d(&[("dinov2", &a)]), d(&[("dinov2", &b)]));
        assert_ne!(d(&[("dinov2", &a)]), d(&[("dinov2", &c)]));
        assert_ne!(d(&[("dinov2", &a)]), d(&[("aomsg", &a)]));
        assert_eq!(file_digest(&a).unwrap(), sha256_file(&a).unwrap());
    }
}
