//! Tests of the `.pth` checkpoint reader: against the shared fixture when `../shared` exists,
//! and against checkpoints generated here (a hand-written pickle zipped like torch does), so a
//! fresh clone exercises the same code.

use crate::common;

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use msg_server::model::weights::pth::{list_keys, read_pth_tensors, DType, PthError, RawTensor};
use pickle_writer::{PickleWriter, Proto, TensorSpec};

const MODEL_PATH: &[&str] = &["state_dict", "association_model"];

// ---------------------------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------------------------

/// Emits the pickle opcodes `torch.save` writes, for building test checkpoints by hand.
mod pickle_writer {
    #[derive(Clone, Copy, PartialEq)]
    pub enum Proto {
        /// What torch.save writes by default.
        Two,
        /// FRAME, SHORT_BINUNICODE, MEMOIZE and STACK_GLOBAL, as `pickle_protocol=4` writes.
        Four,
    }

    pub struct TensorSpec<'a> {
        /// Storage class in module `torch`, e.g. `FloatStorage`.
        pub storage_type: &'a str,
        pub key: &'a str,
        pub location: &'a str,
        pub numel: usize,
        pub offset: usize,
        pub size: &'a [usize],
        pub stride: &'a [usize],
    }

    pub struct PickleWriter {
        buf: Vec<u8>,
        proto: Proto,
        memo: u32,
    }

    impl PickleWriter {
        pub fn new(proto: Proto) -> Self {
            let mut w = PickleWriter { buf: Vec::new(), proto, memo: 0 };
            match proto {
                Proto::Two => w.buf.extend_from_slice(&[0x80, 2]),
                Proto::Four => {
                    w.buf.extend_from_slice(&[0x80, 4, 0x95]);
                    // Frame length: a hint only, the reader must not depend on it.
                    w.buf.extend_from_slice(&0u64.to_le_bytes());
                }
            }
            w
        }

        pub fn finish(mut self) -> Vec<u8> {
            self.buf.push(b'.');
            self.buf
        }

        pub fn raw(&mut self, bytes: &[u8]) -> &mut Self {
            self.buf.extend_from_slice(bytes);
            self
        }

        /// Memo id of the last memoized value.
        pub fn last_memo(&self) -> u32 {
            self.memo - 1
        }

        /// Memoizes the top of the stack, returning its memo id.
        pub fn put(&mut self) -> u32 {
            let id = self.memo;
            self.memo += 1;
            match (self.proto, u8::try_from(id)) {
                (Proto::Four, _) => self.buf.push(0x94),
                (Proto::Two, Ok(small)) => self.buf.extend_from_slice(&[b'q', small]),
                (Proto::Two, Err(_)) => {
                    self.buf.push(b'r');
                    self.buf.extend_from_slice(&id.to_le_bytes());
                }
            }
            id
        }

        pub fn get(&mut self, id: u32) -> &mut Self {
            match u8::try_from(id) {
                Ok(small) => self.raw(&[b'h', small]),
                Err(_) => {
                    self.buf.push(b'j');
                    self.raw(&id.to_le_bytes())
                }
            }
        }

        pub fn mark(&mut self) -> &mut Self {
            self.raw(b"(")
        }

        pub fn empty_dict(&mut self) -> &mut Self {
            self.raw(b"}");
            self.put();
            self
        }

        pub fn empty_tuple(&mut self) -> &mut Self {
            self.raw(b")")
        }

        pub fn tuple(&mut self) -> &mut Self {
            self.raw(b"t");
            self.put();
            self
        }

        pub fn setitems(&mut self) -> &mut Self {
            self.raw(b"u")
        }

        pub fn setitem(&mut self) -> &mut Self {
            self.raw(b"s")
        }

        pub fn reduce(&mut self) -> &mut Self {
            self.raw(b"R");
            self.put();
            self
        }

        pub fn none(&mut self) -> &mut Self {
            self.raw(b"N")
        }

        pub fn boolean(&mut self, b: bool) -> &mut Self {
            self.raw(if b { &[0x88] } else { &[0x89] })
        }

        pub fn string(&mut self, s: &str) -> &mut Self {
            let len = s.len();
            match (self.proto, u8::try_from(len)) {
                (Proto::Four, Ok(short)) => self.raw(&[0x8c, short]),
                _ => {
                    self.buf.push(b'X');
                    self.raw(&(len as u32).to_le_bytes())
                }
            };
            self.raw(s.as_bytes());
            self.put();
            self
        }

        pub fn int(&mut self, i: i64) -> &mut Self {
            match i {
                0..=0xff => self.raw(&[b'K', i as u8]),
                0x100..=0xffff => {
                    self.buf.push(b'M');
                    self.raw(&(i as u16).to_le_bytes())
                }
                _ if i32::try_from(i).is_ok() => {
                    self.buf.push(b'J');
                    self.raw(&(i as i32).to_le_bytes())
                }
                _ => {
                    self.raw(&[0x8a, 8]);
                    self.raw(&i.to_le_bytes())
                }
            }
        }

        pub fn float(&mut self, f: f64) -> &mut Self {
            self.buf.push(b'G');
            self.raw(&f.to_be_bytes())
        }

        pub fn global(&mut self, module: &str, name: &str) -> &mut Self {
            match self.proto {
                Proto::Two => {
                    self.raw(format!("c{module}\n{name}\n").as_bytes());
                }
                Proto::Four => {
                    self.string(module).string(name).raw(&[0x93]);
                }
            }
            self.put();
            self
        }

        fn int_tuple(&mut self, items: &[usize]) -> &mut Self {
            match items.len() {
                0 => self.empty_tuple(),
                1..=3 => {
                    for &i in items {
                        self.int(i as i64);
                    }
                    self.raw(&[0x84 + items.len() as u8]);
                    self.put();
                    self
                }
                _ => {
                    self.mark();
                    for &i in items {
                        self.int(i as i64);
                    }
                    self.tuple()
                }
            }
        }

        /// `OrderedDict()` left on the stack, ready for MARK ... SETITEMS.
        pub fn ordered_dict(&mut self) -> &mut Self {
            self.global("collections", "OrderedDict").empty_tuple().reduce()
        }

        /// A tensor exactly as torch writes it: `_rebuild_tensor_v2((persistent storage id),
        /// offset, size, stride, requires_grad=False, OrderedDict())`.
        pub fn tensor(&mut self, t: &TensorSpec) -> &mut Self {
            self.global("torch._utils", "_rebuild_tensor_v2").tensor_args(t).reduce()
        }

        /// The argument tuple of `_rebuild_tensor_v2`.
        fn tensor_args(&mut self, t: &TensorSpec) -> &mut Self {
            self.mark();
            self.mark().string("storage").global("torch", t.storage_type);
            self.string(t.key).string(t.location).int(t.numel as i64).tuple();
            self.raw(b"Q").int(t.offset as i64).int_tuple(t.size).int_tuple(t.stride);
            self.boolean(false).ordered_dict().tuple()
        }

        /// A tensor subclass as torch 2 writes it: `torch._tensor._rebuild_from_type_v2(
        /// _rebuild_tensor_v2, torch.Tensor, (args), {})`.
        pub fn subclass_tensor(&mut self, t: &TensorSpec) -> &mut Self {
            self.global("torch._tensor", "_rebuild_from_type_v2").mark();
            self.global("torch._utils", "_rebuild_tensor_v2").global("torch", "Tensor");
            self.tensor_args(t).empty_dict().tuple().reduce()
        }

        /// `cls.__new__(cls)` then BUILD with `{name: value}`, as for an `argparse.Namespace`.
        pub fn object(&mut self, module: &str, class: &str, name: &str, value: i64) -> &mut Self {
            self.global(module, class).empty_tuple().raw(&[0x81]);
            self.put();
            self.empty_dict().string(name).int(value).setitem().raw(b"b")
        }

        /// `torch._utils._rebuild_parameter(tensor, requires_grad=True, OrderedDict())`.
        pub fn parameter(&mut self, t: &TensorSpec) -> &mut Self {
            self.global("torch._utils", "_rebuild_parameter");
            self.tensor(t).boolean(true).ordered_dict().raw(&[0x87]);
            self.put();
            self.reduce()
        }
    }
}

/// Writes a zip laid out like torch's: `<archive>/data.pkl`, `<archive>/byteorder`,
/// `<archive>/data/<key>`, `<archive>/version`, all stored uncompressed.
fn write_checkpoint(path: &Path, archive: &str, pickle: &[u8], byteorder: Option<&str>, storages: &[(&str, Vec<u8>)]) {
    let mut entries: Vec<(String, Vec<u8>)> = vec![(format!("{archive}/data.pkl"), pickle.to_vec())];
    if let Some(order) = byteorder {
        entries.push((format!("{archive}/byteorder"), order.as_bytes().to_vec()));
    }
    for (key, bytes) in storages {
        entries.push((format!("{archive}/data/{key}"), bytes.clone()));
    }
    entries.push((format!("{archive}/version"), b"3\n".to_vec()));
    write_zip(path, &entries);
}

fn write_zip(path: &Path, entries: &[(String, Vec<u8>)]) {
    let options = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut writer = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    for (name, bytes) in entries {
        writer.start_file(name.as_str(), options).unwrap();
        writer.write_all(bytes).unwrap();
    }
    writer.finish().unwrap();
}

fn read_zip(path: &Path) -> Vec<(String, Vec<u8>)> {
    let mut archive = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    (0..archive.len())
        .map(|i| {
            let mut entry = archive.by_index(i).unwrap();
            let mut bytes = Vec::new();
            entry.read_to_end(&mut bytes).unwrap();
            (entry.name().to_owned(), bytes)
        })
        .collect()
}

fn le_bytes<T: Copy, const N: usize>(values: &[T], to_le: fn(T) -> [u8; N]) -> Vec<u8> {
    values.iter().flat_map(|&v| to_le(v)).collect()
}

/// Minimal safetensors reader: u64 LE header length, JSON header, raw little-endian data.
fn read_safetensors(path: &Path) -> HashMap<String, (String, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).unwrap();
    let data = &bytes[8 + header_len..];
    let mut out = HashMap::new();
    for (name, info) in header.as_object().unwrap() {
        if name == "__metadata__" {
            continue;
        }
        let dtype = info["dtype"].as_str().unwrap().to_owned();
        let shape = info["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
        let range = info["data_offsets"].as_array().unwrap();
        let (start, end) = (range[0].as_u64().unwrap() as usize, range[1].as_u64().unwrap() as usize);
        out.insert(name.clone(), (dtype, shape, data[start..end].to_vec()));
    }
    out
}

fn fixture_dir(shared: &Path) -> PathBuf {
    shared.join("fixtures/reference/41069025/aomsg-tiny")
}

/// Tiny deterministic generator (xorshift64*) so failures reproduce.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

// ---------------------------------------------------------------------------------------------
// Generated checkpoint (no ../shared needed)
// ---------------------------------------------------------------------------------------------

fn f32_storage() -> Vec<f32> {
    (0..6).map(|i| i as f32 * 0.5 - 1.0).collect()
}

fn i64_storage() -> Vec<i64> {
    (0..10).map(|i| i * 11 - 20).collect()
}

/// {"config": {...}, "state_dict": {"box_matcher": "No param", "obj_embedder": "frozen",
///  "association_model": OrderedDict{a, b, t, p, s}}, "alias": <the same state_dict>,
///  "optimizer": {"state": {0: {...}}}}
/// The optimizer's tensor uses storage "99" on 'cuda:0', which the archive does not contain:
/// reading the model must never touch it.
fn generated_pickle(proto: Proto) -> Vec<u8> {
    let mut w = PickleWriter::new(proto);
    w.empty_dict().mark();
    w.string("config").empty_dict().mark();
    w.string("lr").float(1e-4).string("layers").int(2).string("name").string("tiny").string("none").none();
    w.string("big").int(1 << 40).string("args").object("argparse", "Namespace", "epochs", 3).setitems();

    w.string("state_dict").empty_dict();
    let state_dict = w.last_memo();
    w.mark();
    w.string("box_matcher").string("No param");
    w.string("obj_embedder").string("frozen");
    w.string("association_model").ordered_dict().mark();
    let a = TensorSpec {
        storage_type: "FloatStorage",
        key: "0",
        location: "cpu",
        numel: 6,
        offset: 0,
        size: &[2, 3],
        stride: &[3, 1],
    };
    w.string("a").tensor(&a);
    let b = TensorSpec {
        storage_type: "LongStorage",
        key: "1",
        location: "cpu",
        numel: 10,
        offset: 1,
        size: &[4],
        stride: &[2],
    };
    w.string("b").tensor(&b);
    // A transposed view of "a"'s storage: shares storage 0, non-contiguous.
    let t = TensorSpec { size: &[3, 2], stride: &[1, 3], location: "cuda:0", ..a };
    w.string("t").tensor(&t);
    let p = TensorSpec {
        storage_type: "BoolStorage",
        key: "2",
        location: "cpu",
        numel: 3,
        offset: 0,
        size: &[3],
        stride: &[1],
    };
    w.string("p").parameter(&p);
    let s = TensorSpec {
        storage_type: "DoubleStorage",
        key: "3",
        location: "cpu",
        numel: 2,
        offset: 1,
        size: &[],
        stride: &[],
    };
    w.string("s").tensor(&s);
    w.setitems();
    // What torch's state_dict() pickles after the items: `_metadata` via BUILD.
    w.empty_dict().string("_metadata").empty_dict().setitem().raw(b"b");
    w.setitems();
    // A second reference, memoized while the dict was still empty: must see its entries.
    w.string("alias").get(state_dict);

    w.string("optimizer").empty_dict().mark().string("state").empty_dict().int(0).empty_dict();
    let opt = TensorSpec {
        storage_type: "FloatStorage",
        key: "99",
        location: "cuda:0",
        numel: 6,
        offset: 0,
        size: &[2, 3],
        stride: &[3, 1],
    };
    w.string("exp_avg").tensor(&opt).setitem().setitem().setitems();
    w.setitems();
    w.finish()
}

fn generated_storages(big_endian: bool) -> Vec<(&'static str, Vec<u8>)> {
    // Storages are raw element bytes in the archive's byte order.
    let order = |mut b: Vec<u8>, width: usize| {
        if big_endian {
            b.chunks_exact_mut(width).for_each(<[u8]>::reverse);
        }
        b
    };
    vec![
        ("0", order(le_bytes(&f32_storage(), f32::to_le_bytes), 4)),
        ("1", order(le_bytes(&i64_storage(), i64::to_le_bytes), 8)),
        ("2", vec![1, 0, 1]),
        ("3", order(le_bytes(&[2.5f64, -7.25], f64::to_le_bytes), 8)),
    ]
}

fn write_generated(dir: &Path, proto: Proto, byteorder: Option<&str>) -> PathBuf {
    let path = dir.join("generated.pth");
    let big = byteorder == Some("big");
    write_checkpoint(&path, "generated", &generated_pickle(proto), byteorder, &generated_storages(big));
    path
}

fn expected_generated() -> Vec<(String, RawTensor)> {
    let f = f32_storage();
    let l = i64_storage();
    let t: Vec<f32> = vec![f[0], f[3], f[1], f[4], f[2], f[5]];
    vec![
        ("a".into(), RawTensor { dtype: DType::F32, shape: vec![2, 3], data: le_bytes(&f, f32::to_le_bytes) }),
        (
            "b".into(),
            RawTensor {
                dtype: DType::I64,
                shape: vec![4],
                data: le_bytes(&[l[1], l[3], l[5], l[7]], i64::to_le_bytes),
            },
        ),
        ("t".into(), RawTensor { dtype: DType::F32, shape: vec![3, 2], data: le_bytes(&t, f32::to_le_bytes) }),
        ("p".into(), RawTensor { dtype: DType::Bool, shape: vec![3], data: vec![1, 0, 1] }),
        ("s".into(), RawTensor { dtype: DType::F64, shape: vec![], data: (-7.25f64).to_le_bytes().to_vec() }),
    ]
}

#[test]
fn generated_checkpoint_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    for proto in [Proto::Two, Proto::Four] {
        for order in [Some("little"), None, Some("big")] {
            let path = write_generated(dir.path(), proto, order);
            let tensors = read_pth_tensors(&path, MODEL_PATH).unwrap();
            assert_eq!(tensors, expected_generated(), "byteorder {order:?}");
        }
    }
}

#[test]
fn generated_checkpoint_lists_keys() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_generated(dir.path(), Proto::Two, Some("little"));
    assert_eq!(list_keys(&path, &[]).unwrap(), ["config", "state_dict", "alias", "optimizer"]);
    assert_eq!(read_pth_tensors(&path, &["alias", "association_model"]).unwrap(), expected_generated());
    assert_eq!(list_keys(&path, MODEL_PATH).unwrap(), ["a", "b", "t", "p", "s"]);
}

#[test]
fn generated_key_errors_name_what_is_there() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_generated(dir.path(), Proto::Two, Some("little"));
    let msg = read_pth_tensors(&path, &["state_dict", "obj_embedder"]).unwrap_err().to_string();
    assert!(msg.contains("frozen") && msg.contains("obj_embedder"), "{msg}");
    let err = read_pth_tensors(&path, &["state_dict", "nope"]).unwrap_err();
    assert!(matches!(&err, PthError::KeyNotFound { available, .. } if available.len() == 3), "{err}");
    assert!(err.to_string().contains("association_model"), "{err}");
    // The config is a dict, but not of tensors.
    let msg = read_pth_tensors(&path, &["config"]).unwrap_err().to_string();
    assert!(msg.contains("\"lr\"") && msg.contains("not a tensor"), "{msg}");
    // The root holds dicts, not tensors.
    assert!(matches!(read_pth_tensors(&path, &[]), Err(PthError::NotATensor { .. })));
}

#[test]
fn generated_missing_or_short_storage_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.pth");
    let pickle = generated_pickle(Proto::Two);
    let mut storages = generated_storages(false);
    storages.retain(|(k, _)| *k != "1");
    write_checkpoint(&path, "bad", &pickle, Some("little"), &storages);
    let err = read_pth_tensors(&path, MODEL_PATH).unwrap_err();
    assert!(
        matches!(&err, PthError::MissingStorage { entry, name, .. } if entry == "bad/data/1" && name == "b"),
        "{err}"
    );

    let mut storages = generated_storages(false);
    storages[1].1.truncate(8 * 7); // "b" reaches element 7: needs 64 bytes
    write_checkpoint(&path, "bad", &pickle, Some("little"), &storages);
    let err = read_pth_tensors(&path, MODEL_PATH).unwrap_err();
    assert!(matches!(err, PthError::StorageTooSmall { needed: 64, available: 56, .. }), "{err}");

    write_checkpoint(&path, "bad", &pickle, Some("middle"), &generated_storages(false));
    assert!(matches!(read_pth_tensors(&path, MODEL_PATH), Err(PthError::ByteOrder { .. })));
}

#[test]
fn generated_pickle_errors_are_typed() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.pth");
    let pickle = generated_pickle(Proto::Two);

    write_checkpoint(&path, "bad", &pickle[..pickle.len() / 2], None, &generated_storages(false));
    let msg = read_pth_tensors(&path, MODEL_PATH).unwrap_err().to_string();
    assert!(msg.contains("unexpected end of data"), "{msg}");

    let mut bad = pickle.clone();
    bad[2] = 0xfe; // first opcode after PROTO
    write_checkpoint(&path, "bad", &bad, None, &generated_storages(false));
    let msg = read_pth_tensors(&path, MODEL_PATH).unwrap_err().to_string();
    assert!(msg.contains("unknown opcode 0xfe at offset 2"), "{msg}");

    write_zip(&path, &[("x/other.bin".to_owned(), vec![1, 2, 3])]);
    assert!(matches!(read_pth_tensors(&path, MODEL_PATH), Err(PthError::MissingDataPkl { .. })));

    std::fs::write(&path, b"this is not a zip file at all").unwrap();
    assert!(matches!(read_pth_tensors(&path, MODEL_PATH), Err(PthError::NotAZip { .. })));
    assert!(matches!(read_pth_tensors(&dir.path().join("absent.pth"), MODEL_PATH), Err(PthError::Io { .. })));
}

#[test]
fn generated_checkpoint_survives_every_truncation_and_flip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fuzz.pth");
    let pickle = generated_pickle(Proto::Two);
    for len in 0..pickle.len() {
        write_checkpoint(&path, "f", &pickle[..len], None, &generated_storages(false));
        assert!(read_pth_tensors(&path, MODEL_PATH).is_err(), "truncated at {len}");
    }
    let mut rng = Rng(0x5eed);
    for _ in 0..2000 {
        let mut bad = pickle.clone();
        for _ in 0..1 + rng.below(3) {
            let i = rng.below(bad.len());
            bad[i] = rng.next() as u8;
        }
        write_checkpoint(&path, "f", &bad, None, &generated_storages(false));
        let _ = read_pth_tensors(&path, MODEL_PATH); // must return, never panic
    }
}

/// torch >= 2 spellings: a dtype global as the storage type, a tensor-subclass wrapper, and
/// BFloat16/Half/Int/Short/Char/Byte storages.
#[test]
fn generated_storage_type_variants() {
    let spec = |storage_type, key| TensorSpec {
        storage_type,
        key,
        location: "cpu",
        numel: 4,
        offset: 0,
        size: &[2, 2],
        stride: &[2, 1],
    };
    let cases = [
        ("float32", DType::F32),
        ("bfloat16", DType::BF16),
        ("HalfStorage", DType::F16),
        ("IntStorage", DType::I32),
        ("ShortStorage", DType::I16),
        ("CharStorage", DType::I8),
        ("ByteStorage", DType::U8),
    ];
    let keys: Vec<String> = (0..cases.len()).map(|i| i.to_string()).collect();
    let storages: Vec<(&str, Vec<u8>)> = cases
        .iter()
        .enumerate()
        .map(|(i, (_, dt))| (keys[i].as_str(), (0..4 * dt.size_in_bytes()).map(|b| b as u8).collect()))
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("variants.pth");
    // The root is the tensor dict here (a plain state_dict file).
    let mut w = PickleWriter::new(Proto::Two);
    w.ordered_dict().mark();
    for (i, (ty, _)) in cases.iter().enumerate() {
        w.string(&format!("t{i}"));
        if i % 2 == 0 {
            w.tensor(&spec(ty, &keys[i]));
        } else {
            w.subclass_tensor(&spec(ty, &keys[i]));
        }
    }
    w.setitems();
    write_checkpoint(&path, "archive", &w.finish(), Some("little"), &storages);
    let tensors = read_pth_tensors(&path, &[]).unwrap();
    assert_eq!(tensors.len(), cases.len());
    for ((name, t), (i, (_, dtype))) in tensors.iter().zip(cases.iter().enumerate()) {
        assert_eq!((name.as_str(), t.dtype, t.shape.as_slice()), (format!("t{i}").as_str(), *dtype, &[2usize, 2][..]));
        assert_eq!(t.data, storages[i].1);
    }

    // A dtype this reader does not model is refused, naming the tensor.
    let mut w = PickleWriter::new(Proto::Two);
    w.ordered_dict().mark().string("complex").tensor(&spec("ComplexFloatStorage", "0")).setitems();
    write_checkpoint(&path, "archive", &w.finish(), Some("little"), &storages);
    let err = read_pth_tensors(&path, &[]).unwrap_err();
    assert!(
        matches!(&err, PthError::UnsupportedDtype { name, storage_type, .. }
            if name == "complex" && storage_type == "torch.ComplexFloatStorage"),
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------------
// The shared fixture (aomsg-tiny, written by torch.save of the published code)
// ---------------------------------------------------------------------------------------------

/// The one tensor of `association_model` that the flat safetensors copy leaves out: the loss's
/// `pos_weight` buffer, not a weight the decoder uses.
const EXTRA_BUFFER: &str = "obj_loss_fn.bce_loss.pos_weight";

#[test]
fn fixture_matches_safetensors_byte_for_byte() {
    let shared = require_shared!();
    let dir = fixture_dir(&shared);
    let tensors = read_pth_tensors(&dir.join("aomsg-tiny.pth"), MODEL_PATH).unwrap();
    let expected = read_safetensors(&dir.join("aomsg-tiny.safetensors"));
    assert_eq!(tensors.len(), expected.len() + 1);
    for (name, t) in &tensors {
        if name == EXTRA_BUFFER {
            assert_eq!((t.dtype, t.shape.as_slice()), (DType::I64, &[1usize][..]));
            continue;
        }
        let (dtype, shape, data) = expected.get(name).unwrap_or_else(|| panic!("{name} not in safetensors"));
        assert_eq!(t.dtype.as_str(), dtype, "{name}");
        assert_eq!(&t.shape, shape, "{name}");
        assert!(t.data == *data, "{name}: bytes differ");
    }
    // Dict order is the module's registration order, as torch wrote it.
    assert_eq!(tensors[0].0, "whole_box");
    assert_eq!(tensors[1].0, "pos_embed");
}

#[test]
fn fixture_key_errors() {
    let shared = require_shared!();
    let path = fixture_dir(&shared).join("aomsg-tiny.pth");
    let msg = read_pth_tensors(&path, &["state_dict", "obj_embedder"]).unwrap_err().to_string();
    assert!(msg.contains("\"frozen\""), "{msg}");
    let msg = read_pth_tensors(&path, &["state_dict", "box_matcher"]).unwrap_err().to_string();
    assert!(msg.contains("\"No param\""), "{msg}");
    let err = read_pth_tensors(&path, &["nope"]).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("\"nope\"") && msg.contains("state_dict") && msg.contains("optimizer"), "{msg}");
    assert_eq!(
        list_keys(&path, &["state_dict"]).unwrap(),
        ["box_matcher", "obj_embedder", "place_embedder", "association_model"]
    );
}

/// torch numbers storages in the order it meets them, so the model's 48 come first; with every
/// later (optimizer) storage removed the model must still load: they are never read.
#[test]
fn fixture_reads_only_the_selected_storages() {
    let shared = require_shared!();
    let entries = read_zip(&fixture_dir(&shared).join("aomsg-tiny.pth"));
    let optimizer_storage =
        |name: &str| name.rsplit_once("/data/").and_then(|(_, k)| k.parse::<usize>().ok()).is_some_and(|k| k >= 48);
    let kept: Vec<_> = entries.iter().filter(|(n, _)| !optimizer_storage(n)).cloned().collect();
    assert!(kept.len() < entries.len(), "the fixture should have optimizer storages");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model-only.pth");
    write_zip(&path, &kept);
    assert_eq!(read_pth_tensors(&path, MODEL_PATH).unwrap().len(), 48);
    assert!(matches!(read_pth_tensors(&path, &["optimizer", "state", "0"]), Err(PthError::KeyNotFound { .. })));
}

#[test]
fn fixture_truncations_and_non_zip_are_errors() {
    let shared = require_shared!();
    let bytes = std::fs::read(fixture_dir(&shared).join("aomsg-tiny.pth")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cut.pth");
    let mut rng = Rng(42);
    let mut lengths: Vec<usize> = (0..200).map(|_| rng.below(bytes.len())).collect();
    lengths.extend([0, 1, 4, 22, 100, bytes.len() - 22, bytes.len() - 1]);
    for len in lengths {
        std::fs::write(&path, &bytes[..len]).unwrap();
        assert!(read_pth_tensors(&path, MODEL_PATH).is_err(), "truncated at {len}");
    }
    // Random bytes in place of the archive.
    let noise: Vec<u8> = (0..4096).map(|_| rng.next() as u8).collect();
    std::fs::write(&path, &noise).unwrap();
    assert!(matches!(read_pth_tensors(&path, MODEL_PATH), Err(PthError::NotAZip { .. })));
}

#[test]
fn fixture_pickle_corruption_never_panics() {
    let shared = require_shared!();
    let entries = read_zip(&fixture_dir(&shared).join("aomsg-tiny.pth"));
    let pkl = entries.iter().position(|(n, _)| n.ends_with("/data.pkl")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("flipped.pth");
    let mut rng = Rng(7);
    let mut outcomes = [0usize; 2];
    for round in 0..300 {
        let mut entries = entries.clone();
        let pickle = &mut entries[pkl].1;
        if round % 3 == 0 {
            // Truncated pickle inside an intact zip: always an error.
            let len = rng.below(pickle.len());
            pickle.truncate(len);
        } else {
            for _ in 0..1 + rng.below(4) {
                let i = rng.below(pickle.len());
                pickle[i] ^= 1 << rng.below(8);
            }
        }
        let truncated = round % 3 == 0;
        write_zip(&path, &entries);
        let result = read_pth_tensors(&path, MODEL_PATH);
        if truncated {
            assert!(result.is_err(), "round {round}: truncated pickle accepted");
        }
        outcomes[result.is_ok() as usize] += 1;
    }
    eprintln!("byte flips: {} errors, {} still readable", outcomes[0], outcomes[1]);
}

// ---------------------------------------------------------------------------------------------
// Why this crate keeps its own reader: candle's `candle_core::pickle` on the same inputs
// ---------------------------------------------------------------------------------------------

/// candle's reader looks one key deep (`read_pth_tensor_info(.., key)`), so on the published
/// nested layout (`state_dict -> association_model`) it finds no tensor and says nothing,
/// where a loader must name what is missing; and on corrupt pickles it panics or hangs where
/// ours returns an error. Both measured here on the generated checkpoint, so a candle release
/// that fixes them makes this test fail and the reader can be replaced by an adapter.
#[test]
fn candle_pickle_misses_the_nested_layout_and_panics_on_corruption() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nested.pth");
    let pickle = generated_pickle(Proto::Two);
    write_checkpoint(&path, "f", &pickle, None, &generated_storages(false));
    let ours = read_pth_tensors(&path, MODEL_PATH).unwrap();
    assert!(!ours.is_empty());
    let candle_infos = candle_core::pickle::read_pth_tensor_info(&path, false, Some("state_dict")).unwrap_or_default();
    let candle_names: Vec<String> = candle_infos.iter().map(|t| t.name.clone()).collect();
    let ours_found = ours.len();
    eprintln!("nested layout: ours {ours_found} tensors, candle {} ({candle_names:?})", candle_names.len());

    let mut rng = Rng(0x5eed);
    let (mut candle_panics, mut our_panics) = (0usize, 0usize);
    let rounds = 2000;
    for _ in 0..rounds {
        let mut bad = pickle.clone();
        for _ in 0..1 + rng.below(3) {
            let i = rng.below(bad.len());
            bad[i] = rng.next() as u8;
        }
        let candle = std::panic::catch_unwind(|| {
            let mut stack = candle_core::pickle::Stack::empty();
            let _ = stack.read_loop(&mut std::io::Cursor::new(&bad)).and_then(|_| stack.finalize());
        });
        candle_panics += candle.is_err() as usize;
        write_checkpoint(&path, "f", &bad, None, &generated_storages(false));
        our_panics += std::panic::catch_unwind(|| read_pth_tensors(&path, MODEL_PATH)).is_err() as usize;
    }
    eprintln!("{rounds} corrupted pickles: candle panicked {candle_panics} times, ours {our_panics}");
    assert_eq!(our_panics, 0);
    assert!(
        candle_names.len() < ours_found || candle_panics > 0,
        "candle's reader now reads the nested layout and survives corruption: replace src/model/weights/pth.rs by an adapter"
    );
}
