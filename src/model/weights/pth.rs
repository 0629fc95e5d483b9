//! Reader for PyTorch `.pth` checkpoints (the zip format of `torch.save`, torch >= 1.6).
//!
//! A checkpoint is a zip archive holding `<prefix>/data.pkl` (a pickle of the saved object),
//! `<prefix>/byteorder` and one entry `<prefix>/data/<key>` per tensor storage. The pickle
//! refers to storages through persistent ids `('storage', StorageType, key, location, numel)`
//! and rebuilds tensors with `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ..)`.
//!
//! This module implements just enough of the pickle virtual machine to rebuild that object
//! graph without running any Python: unknown globals become opaque values, so configs and
//! optimizer states holding arbitrary objects still parse. Tensor bytes are read lazily, only
//! for the dict the caller selects, because the optimizer state usually dwarfs the weights.
//!
//! Every input is treated as untrusted: all reads are bounds-checked, declared lengths may not
//! exceed the remaining input, size arithmetic is checked, and no input can make it panic.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::Path;
use std::rc::Rc;

/// Element type of a tensor, named like safetensors' dtypes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl DType {
    /// Bytes per element.
    pub fn size_in_bytes(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::BF16 | DType::I16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// The safetensors spelling (`"F32"`, `"BOOL"`, ...), handy for comparisons and messages.
    pub fn as_str(self) -> &'static str {
        match self {
            DType::F32 => "F32",
            DType::F64 => "F64",
            DType::F16 => "F16",
            DType::BF16 => "BF16",
            DType::I64 => "I64",
            DType::I32 => "I32",
            DType::I16 => "I16",
            DType::I8 => "I8",
            DType::U8 => "U8",
            DType::Bool => "BOOL",
        }
    }

    /// Maps a storage class (`FloatStorage`) or a dtype global (`float32`, `float`) of module
    /// `torch` to its dtype. `UntypedStorage` is raw bytes.
    fn from_torch_name(name: &str) -> Option<DType> {
        Some(match name {
            "FloatStorage" | "float32" | "float" => DType::F32,
            "DoubleStorage" | "float64" | "double" => DType::F64,
            "HalfStorage" | "float16" | "half" => DType::F16,
            "BFloat16Storage" | "bfloat16" => DType::BF16,
            "LongStorage" | "int64" | "long" => DType::I64,
            "IntStorage" | "int32" | "int" => DType::I32,
            "ShortStorage" | "int16" | "short" => DType::I16,
            "CharStorage" | "int8" => DType::I8,
            "ByteStorage" | "uint8" | "UntypedStorage" => DType::U8,
            "BoolStorage" | "bool" => DType::Bool,
            _ => return None,
        })
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A tensor read from a checkpoint: contiguous row-major data in little-endian byte order.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl RawTensor {
    /// Number of elements (1 for a scalar).
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// What went wrong while decoding `data.pkl`; `offset` is the byte offset of the opcode.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PickleError {
    #[error("unexpected end of data at offset {offset} (opcode at {op_offset} needs more bytes)")]
    UnexpectedEof { offset: usize, op_offset: usize },
    #[error("unknown opcode 0x{opcode:02x} at offset {offset}")]
    UnknownOpcode { opcode: u8, offset: usize },
    #[error("unsupported opcode {name} at offset {offset}")]
    UnsupportedOpcode { name: &'static str, offset: usize },
    #[error(
        "unexpected end of data: length {declared} declared at offset {offset} exceeds the {remaining} bytes left"
    )]
    LengthTooLarge { declared: u64, remaining: usize, offset: usize },
    #[error("stack underflow in {op} at offset {offset}")]
    StackUnderflow { op: &'static str, offset: usize },
    #[error("{op} at offset {offset} has no matching MARK")]
    MissingMark { op: &'static str, offset: usize },
    #[error("memo key {key} not found (opcode at offset {offset})")]
    MemoMissing { key: u64, offset: usize },
    #[error("invalid {op} at offset {offset}: {reason}")]
    Invalid { op: &'static str, offset: usize, reason: String },
}

/// Errors of [`read_pth_tensors`] / [`list_keys`]; each names the file and, where it applies,
/// the key path (`state_dict -> association_model`) and the tensor.
#[derive(Debug, thiserror::Error)]
pub enum PthError {
    #[error("{file}: cannot read file: {source}")]
    Io {
        file: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: not a PyTorch zip checkpoint ({reason})")]
    NotAZip { file: String, reason: String },
    #[error("{file}: the zip archive has no `<name>/data.pkl` entry (entries: {entries:?})")]
    MissingDataPkl { file: String, entries: Vec<String> },
    #[error("{file}: cannot read zip entry `{entry}`: {reason}")]
    ZipEntry { file: String, entry: String, reason: String },
    #[error("{file}: corrupt pickle `{entry}`: {source}")]
    Pickle {
        file: String,
        entry: String,
        #[source]
        source: PickleError,
    },
    #[error("{file}: unsupported byte order {found:?} in `{entry}` (expected \"little\" or \"big\")")]
    ByteOrder { file: String, entry: String, found: String },
    #[error("{file}: key {key:?} not found in {at}; keys there: {}", preview_keys(.available))]
    KeyNotFound { file: String, at: String, key: String, available: Vec<String> },
    #[error("{file}: {at} is not a dict but {found}")]
    NotADict { file: String, at: String, found: String },
    #[error("{file}: entry {name:?} of {at} is not a tensor but {found}")]
    NotATensor { file: String, at: String, name: String, found: String },
    #[error("{file}: tensor {name:?} of {at} is invalid: {reason}")]
    BadTensor { file: String, at: String, name: String, reason: String },
    #[error("{file}: tensor {name:?} of {at} has unsupported storage type {storage_type}")]
    UnsupportedDtype { file: String, at: String, name: String, storage_type: String },
    #[error("{file}: tensor {name:?} of {at}: storage entry `{entry}` is missing from the archive")]
    MissingStorage { file: String, at: String, name: String, entry: String },
    #[error(
        "{file}: tensor {name:?} of {at} ({view}) needs {needed} bytes of storage `{entry}`, which has {available}"
    )]
    StorageTooSmall {
        file: String,
        at: String,
        name: String,
        entry: String,
        /// Boxed to keep `PthError` small (it is returned through every call).
        view: Box<TensorView>,
        needed: u64,
        available: u64,
    },
}

/// How a tensor looks into its storage, for [`PthError::StorageTooSmall`].
#[derive(Debug, Clone, PartialEq)]
pub struct TensorView {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
    pub offset: usize,
}

impl std::fmt::Display for TensorView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}, size {:?}, stride {:?}, offset {}", self.dtype, self.shape, self.stride, self.offset)
    }
}

/// Reads every tensor of the dict found by walking `key_path` from the unpickled root object,
/// in dict order. An empty `key_path` means the root itself is the tensor dict (a plain
/// `state_dict` file). Only the storages referenced by that dict are read from the archive.
pub fn read_pth_tensors(path: &Path, key_path: &[&str]) -> Result<Vec<(String, RawTensor)>, PthError> {
    let mut ckpt = Checkpoint::open(path)?;
    let dict = ckpt.walk(key_path)?;
    let at = describe_path(key_path);
    let plans = dict.entries.iter().map(|(k, v)| ckpt.plan_tensor(&at, k, v)).collect::<Result<Vec<_>, _>>()?;
    let storages = ckpt.read_storages(&at, &plans)?;
    plans
        .into_iter()
        .map(|plan| {
            let bytes = storages.get(&plan.storage_key).map(Vec::as_slice).unwrap_or(&[]);
            let data = gather(bytes, &plan).ok_or_else(|| ckpt.bad_tensor(&at, &plan.name, "storage range"))?;
            let data = if ckpt.big_endian { swap_to_little(data, plan.dtype) } else { data };
            Ok((plan.name, RawTensor { dtype: plan.dtype, shape: plan.shape, data }))
        })
        .collect()
}

/// Keys of the dict found at `key_path` (non-string keys are described), in dict order.
pub fn list_keys(path: &Path, key_path: &[&str]) -> Result<Vec<String>, PthError> {
    let ckpt = Checkpoint::open(path)?;
    let dict = ckpt.walk(key_path)?;
    Ok(ckpt.graph.key_names(dict))
}

// ---------------------------------------------------------------------------------------------
// Archive level
// ---------------------------------------------------------------------------------------------

/// Largest `data.pkl` accepted: real ones are kilobytes to a few megabytes, and the whole
/// pickle is held in memory.
const MAX_PICKLE_BYTES: u64 = 1 << 30;

/// Non-contiguous tensors may gather more bytes than their storage holds only when strides
/// are 0 (expanded tensors); this caps what such a tensor may expand to.
const MAX_EXPANDED_BYTES: u64 = 1 << 28;

struct Checkpoint {
    file: String,
    zip: zip::ZipArchive<BufReader<File>>,
    /// Folder of `data.pkl` inside the archive, with its trailing `/` (may be empty).
    prefix: String,
    big_endian: bool,
    graph: Graph,
}

impl Checkpoint {
    fn open(path: &Path) -> Result<Self, PthError> {
        let file = path.display().to_string();
        let handle = File::open(path).map_err(|source| PthError::Io { file: file.clone(), source })?;
        let mut zip = zip::ZipArchive::new(BufReader::new(handle))
            .map_err(|e| PthError::NotAZip { file: file.clone(), reason: e.to_string() })?;
        let pkl_name = find_data_pkl(&zip).ok_or_else(|| PthError::MissingDataPkl {
            file: file.clone(),
            entries: zip.file_names().take(20).map(str::to_owned).collect(),
        })?;
        let prefix = pkl_name[..pkl_name.len() - "data.pkl".len()].to_owned();
        let pickle = read_entry(&mut zip, &file, &pkl_name, MAX_PICKLE_BYTES)?
            .ok_or_else(|| PthError::MissingDataPkl { file: file.clone(), entries: vec![] })?;
        let big_endian = read_byteorder(&mut zip, &file, &prefix)?;
        let graph = Unpickler::new(&pickle).run().map_err(|source| PthError::Pickle {
            file: file.clone(),
            entry: pkl_name.clone(),
            source,
        })?;
        Ok(Checkpoint { file, zip, prefix, big_endian, graph })
    }

    /// Follows `key_path` from the root; every level, the last included, must be a dict.
    fn walk(&self, key_path: &[&str]) -> Result<&Dict, PthError> {
        let mut value = &self.graph.root;
        for (depth, key) in key_path.iter().enumerate() {
            let dict = self.expect_dict(value, &key_path[..depth])?;
            value = dict.get_str(key).ok_or_else(|| PthError::KeyNotFound {
                file: self.file.clone(),
                at: describe_path(&key_path[..depth]),
                key: (*key).to_owned(),
                available: self.graph.key_names(dict),
            })?;
        }
        self.expect_dict(value, key_path)
    }

    fn expect_dict(&self, value: &Value, at: &[&str]) -> Result<&Dict, PthError> {
        match self.graph.obj(value) {
            Some(Obj::Dict(d)) => Ok(d),
            _ => Err(PthError::NotADict {
                file: self.file.clone(),
                at: describe_path(at),
                found: self.graph.describe(value),
            }),
        }
    }

    /// Checks one dict entry and works out which storage bytes it needs.
    fn plan_tensor(&self, at: &str, key: &Value, value: &Value) -> Result<TensorPlan, PthError> {
        let name = match key {
            Value::Str(s) => s.to_string(),
            other => {
                let reason = format!("its key is {}, not a string", self.graph.describe(other));
                return Err(self.bad_tensor(at, &self.graph.describe(other), &reason));
            }
        };
        let tensor = match self.graph.obj(value) {
            Some(Obj::Tensor(t)) => t,
            Some(Obj::BadTensor(reason)) => return Err(self.bad_tensor(at, &name, reason)),
            _ => {
                return Err(PthError::NotATensor {
                    file: self.file.clone(),
                    at: at.to_owned(),
                    name,
                    found: self.graph.describe(value),
                })
            }
        };
        let dtype = tensor.storage.dtype().ok_or_else(|| PthError::UnsupportedDtype {
            file: self.file.clone(),
            at: at.to_owned(),
            name: name.clone(),
            storage_type: tensor.storage.type_name.clone(),
        })?;
        let layout = Layout::new(&tensor.size, &tensor.stride, tensor.offset, dtype.size_in_bytes())
            .ok_or_else(|| self.bad_tensor(at, &name, "size/stride/offset overflow"))?;
        let plan = TensorPlan {
            name,
            dtype,
            shape: tensor.size.clone(),
            stride: tensor.stride.clone(),
            offset: tensor.offset,
            storage_key: tensor.storage.key.clone(),
            declared_numel: tensor.storage.numel,
            layout,
        };
        self.check_plan_limits(at, &plan)?;
        Ok(plan)
    }

    /// Rejects tensors that claim more elements than their storage's declared size, and
    /// expanded tensors that would allocate far more than the file holds.
    fn check_plan_limits(&self, at: &str, plan: &TensorPlan) -> Result<(), PthError> {
        let es = plan.dtype.size_in_bytes() as u64;
        if let Some(numel) = plan.declared_numel {
            if plan.layout.needed_bytes > numel.saturating_mul(es) {
                return Err(self.too_small(at, plan, numel.saturating_mul(es)));
            }
        }
        if plan.layout.out_bytes > plan.layout.needed_bytes.max(MAX_EXPANDED_BYTES) {
            let reason = format!("expands to {} bytes, over the limit", plan.layout.out_bytes);
            return Err(self.bad_tensor(at, &plan.name, &reason));
        }
        Ok(())
    }

    /// Reads each referenced storage once (tied weights share one), only as far as needed.
    fn read_storages(&mut self, at: &str, plans: &[TensorPlan]) -> Result<HashMap<String, Vec<u8>>, PthError> {
        let mut needed: Vec<(&str, u64, &TensorPlan)> = Vec::new();
        for plan in plans {
            match needed.iter_mut().find(|(k, _, _)| *k == plan.storage_key) {
                Some(slot) if slot.1 < plan.layout.needed_bytes => {
                    *slot = (&plan.storage_key, plan.layout.needed_bytes, plan)
                }
                Some(_) => {}
                None => needed.push((&plan.storage_key, plan.layout.needed_bytes, plan)),
            }
        }
        let mut out = HashMap::new();
        for (key, bytes, plan) in needed {
            let entry = format!("{}data/{}", self.prefix, key);
            let data =
                read_entry(&mut self.zip, &self.file, &entry, bytes)?.ok_or_else(|| PthError::MissingStorage {
                    file: self.file.clone(),
                    at: at.to_owned(),
                    name: plan.name.clone(),
                    entry: entry.clone(),
                })?;
            if (data.len() as u64) < bytes {
                return Err(self.too_small(at, plan, data.len() as u64));
            }
            out.insert(key.to_owned(), data);
        }
        Ok(out)
    }

    fn bad_tensor(&self, at: &str, name: &str, reason: &str) -> PthError {
        PthError::BadTensor {
            file: self.file.clone(),
            at: at.to_owned(),
            name: name.to_owned(),
            reason: reason.to_owned(),
        }
    }

    fn too_small(&self, at: &str, plan: &TensorPlan, available: u64) -> PthError {
        PthError::StorageTooSmall {
            file: self.file.clone(),
            at: at.to_owned(),
            name: plan.name.clone(),
            entry: format!("{}data/{}", self.prefix, plan.storage_key),
            view: Box::new(TensorView {
                dtype: plan.dtype,
                shape: plan.shape.clone(),
                stride: plan.stride.clone(),
                offset: plan.offset,
            }),
            needed: plan.layout.needed_bytes,
            available,
        }
    }
}

/// `data.pkl` at the shallowest level: torch writes `<archive_name>/data.pkl`.
fn find_data_pkl<R: Read + std::io::Seek>(zip: &zip::ZipArchive<R>) -> Option<String> {
    zip.file_names()
        .filter(|n| *n == "data.pkl" || n.ends_with("/data.pkl"))
        .min_by_key(|n| (n.matches('/').count(), n.len()))
        .map(str::to_owned)
}

/// Reads at most `limit` bytes of entry `name`; `None` when the archive has no such entry.
fn read_entry<R: Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    file: &str,
    name: &str,
    limit: u64,
) -> Result<Option<Vec<u8>>, PthError> {
    let entry_err = |reason: String| PthError::ZipEntry { file: file.to_owned(), entry: name.to_owned(), reason };
    let entry = match zip.by_name(name) {
        Ok(entry) => entry,
        Err(zip::result::ZipError::FileNotFound) => return Ok(None),
        Err(e) => return Err(entry_err(e.to_string())),
    };
    // Capacity from the declared size, never more than requested: the header may lie.
    let mut buf = Vec::with_capacity(entry.size().min(limit).min(1 << 24) as usize);
    entry.take(limit).read_to_end(&mut buf).map_err(|e| entry_err(e.to_string()))?;
    Ok(Some(buf))
}

/// `true` for big-endian storages. Files from torch < 1.10 have no `byteorder` record and are
/// little-endian.
fn read_byteorder<R: Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    file: &str,
    prefix: &str,
) -> Result<bool, PthError> {
    let name = format!("{prefix}byteorder");
    let Some(bytes) = read_entry(zip, file, &name, 64)? else {
        return Ok(false);
    };
    match String::from_utf8_lossy(&bytes).trim() {
        "little" => Ok(false),
        "big" => Ok(true),
        other => Err(PthError::ByteOrder { file: file.to_owned(), entry: name, found: other.to_owned() }),
    }
}

/// At most 50 keys, so that a message about a large dict stays readable.
fn preview_keys(keys: &[String]) -> String {
    const SHOWN: usize = 50;
    let mut out = format!("{:?}", &keys[..keys.len().min(SHOWN)]);
    if keys.len() > SHOWN {
        out.push_str(&format!(" and {} more", keys.len() - SHOWN));
    }
    out
}

fn describe_path(key_path: &[&str]) -> String {
    if key_path.is_empty() {
        "the root object".to_owned()
    } else {
        format!("`{}`", key_path.join(" -> "))
    }
}

// ---------------------------------------------------------------------------------------------
// Tensor layout and gathering
// ---------------------------------------------------------------------------------------------

struct TensorPlan {
    name: String,
    dtype: DType,
    shape: Vec<usize>,
    stride: Vec<usize>,
    offset: usize,
    storage_key: String,
    declared_numel: Option<u64>,
    layout: Layout,
}

/// Byte extents of a strided view, computed with checked arithmetic.
struct Layout {
    /// Bytes of storage the view reaches (0 for an empty tensor).
    needed_bytes: u64,
    /// Bytes of the contiguous result.
    out_bytes: u64,
    contiguous: bool,
}

impl Layout {
    fn new(shape: &[usize], stride: &[usize], offset: usize, elem: usize) -> Option<Layout> {
        let numel = shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d as u64))?;
        let out_bytes = numel.checked_mul(elem as u64)?;
        let needed_bytes = if numel == 0 {
            0
        } else {
            let last = shape
                .iter()
                .zip(stride)
                .try_fold(offset as u64, |acc, (&d, &s)| acc.checked_add((d as u64 - 1).checked_mul(s as u64)?))?;
            last.checked_add(1)?.checked_mul(elem as u64)?
        };
        // Bytes must also be addressable on this machine.
        usize::try_from(needed_bytes.max(out_bytes)).ok()?;
        Some(Layout { needed_bytes, out_bytes, contiguous: is_contiguous(shape, stride) })
    }
}

/// Row-major contiguity; the stride of a dimension of size 1 is irrelevant.
fn is_contiguous(shape: &[usize], stride: &[usize]) -> bool {
    let mut expected = 1usize;
    for (&d, &s) in shape.iter().zip(stride).rev() {
        if d != 1 && s != expected {
            return false;
        }
        expected = expected.saturating_mul(d);
    }
    true
}

/// Copies the view described by `plan` out of `storage` into a contiguous buffer. `None` if
/// the storage is shorter than the layout says (callers have checked, so it means a bug).
fn gather(storage: &[u8], plan: &TensorPlan) -> Option<Vec<u8>> {
    let es = plan.dtype.size_in_bytes();
    let out_len = usize::try_from(plan.layout.out_bytes).ok()?;
    if out_len == 0 {
        return Some(Vec::new());
    }
    let start = plan.offset.checked_mul(es)?;
    if plan.layout.contiguous {
        return storage.get(start..start.checked_add(out_len)?).map(<[u8]>::to_vec);
    }
    let mut out = Vec::with_capacity(out_len);
    let mut index = vec![0usize; plan.shape.len()];
    // `pos` is the element index of the current multi-index, kept up to date incrementally.
    let mut pos = plan.offset;
    loop {
        let byte = pos.checked_mul(es)?;
        out.extend_from_slice(storage.get(byte..byte.checked_add(es)?)?);
        if !advance(&mut index, &mut pos, &plan.shape, &plan.stride) {
            return Some(out);
        }
    }
}

/// Odometer step over `shape`; false once every index has been visited.
fn advance(index: &mut [usize], pos: &mut usize, shape: &[usize], stride: &[usize]) -> bool {
    for d in (0..index.len()).rev() {
        if index[d] + 1 < shape[d] {
            index[d] += 1;
            *pos += stride[d];
            return true;
        }
        // Within bounds checked by `Layout::new`, so this cannot underflow.
        *pos -= index[d] * stride[d];
        index[d] = 0;
    }
    false
}

fn swap_to_little(mut data: Vec<u8>, dtype: DType) -> Vec<u8> {
    let es = dtype.size_in_bytes();
    if es > 1 {
        data.chunks_exact_mut(es).for_each(<[u8]>::reverse);
    }
    data
}

// ---------------------------------------------------------------------------------------------
// Object graph
// ---------------------------------------------------------------------------------------------

/// Index of a mutable object in [`Graph::objs`]. Pickle memoizes objects before filling them
/// (EMPTY_DICT, BINPUT, ..., SETITEMS), so containers must be shared by reference; an arena
/// keeps that in safe Rust and makes every stack/memo copy O(1).
type ObjId = usize;

#[derive(Debug, Clone)]
enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer that does not fit in i64; never needed for tensors.
    BigInt,
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Global(Rc<Global>),
    Obj(ObjId),
}

#[derive(Debug)]
struct Global {
    module: String,
    name: String,
}

#[derive(Debug)]
enum Obj {
    List(Vec<Value>),
    Tuple(Vec<Value>),
    Set(Vec<Value>),
    Dict(Dict),
    Storage(Rc<StorageRef>),
    Tensor(TensorRef),
    /// A tensor rebuild call with malformed arguments: an error only if the tensor is needed.
    BadTensor(String),
    /// Anything built by a global this reader does not model, described for messages.
    Opaque(String),
}

#[derive(Debug)]
struct StorageRef {
    /// `module.name` of the storage class or dtype global, for messages.
    type_name: String,
    dtype: Option<DType>,
    key: String,
    numel: Option<u64>,
}

impl StorageRef {
    fn dtype(&self) -> Option<DType> {
        self.dtype
    }
}

#[derive(Debug)]
struct TensorRef {
    storage: Rc<StorageRef>,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

/// Insertion-ordered dict with Python's overwrite-in-place semantics for repeated keys.
#[derive(Debug, Default)]
struct Dict {
    entries: Vec<(Value, Value)>,
    index: HashMap<DictKey, usize>,
}

#[derive(Debug, Hash, PartialEq, Eq)]
enum DictKey {
    Str(Rc<str>),
    Int(i64),
}

impl DictKey {
    fn of(v: &Value) -> Option<DictKey> {
        match v {
            Value::Str(s) => Some(DictKey::Str(s.clone())),
            Value::Int(i) => Some(DictKey::Int(*i)),
            Value::Bool(b) => Some(DictKey::Int(*b as i64)), // True == 1 in Python
            _ => None,
        }
    }
}

impl Dict {
    fn insert(&mut self, k: Value, v: Value) {
        match DictKey::of(&k) {
            Some(key) => match self.index.get(&key) {
                Some(&i) => self.entries[i].1 = v,
                None => {
                    self.index.insert(key, self.entries.len());
                    self.entries.push((k, v));
                }
            },
            // Unhashable-here keys (floats, tuples): kept, never looked up.
            None => self.entries.push((k, v)),
        }
    }

    fn get_str(&self, key: &str) -> Option<&Value> {
        let i = *self.index.get(&DictKey::Str(Rc::from(key)))?;
        self.entries.get(i).map(|(_, v)| v)
    }
}

/// The unpickled object graph.
struct Graph {
    root: Value,
    objs: Vec<Obj>,
}

impl Graph {
    fn obj(&self, v: &Value) -> Option<&Obj> {
        match v {
            Value::Obj(id) => self.objs.get(*id),
            _ => None,
        }
    }

    fn key_names(&self, dict: &Dict) -> Vec<String> {
        dict.entries
            .iter()
            .map(|(k, _)| match k {
                Value::Str(s) => s.to_string(),
                other => self.describe(other),
            })
            .collect()
    }

    /// One-level description for error messages (never recursive: graphs may be cyclic).
    fn describe(&self, v: &Value) -> String {
        match v {
            Value::None => "None".to_owned(),
            Value::Bool(b) => format!("the bool {}", if *b { "True" } else { "False" }),
            Value::Int(i) => format!("the int {i}"),
            Value::BigInt => "a big int".to_owned(),
            Value::Float(f) => format!("the float {f}"),
            Value::Str(s) => format!("the string {:?}", truncate(s, 80)),
            Value::Bytes(b) => format!("bytes ({} bytes)", b.len()),
            Value::Global(g) => format!("the global {}.{}", g.module, g.name),
            Value::Obj(id) => match self.objs.get(*id) {
                Some(Obj::List(l)) => format!("a list of {} items", l.len()),
                Some(Obj::Tuple(t)) => format!("a tuple of {} items", t.len()),
                Some(Obj::Set(s)) => format!("a set of {} items", s.len()),
                Some(Obj::Dict(d)) => format!("a dict of {} entries", d.entries.len()),
                Some(Obj::Storage(s)) => format!("a {} storage", s.type_name),
                Some(Obj::Tensor(t)) => format!("a tensor of size {:?}", t.size),
                Some(Obj::BadTensor(r)) => format!("an invalid tensor ({r})"),
                Some(Obj::Opaque(d)) => d.clone(),
                None => "a dangling reference".to_owned(),
            },
        }
    }
}

fn truncate(s: &str, max_chars: usize) -> String {
    match s.char_indices().nth(max_chars) {
        Some((i, _)) => format!("{}...", &s[..i]),
        None => s.to_owned(),
    }
}

// ---------------------------------------------------------------------------------------------
// Pickle virtual machine
// ---------------------------------------------------------------------------------------------

/// Nesting allowed for `_rebuild_from_type_v2(func, type, args, state)` calling `func`.
const MAX_CALL_DEPTH: usize = 8;

struct Unpickler<'a> {
    data: &'a [u8],
    pos: usize,
    /// Offset of the opcode being executed, for error messages.
    op_pos: usize,
    stack: Vec<Value>,
    /// Stack heights at each MARK; values below the top mark are out of reach.
    marks: Vec<usize>,
    memo: HashMap<u64, Value>,
    objs: Vec<Obj>,
}

type PResult<T> = Result<T, PickleError>;

impl<'a> Unpickler<'a> {
    fn new(data: &'a [u8]) -> Self {
        Unpickler {
            data,
            pos: 0,
            op_pos: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            objs: Vec::new(),
        }
    }

    fn run(mut self) -> PResult<Graph> {
        loop {
            self.op_pos = self.pos;
            let op = self.read_u8()?;
            if op == b'.' {
                let root = self.pop("STOP")?;
                return Ok(Graph { root, objs: self.objs });
            }
            self.step(op)?;
        }
    }

    // --- input -------------------------------------------------------------------------------

    fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    fn read_bytes(&mut self, n: usize) -> PResult<&'a [u8]> {
        let data: &'a [u8] = self.data;
        let end = self.pos.checked_add(n).filter(|&e| e <= data.len());
        let end = end.ok_or(PickleError::UnexpectedEof { offset: data.len(), op_offset: self.op_pos })?;
        let out = &data[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    fn read_array<const N: usize>(&mut self) -> PResult<[u8; N]> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.read_bytes(N)?);
        Ok(out)
    }

    fn read_u8(&mut self) -> PResult<u8> {
        Ok(self.read_array::<1>()?[0])
    }

    fn read_u16(&mut self) -> PResult<u16> {
        Ok(u16::from_le_bytes(self.read_array()?))
    }

    fn read_u32(&mut self) -> PResult<u32> {
        Ok(u32::from_le_bytes(self.read_array()?))
    }

    fn read_i32(&mut self) -> PResult<i32> {
        Ok(i32::from_le_bytes(self.read_array()?))
    }

    fn read_u64(&mut self) -> PResult<u64> {
        Ok(u64::from_le_bytes(self.read_array()?))
    }

    /// A length prefix, refused when larger than the rest of the input (bounds memory).
    fn read_len(&mut self, declared: u64) -> PResult<&'a [u8]> {
        let remaining = self.remaining();
        if declared > remaining as u64 {
            return Err(PickleError::LengthTooLarge { declared, remaining, offset: self.op_pos });
        }
        self.read_bytes(declared as usize)
    }

    /// A text argument of protocol-0 opcodes, without its newline.
    fn read_line(&mut self) -> PResult<&'a [u8]> {
        let data: &'a [u8] = self.data;
        let rest = &data[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or(PickleError::UnexpectedEof { offset: data.len(), op_offset: self.op_pos })?;
        self.pos += n + 1;
        Ok(&rest[..n])
    }

    fn read_line_str(&mut self) -> PResult<String> {
        Ok(String::from_utf8_lossy(self.read_line()?).into_owned())
    }

    // --- stack -------------------------------------------------------------------------------

    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn push(&mut self, v: Value) {
        self.stack.push(v);
    }

    fn push_obj(&mut self, o: Obj) {
        let id = self.alloc(o);
        self.stack.push(Value::Obj(id));
    }

    fn alloc(&mut self, o: Obj) -> ObjId {
        self.objs.push(o);
        self.objs.len() - 1
    }

    fn pop(&mut self, op: &'static str) -> PResult<Value> {
        if self.stack.len() <= self.floor() {
            return Err(PickleError::StackUnderflow { op, offset: self.op_pos });
        }
        self.stack.pop().ok_or(PickleError::StackUnderflow { op, offset: self.op_pos })
    }

    fn top(&self, op: &'static str) -> PResult<&Value> {
        if self.stack.len() <= self.floor() {
            return Err(PickleError::StackUnderflow { op, offset: self.op_pos });
        }
        self.stack.last().ok_or(PickleError::StackUnderflow { op, offset: self.op_pos })
    }

    /// Everything pushed since the last MARK, which is removed.
    fn pop_mark(&mut self, op: &'static str) -> PResult<Vec<Value>> {
        let mark = self.marks.pop().ok_or(PickleError::MissingMark { op, offset: self.op_pos })?;
        Ok(self.stack.split_off(mark.min(self.stack.len())))
    }

    fn invalid(&self, op: &'static str, reason: impl Into<String>) -> PickleError {
        PickleError::Invalid { op, offset: self.op_pos, reason: reason.into() }
    }

    fn memo_get(&mut self, key: u64) -> PResult<()> {
        let v = self.memo.get(&key).cloned().ok_or(PickleError::MemoMissing { key, offset: self.op_pos })?;
        self.push(v);
        Ok(())
    }

    fn memo_put(&mut self, key: u64, op: &'static str) -> PResult<()> {
        let v = self.top(op)?.clone();
        self.memo.insert(key, v);
        Ok(())
    }

    // --- dispatch ----------------------------------------------------------------------------

    fn step(&mut self, op: u8) -> PResult<()> {
        match op {
            0x80 => self.op_proto(),
            0x95 => self.read_u64().map(drop), // FRAME: only a buffering hint
            b'(' => {
                self.marks.push(self.stack.len());
                Ok(())
            }
            b'0' => self.op_pop(),
            b'1' => self.pop_mark("POP_MARK").map(drop),
            b'2' => {
                let v = self.top("DUP")?.clone();
                self.push(v);
                Ok(())
            }
            // Memo.
            b'q' => {
                let k = self.read_u8()?;
                self.memo_put(k as u64, "BINPUT")
            }
            b'r' => {
                let k = self.read_u32()?;
                self.memo_put(k as u64, "LONG_BINPUT")
            }
            b'p' => {
                let k = self.read_text_int("PUT")?;
                self.memo_put(k, "PUT")
            }
            0x94 => self.memo_put(self.memo.len() as u64, "MEMOIZE"),
            b'h' => {
                let k = self.read_u8()?;
                self.memo_get(k as u64)
            }
            b'j' => {
                let k = self.read_u32()?;
                self.memo_get(k as u64)
            }
            b'g' => {
                let k = self.read_text_int("GET")?;
                self.memo_get(k)
            }
            _ => self.step_value(op),
        }
    }

    /// Opcodes that push atoms or build containers.
    fn step_value(&mut self, op: u8) -> PResult<()> {
        match op {
            b'N' => self.push(Value::None),
            0x88 => self.push(Value::Bool(true)),
            0x89 => self.push(Value::Bool(false)),
            b'K' => {
                let v = self.read_u8()?;
                self.push(Value::Int(v as i64))
            }
            b'M' => {
                let v = self.read_u16()?;
                self.push(Value::Int(v as i64))
            }
            b'J' => {
                let v = self.read_i32()?;
                self.push(Value::Int(v as i64))
            }
            0x8a => {
                let n = self.read_u8()?;
                self.op_long(n as u64)?
            }
            0x8b => {
                let n = self.read_i32()?;
                let n = u64::try_from(n).map_err(|_| self.invalid("LONG4", "negative length"))?;
                self.op_long(n)?
            }
            b'I' => self.op_text_int()?,
            b'L' => self.op_text_long()?,
            b'G' => {
                let v = f64::from_be_bytes(self.read_array()?);
                self.push(Value::Float(v))
            }
            b'F' => {
                let line = self.read_line_str()?;
                let v = line.trim().parse().map_err(|_| self.invalid("FLOAT", format!("{line:?}")))?;
                self.push(Value::Float(v))
            }
            _ => return self.step_string(op),
        }
        Ok(())
    }

    fn step_string(&mut self, op: u8) -> PResult<()> {
        match op {
            b'X' => {
                let n = self.read_u32()?;
                self.push_str(n as u64)?
            }
            0x8c => {
                let n = self.read_u8()?;
                self.push_str(n as u64)?
            }
            0x8d => {
                let n = self.read_u64()?;
                self.push_str(n)?
            }
            // Python 2 `str`: torch.load decodes these as utf-8 too.
            b'T' => {
                let n = self.read_i32()?;
                let n = u64::try_from(n).map_err(|_| self.invalid("BINSTRING", "negative length"))?;
                self.push_str(n)?
            }
            b'U' => {
                let n = self.read_u8()?;
                self.push_str(n as u64)?
            }
            b'B' => {
                let n = self.read_u32()?;
                self.push_bytes(n as u64)?
            }
            b'C' => {
                let n = self.read_u8()?;
                self.push_bytes(n as u64)?
            }
            0x8e | 0x96 => {
                let n = self.read_u64()?;
                self.push_bytes(n)?
            }
            b'S' => {
                let line = self.read_line()?;
                let s = unquote_py_string(line).ok_or_else(|| self.invalid("STRING", "bad quoting"))?;
                self.push(Value::Str(Rc::from(s)))
            }
            b'V' => {
                let s = decode_raw_unicode_escape(self.read_line()?);
                self.push(Value::Str(Rc::from(s)))
            }
            _ => return self.step_container(op),
        }
        Ok(())
    }

    fn step_container(&mut self, op: u8) -> PResult<()> {
        match op {
            b'}' => self.push_obj(Obj::Dict(Dict::default())),
            b']' => self.push_obj(Obj::List(Vec::new())),
            b')' => self.push_obj(Obj::Tuple(Vec::new())),
            0x8f => self.push_obj(Obj::Set(Vec::new())),
            b't' => {
                let items = self.pop_mark("TUPLE")?;
                self.push_obj(Obj::Tuple(items))
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = (0..n).map(|_| self.pop("TUPLEn")).collect::<PResult<Vec<_>>>()?;
                items.reverse();
                self.push_obj(Obj::Tuple(items))
            }
            b'l' => {
                let items = self.pop_mark("LIST")?;
                self.push_obj(Obj::List(items))
            }
            0x91 => {
                let items = self.pop_mark("FROZENSET")?;
                self.push_obj(Obj::Set(items))
            }
            b'd' => {
                let items = self.pop_mark("DICT")?;
                let mut dict = Dict::default();
                self.insert_pairs(&mut dict, items, "DICT")?;
                self.push_obj(Obj::Dict(dict))
            }
            b'a' => {
                let v = self.pop("APPEND")?;
                self.extend_top(vec![v], "APPEND")?
            }
            b'e' => {
                let items = self.pop_mark("APPENDS")?;
                self.extend_top(items, "APPENDS")?
            }
            0x90 => {
                let items = self.pop_mark("ADDITEMS")?;
                self.extend_top(items, "ADDITEMS")?
            }
            b's' => {
                let v = self.pop("SETITEM")?;
                let k = self.pop("SETITEM")?;
                self.setitems_top(vec![k, v], "SETITEM")?
            }
            b'u' => {
                let items = self.pop_mark("SETITEMS")?;
                self.setitems_top(items, "SETITEMS")?
            }
            _ => return self.step_object(op),
        }
        Ok(())
    }

    fn step_object(&mut self, op: u8) -> PResult<()> {
        match op {
            b'c' => {
                let module = self.read_line_str()?;
                let name = self.read_line_str()?;
                self.push(Value::Global(Rc::new(Global { module, name })))
            }
            0x93 => {
                let name = self.pop("STACK_GLOBAL")?;
                let module = self.pop("STACK_GLOBAL")?;
                match (module, name) {
                    (Value::Str(m), Value::Str(n)) => {
                        self.push(Value::Global(Rc::new(Global { module: m.to_string(), name: n.to_string() })))
                    }
                    _ => return Err(self.invalid("STACK_GLOBAL", "module and name must be strings")),
                }
            }
            b'R' => {
                let args = self.pop("REDUCE")?;
                let func = self.pop("REDUCE")?;
                let v = self.call(&func, &args, 0);
                self.push(v)
            }
            0x81 => {
                let args = self.pop("NEWOBJ")?;
                let cls = self.pop("NEWOBJ")?;
                let v = self.call(&cls, &args, 0);
                self.push(v)
            }
            0x92 => {
                let _kwargs = self.pop("NEWOBJ_EX")?;
                let args = self.pop("NEWOBJ_EX")?;
                let cls = self.pop("NEWOBJ_EX")?;
                let v = self.call(&cls, &args, 0);
                self.push(v)
            }
            b'i' => {
                let module = self.read_line_str()?;
                let name = self.read_line_str()?;
                let args = self.pop_mark("INST")?;
                let args = Value::Obj(self.alloc(Obj::Tuple(args)));
                let v = self.call(&Value::Global(Rc::new(Global { module, name })), &args, 0);
                self.push(v)
            }
            b'o' => {
                let mut items = self.pop_mark("OBJ")?;
                if items.is_empty() {
                    return Err(PickleError::StackUnderflow { op: "OBJ", offset: self.op_pos });
                }
                let cls = items.remove(0);
                let args = Value::Obj(self.alloc(Obj::Tuple(items)));
                let v = self.call(&cls, &args, 0);
                self.push(v)
            }
            // BUILD sets attributes (an OrderedDict's `_metadata`, a Parameter's state): none of
            // them matter for reading tensors, but the object must exist.
            b'b' => {
                self.pop("BUILD")?;
                self.top("BUILD")?;
            }
            b'Q' => {
                let pid = self.pop("BINPERSID")?;
                let v = self.persistent_load(&pid);
                self.push(v)
            }
            b'P' => {
                let pid = self.read_line_str()?;
                self.push_obj(Obj::Opaque(format!("persistent object {:?}", truncate(&pid, 40))))
            }
            0x98 => {
                self.top("READONLY_BUFFER")?;
            }
            0x82 => return Err(PickleError::UnsupportedOpcode { name: "EXT1", offset: self.op_pos }),
            0x83 => return Err(PickleError::UnsupportedOpcode { name: "EXT2", offset: self.op_pos }),
            0x84 => return Err(PickleError::UnsupportedOpcode { name: "EXT4", offset: self.op_pos }),
            0x97 => return Err(PickleError::UnsupportedOpcode { name: "NEXT_BUFFER", offset: self.op_pos }),
            opcode => return Err(PickleError::UnknownOpcode { opcode, offset: self.op_pos }),
        }
        Ok(())
    }

    // --- opcode helpers ----------------------------------------------------------------------

    fn op_proto(&mut self) -> PResult<()> {
        let v = self.read_u8()?;
        if v > 5 {
            return Err(self.invalid("PROTO", format!("unsupported protocol {v}")));
        }
        Ok(())
    }

    /// POP with nothing above the mark discards the mark, as CPython does.
    fn op_pop(&mut self) -> PResult<()> {
        if self.stack.len() > self.floor() {
            self.stack.pop();
            Ok(())
        } else {
            self.pop_mark("POP").map(drop)
        }
    }

    fn op_long(&mut self, n: u64) -> PResult<()> {
        let bytes = self.read_len(n)?;
        let v = match decode_le_signed(bytes) {
            Some(i) => Value::Int(i),
            None => Value::BigInt,
        };
        self.push(v);
        Ok(())
    }

    fn op_text_int(&mut self) -> PResult<()> {
        let line = self.read_line_str()?;
        let v = match line.trim() {
            "00" => Value::Bool(false),
            "01" => Value::Bool(true),
            t => parse_text_int(t).ok_or_else(|| self.invalid("INT", format!("{t:?}")))?,
        };
        self.push(v);
        Ok(())
    }

    fn op_text_long(&mut self) -> PResult<()> {
        let line = self.read_line_str()?;
        let t = line.trim().trim_end_matches('L');
        let v = parse_text_int(t).ok_or_else(|| self.invalid("LONG", format!("{t:?}")))?;
        self.push(v);
        Ok(())
    }

    fn read_text_int(&mut self, op: &'static str) -> PResult<u64> {
        let line = self.read_line_str()?;
        line.trim().parse().map_err(|_| self.invalid(op, format!("memo key {line:?}")))
    }

    fn push_str(&mut self, n: u64) -> PResult<()> {
        // Lossy: CPython writes lone surrogates with 'surrogatepass'; keys never contain them.
        let s = String::from_utf8_lossy(self.read_len(n)?);
        self.push(Value::Str(Rc::from(s.as_ref())));
        Ok(())
    }

    fn push_bytes(&mut self, n: u64) -> PResult<()> {
        let b = self.read_len(n)?;
        self.push(Value::Bytes(Rc::from(b)));
        Ok(())
    }

    fn insert_pairs(&self, dict: &mut Dict, items: Vec<Value>, op: &'static str) -> PResult<()> {
        if !items.len().is_multiple_of(2) {
            return Err(self.invalid(op, "odd number of items"));
        }
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            dict.insert(k, v);
        }
        Ok(())
    }

    fn top_obj_id(&self, op: &'static str) -> PResult<Option<ObjId>> {
        Ok(match self.top(op)? {
            Value::Obj(id) => Some(*id),
            _ => None,
        })
    }

    fn setitems_top(&mut self, items: Vec<Value>, op: &'static str) -> PResult<()> {
        let id = self.top_obj_id(op)?;
        let mut dict = match id.and_then(|id| self.objs.get_mut(id)) {
            Some(Obj::Dict(d)) => std::mem::take(d),
            // A custom mapping class we do not model: Python would call its __setitem__.
            Some(Obj::Opaque(_)) => return Ok(()),
            _ => return Err(self.invalid(op, "target is not a dict")),
        };
        let result = self.insert_pairs(&mut dict, items, op);
        if let Some(Obj::Dict(d)) = id.and_then(|id| self.objs.get_mut(id)) {
            *d = dict;
        }
        result
    }

    fn extend_top(&mut self, items: Vec<Value>, op: &'static str) -> PResult<()> {
        let id = self.top_obj_id(op)?;
        match id.and_then(|id| self.objs.get_mut(id)) {
            Some(Obj::List(l)) | Some(Obj::Set(l)) => l.extend(items),
            Some(Obj::Opaque(_)) => {}
            _ => return Err(self.invalid(op, "target is not a list or set")),
        }
        Ok(())
    }

    // --- globals -----------------------------------------------------------------------------

    fn tuple_items(&self, v: &Value) -> Option<&[Value]> {
        match self.objs.get(match v {
            Value::Obj(id) => *id,
            _ => return None,
        })? {
            Obj::Tuple(items) => Some(items),
            _ => None,
        }
    }

    /// Models `func(*args)` for the few callables a checkpoint needs; others become opaque.
    fn call(&mut self, func: &Value, args: &Value, depth: usize) -> Value {
        let Value::Global(g) = func else {
            return Value::Obj(self.alloc(Obj::Opaque("an object built by a non-global callable".to_owned())));
        };
        let obj = match (g.module.as_str(), g.name.as_str()) {
            ("collections", "OrderedDict") | ("builtins", "dict") | ("__builtin__", "dict") => {
                Obj::Dict(self.dict_from_args(args))
            }
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => self.rebuild_tensor(args),
            // A Parameter wraps its data tensor: the tensor itself is what we want.
            ("torch._utils", "_rebuild_parameter") | ("torch._utils", "_rebuild_parameter_with_state") => {
                match self.tuple_items(args).and_then(|a| a.first()).cloned() {
                    Some(data @ Value::Obj(id))
                        if matches!(self.objs.get(id), Some(Obj::Tensor(_) | Obj::BadTensor(_))) =>
                    {
                        return data
                    }
                    _ => Obj::BadTensor("Parameter without a tensor".to_owned()),
                }
            }
            // Tensor subclasses: `_rebuild_from_type_v2(func, new_type, args, state)`.
            ("torch._tensor", "_rebuild_from_type_v2") if depth < MAX_CALL_DEPTH => match self.tuple_items(args) {
                Some([inner, _, inner_args, ..]) => {
                    let (inner, inner_args) = (inner.clone(), inner_args.clone());
                    return self.call(&inner, &inner_args, depth + 1);
                }
                _ => Obj::BadTensor("malformed _rebuild_from_type_v2 call".to_owned()),
            },
            (m, n) => Obj::Opaque(format!("an object built by {m}.{n}")),
        };
        Value::Obj(self.alloc(obj))
    }

    /// `OrderedDict()` as torch writes it, or `OrderedDict([(k, v), ...])`.
    fn dict_from_args(&self, args: &Value) -> Dict {
        let mut dict = Dict::default();
        let items = match self.tuple_items(args).and_then(|a| a.first()) {
            Some(Value::Obj(id)) => match self.objs.get(*id) {
                Some(Obj::List(items)) => items.as_slice(),
                _ => &[],
            },
            _ => &[],
        };
        for item in items {
            if let Some([k, v]) = self.tuple_items(item) {
                dict.insert(k.clone(), v.clone());
            }
        }
        dict
    }

    /// `_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, hooks, ...)`.
    fn rebuild_tensor(&self, args: &Value) -> Obj {
        match self.tensor_from_args(args) {
            Ok(t) => Obj::Tensor(t),
            Err(reason) => Obj::BadTensor(reason),
        }
    }

    fn tensor_from_args(&self, args: &Value) -> Result<TensorRef, String> {
        let items = self.tuple_items(args).ok_or("arguments are not a tuple")?;
        let [storage, offset, size, stride, ..] = items else {
            return Err(format!("{} arguments, expected at least 4", items.len()));
        };
        let storage = match self.objs.get(match storage {
            Value::Obj(id) => *id,
            _ => usize::MAX,
        }) {
            Some(Obj::Storage(s)) => s.clone(),
            _ => return Err("first argument is not a storage".to_owned()),
        };
        let offset = as_usize(offset).ok_or("storage offset is not a non-negative int")?;
        let size = self.usize_tuple(size).ok_or("size is not a tuple of non-negative ints")?;
        let stride = self.usize_tuple(stride).ok_or("stride is not a tuple of non-negative ints")?;
        if size.len() != stride.len() {
            return Err(format!("size {size:?} and stride {stride:?} differ in length"));
        }
        Ok(TensorRef { storage, offset, size, stride })
    }

    fn usize_tuple(&self, v: &Value) -> Option<Vec<usize>> {
        self.tuple_items(v)?.iter().map(as_usize).collect()
    }

    /// torch's `persistent_load`: `('storage', storage_type, key, location, numel)`. The
    /// location (`'cpu'`, `'cuda:0'`) is irrelevant: everything is read to host memory.
    fn persistent_load(&mut self, pid: &Value) -> Value {
        let obj = match self.tuple_items(pid) {
            Some([Value::Str(tag), ty, key, _location, numel, ..]) if tag.as_ref() == "storage" => {
                let key = match key {
                    Value::Str(s) => Some(s.to_string()),
                    Value::Int(i) => Some(i.to_string()),
                    _ => None,
                };
                match (key, ty) {
                    (Some(key), Value::Global(g)) => Obj::Storage(Rc::new(StorageRef {
                        type_name: format!("{}.{}", g.module, g.name),
                        dtype: storage_dtype(g),
                        key,
                        numel: as_usize(numel).map(|n| n as u64),
                    })),
                    _ => Obj::Opaque("a malformed storage reference".to_owned()),
                }
            }
            _ => Obj::Opaque("an unknown persistent object".to_owned()),
        };
        Value::Obj(self.alloc(obj))
    }
}

/// Storage classes live in `torch` (`torch.cuda` in old files); dtype globals in `torch`.
fn storage_dtype(g: &Global) -> Option<DType> {
    match g.module.as_str() {
        "torch" | "torch.cuda" | "torch.storage" => DType::from_torch_name(&g.name),
        _ => None,
    }
}

fn as_usize(v: &Value) -> Option<usize> {
    match v {
        Value::Int(i) => usize::try_from(*i).ok(),
        Value::Bool(b) => Some(*b as usize),
        _ => None,
    }
}

/// Little-endian two's complement of at most 8 bytes (LONG1/LONG4 payloads).
fn decode_le_signed(bytes: &[u8]) -> Option<i64> {
    if bytes.is_empty() {
        return Some(0);
    }
    if bytes.len() > 8 {
        return None;
    }
    let fill = if bytes[bytes.len() - 1] & 0x80 != 0 { 0xff } else { 0 };
    let mut buf = [fill; 8];
    buf[..bytes.len()].copy_from_slice(bytes);
    Some(i64::from_le_bytes(buf))
}

fn parse_text_int(t: &str) -> Option<Value> {
    if let Ok(i) = t.parse::<i64>() {
        return Some(Value::Int(i));
    }
    let digits = t.strip_prefix('-').unwrap_or(t);
    (!digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit())).then_some(Value::BigInt)
}

/// The `repr()` of a Python 2 str, as protocol-0 STRING writes it.
fn unquote_py_string(line: &[u8]) -> Option<String> {
    let (&q, rest) = line.split_first()?;
    let (&last, body) = rest.split_last()?;
    if (q != b'\'' && q != b'"') || last != q {
        return None;
    }
    let mut out = Vec::with_capacity(body.len());
    let mut it = body.iter().copied();
    while let Some(b) = it.next() {
        if b != b'\\' {
            out.push(b);
            continue;
        }
        match it.next()? {
            b'n' => out.push(b'\n'),
            b't' => out.push(b'\t'),
            b'r' => out.push(b'\r'),
            b'x' => {
                let hex = [it.next()?, it.next()?];
                out.push(u8::from_str_radix(std::str::from_utf8(&hex).ok()?, 16).ok()?);
            }
            other => out.push(other),
        }
    }
    Some(String::from_utf8_lossy(&out).into_owned())
}

/// Protocol-0 UNICODE: latin-1 text with `\uXXXX` / `\UXXXXXXXX` escapes.
fn decode_raw_unicode_escape(line: &[u8]) -> String {
    let mut out = String::with_capacity(line.len());
    let mut i = 0;
    while i < line.len() {
        let width = match (line[i], line.get(i + 1)) {
            (b'\\', Some(b'u')) => 4,
            (b'\\', Some(b'U')) => 8,
            _ => 0,
        };
        let escaped = line
            .get(i + 2..i + 2 + width)
            .filter(|_| width > 0)
            .and_then(|h| u32::from_str_radix(std::str::from_utf8(h).ok()?, 16).ok())
            .and_then(char::from_u32);
        match escaped {
            Some(c) => {
                out.push(c);
                i += 2 + width;
            }
            None => {
                out.push(line[i] as char);
                i += 1;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(shape: &[usize], stride: &[usize], offset: usize) -> TensorPlan {
        TensorPlan {
            name: "t".into(),
            dtype: DType::U8,
            shape: shape.to_vec(),
            stride: stride.to_vec(),
            offset,
            storage_key: "0".into(),
            declared_numel: None,
            layout: Layout::new(shape, stride, offset, 1).unwrap(),
        }
    }

    #[test]
    fn gathers_transposed_and_offset_views() {
        let storage: Vec<u8> = (0..12).collect();
        // [[0,1,2],[3,4,5]] transposed.
        assert_eq!(gather(&storage, &plan(&[3, 2], &[1, 3], 0)).unwrap(), vec![0, 3, 1, 4, 2, 5]);
        assert_eq!(gather(&storage, &plan(&[4], &[2], 1)).unwrap(), vec![1, 3, 5, 7]);
        assert_eq!(gather(&storage, &plan(&[2, 2], &[2, 1], 5)).unwrap(), vec![5, 6, 7, 8]);
        assert_eq!(gather(&storage, &plan(&[], &[], 4)).unwrap(), vec![4]);
        assert_eq!(gather(&storage, &plan(&[0, 3], &[3, 1], 0)).unwrap(), Vec::<u8>::new());
        assert_eq!(gather(&storage, &plan(&[3], &[0], 2)).unwrap(), vec![2, 2, 2]);
    }

    #[test]
    fn layout_overflow_is_detected() {
        assert!(Layout::new(&[usize::MAX, 2], &[1, 1], 0, 4).is_none());
        assert!(Layout::new(&[2], &[usize::MAX], 0, 1).is_none());
        assert_eq!(Layout::new(&[2, 3], &[3, 1], 1, 4).unwrap().needed_bytes, 28);
    }

    #[test]
    fn decodes_long_and_strings() {
        assert_eq!(decode_le_signed(&[0xff]), Some(-1));
        assert_eq!(decode_le_signed(&[0x00, 0x01]), Some(256));
        assert_eq!(unquote_py_string(b"'a\\nb\\x41'").as_deref(), Some("a\nbA"));
        assert_eq!(decode_raw_unicode_escape(b"x\\u00e9"), "x\u{e9}");
    }

    #[test]
    fn stack_underflow_and_bad_memo_are_errors() {
        assert!(matches!(Unpickler::new(b"\x80\x02.").run(), Err(PickleError::StackUnderflow { .. })));
        assert!(matches!(Unpickler::new(b"\x80\x02h\x05.").run(), Err(PickleError::MemoMissing { .. })));
        assert!(matches!(Unpickler::new(b"(N1.").run(), Err(PickleError::StackUnderflow { .. })));
        assert!(matches!(Unpickler::new(b"X\xff\xff\xff\x7f").run(), Err(PickleError::LengthTooLarge { .. })));
        assert!(matches!(Unpickler::new(b"\xfe").run(), Err(PickleError::UnknownOpcode { opcode: 0xfe, .. })));
    }
}
