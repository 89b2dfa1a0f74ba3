//! The `torch.save` zip container: `<name>/data.pkl` (the pickled payload), `<name>/data/<key>`
//! (the raw storages) and `<name>/byteorder`; tensors are rebuilt from their
//! `_rebuild_tensor_v2(storage, offset, size, stride, ...)` records without running anything.

use std::cell::RefCell;
use std::io::{Cursor, Read};

use candle_core::{DType, Device, Tensor};

use super::pickle::{Node, Pickle, Value};

/// An opened `torch.save` archive with its payload decoded.
pub struct TorchArchive {
    /// The folder inside the zip that holds `data.pkl` (e.g. `archive/`).
    prefix: String,
    /// Storages are read on demand, so optimizer state and unused state_dicts cost nothing.
    zip: RefCell<zip::ZipArchive<Cursor<Vec<u8>>>>,
    pub pickle: Pickle,
}

fn read_entry(zip: &mut zip::ZipArchive<Cursor<Vec<u8>>>, name: &str) -> Result<Vec<u8>, String> {
    let f = zip
        .by_name(name)
        .map_err(|e| format!("cannot open `{name}` in the zip (truncated file?): {e}"))?;
    if f.size() > MAX_PICKLE {
        return Err(format!(
            "`{name}` is implausibly large ({} bytes)",
            f.size()
        ));
    }
    drop(f);
    read_entry_limited(zip, name, MAX_PICKLE)
}

/// Reads at most `limit` bytes of an entry (a storage is read only as far as its tensor needs).
fn read_entry_limited(
    zip: &mut zip::ZipArchive<Cursor<Vec<u8>>>,
    name: &str,
    limit: u64,
) -> Result<Vec<u8>, String> {
    let f = zip
        .by_name(name)
        .map_err(|e| format!("cannot open `{name}` in the zip (truncated file?): {e}"))?;
    let mut buf = Vec::with_capacity(f.size().min(limit).min(1 << 28) as usize);
    f.take(limit)
        .read_to_end(&mut buf)
        .map_err(|e| format!("cannot read `{name}` (truncated file?): {e}"))?;
    Ok(buf)
}

/// Largest tensor accepted (16 GiB).
const MAX_TENSOR_BYTES: usize = 1 << 34;

/// Largest tensor accepted from a view that repeats storage elements (a stride 0 or overlapping
/// strides): its size is only declared, not backed by bytes in the file (256 MiB).
const MAX_EXPANDED_BYTES: usize = 1 << 28;

/// Largest `data.pkl` accepted (the pickle of a huge model is still only megabytes).
const MAX_PICKLE: u64 = 1 << 30;

impl TorchArchive {
    /// Reads the archive fully into memory. Errors are plain messages; the caller adds the path.
    pub fn read(bytes: Vec<u8>) -> Result<Self, String> {
        let mut zip = zip::ZipArchive::new(Cursor::new(bytes)).map_err(|e| {
            format!("not a torch.save zip archive ({e}); is the file truncated, or a legacy (pre-1.6) torch checkpoint?")
        })?;
        let names: Vec<String> = zip
            .file_names()
            .map(|n| n.map(|n| n.into_owned()))
            .collect::<Result<_, _>>()
            .map_err(|e| format!("unreadable zip entry name: {e}"))?;
        let pkl = names
            .iter()
            .filter(|n| n.ends_with("data.pkl"))
            .min_by_key(|n| n.len())
            .ok_or("the zip has no `data.pkl`: not a torch.save checkpoint")?
            .clone();
        let prefix = pkl.trim_end_matches("data.pkl").to_string();
        if let Some(bo) = names.iter().find(|n| **n == format!("{prefix}byteorder")) {
            let b = read_entry(&mut zip, bo)?;
            if b.trim_ascii() != b"little" {
                return Err(format!(
                    "storages are `{}`-endian; only little-endian checkpoints are supported",
                    String::from_utf8_lossy(&b)
                ));
            }
        }
        let data = read_entry(&mut zip, &pkl)?;
        let pickle = Pickle::parse(&data).map_err(|e| format!("`{pkl}`: {e}"))?;
        Ok(Self {
            prefix,
            zip: RefCell::new(zip),
            pickle,
        })
    }

    /// Whether `v` is a pickled tensor record.
    pub fn is_tensor(&self, v: &Value) -> bool {
        matches!(
            self.pickle.class_of(v),
            Some((
                "torch._utils",
                "_rebuild_tensor_v2"
                    | "_rebuild_tensor"
                    | "_rebuild_parameter"
                    | "_rebuild_parameter_with_state"
            )) | Some(("torch._tensor", "_rebuild_from_type_v2"))
        )
    }

    /// Rebuilds the tensor `v` describes (floating storages become f32).
    pub fn tensor(&self, v: &Value) -> Result<Tensor, String> {
        let pk = &self.pickle;
        let Some(Node::Object { callable, args, .. }) = pk.node(v) else {
            return Err("not a tensor record".into());
        };
        let Value::Global { module, name } = callable else {
            return Err("not a tensor record".into());
        };
        let argv = pk
            .seq(args)
            .ok_or("tensor record without an argument tuple")?;
        match (module.as_str(), name.as_str()) {
            ("torch._utils", "_rebuild_parameter" | "_rebuild_parameter_with_state") => {
                self.tensor(argv.first().ok_or("empty _rebuild_parameter")?)
            }
            ("torch._tensor", "_rebuild_from_type_v2") => {
                // (func, new_type, args, state): rebuild func(*args)
                let inner_args = argv.get(2).ok_or("short _rebuild_from_type_v2")?;
                let inner = pk.seq(inner_args).ok_or("bad _rebuild_from_type_v2 args")?;
                self.rebuild_v2(inner)
            }
            ("torch._utils", "_rebuild_tensor_v2" | "_rebuild_tensor") => self.rebuild_v2(argv),
            (m, n) => Err(format!("`{m}.{n}` is not a tensor constructor")),
        }
    }

    /// `(storage, storage_offset, size, stride, ...)`.
    fn rebuild_v2(&self, argv: &[Value]) -> Result<Tensor, String> {
        let pk = &self.pickle;
        let [storage, offset, size, stride, ..] = argv else {
            return Err("short _rebuild_tensor_v2 arguments".into());
        };
        let Some(Node::Persistent(pid)) = pk.node(storage) else {
            return Err("tensor storage is not a persistent reference".into());
        };
        // ('storage', storage_type, key, location, numel)
        let pid = pk.seq(pid).ok_or("bad storage reference")?;
        let (stype, key) = match pid {
            [Value::Str(tag), stype, Value::Str(key), ..] if tag == "storage" => (stype, key),
            _ => return Err("bad storage reference".into()),
        };
        let stype_name = match stype {
            Value::Global { name, .. } => name.clone(),
            // new-style: the storage type is `torch.UntypedStorage` and dtype comes separately
            other => format!("{other:?}"),
        };
        let (dtype, elem) = match stype_name.as_str() {
            "FloatStorage" => (DType::F32, 4),
            "DoubleStorage" => (DType::F64, 8),
            "HalfStorage" => (DType::F16, 2),
            "BFloat16Storage" => (DType::BF16, 2),
            "LongStorage" => (DType::I64, 8),
            "ByteStorage" | "BoolStorage" => (DType::U8, 1),
            other => return Err(format!("unsupported storage type `{other}`")),
        };
        let as_usize = |v: &Value| match v {
            Value::Int(i) if *i >= 0 => Ok(*i as usize),
            other => Err(format!("expected a non-negative integer, found {other:?}")),
        };
        let offset = as_usize(offset)?;
        let size: Vec<usize> = pk
            .seq(size)
            .ok_or("tensor size is not a tuple")?
            .iter()
            .map(as_usize)
            .collect::<Result<_, _>>()?;
        let stride: Vec<usize> = pk
            .seq(stride)
            .ok_or("tensor stride is not a tuple")?
            .iter()
            .map(as_usize)
            .collect::<Result<_, _>>()?;
        if size.len() != stride.len() {
            return Err("tensor size and stride differ in rank".into());
        }
        // bytes the view spans, with overflow checks (sizes come from the file)
        let overflow = || format!("tensor {size:?} / {stride:?} is too large");
        let numel = size
            .iter()
            .try_fold(1usize, |n, s| n.checked_mul(*s))
            .ok_or_else(overflow)?;
        if numel == 0 {
            return finish(&[], dtype, &size);
        }
        let last = size
            .iter()
            .zip(&stride)
            .try_fold(offset, |acc, (s, st)| {
                (s - 1).checked_mul(*st)?.checked_add(acc)
            })
            .ok_or_else(overflow)?;
        let need = last
            .checked_add(1)
            .and_then(|n| n.checked_mul(elem))
            .filter(|n| *n <= MAX_TENSOR_BYTES)
            .ok_or_else(overflow)?;
        let out_len = numel
            .checked_mul(elem)
            .filter(|n| *n <= MAX_TENSOR_BYTES)
            .ok_or_else(overflow)?;
        if out_len > need && out_len > MAX_EXPANDED_BYTES {
            return Err(format!(
                "tensor {size:?} / {stride:?} repeats its storage's {need} bytes into {out_len} \
                 bytes (more than the {MAX_EXPANDED_BYTES} accepted for such views)"
            ));
        }
        let name = format!("{}data/{key}", self.prefix);
        let data = read_entry_limited(&mut self.zip.borrow_mut(), &name, need as u64)?;
        if data.len() < need {
            return Err(format!(
                "storage `{key}` holds {} bytes, the tensor {size:?} needs {need} (truncated file?)",
                data.len()
            ));
        }
        let mut out = Vec::with_capacity(out_len);
        {
            let contiguous = size
                .iter()
                .zip(&stride)
                .rev()
                .try_fold(1usize, |want, (s, st)| {
                    (*s == 1 || *st == want).then_some(want * s)
                })
                .is_some();
            if contiguous {
                out.extend_from_slice(&data[offset * elem..(offset + numel) * elem]);
                return finish(&out, dtype, &size);
            }
            // walk the strided view in row-major order
            let mut idx = vec![0usize; size.len()];
            for _ in 0..numel {
                let at = offset + idx.iter().zip(&stride).map(|(i, s)| i * s).sum::<usize>();
                out.extend_from_slice(&data[at * elem..(at + 1) * elem]);
                for d in (0..idx.len()).rev() {
                    idx[d] += 1;
                    if idx[d] < size[d] {
                        break;
                    }
                    idx[d] = 0;
                }
            }
        }
        finish(&out, dtype, &size)
    }
}

fn finish(raw: &[u8], dtype: DType, size: &[usize]) -> Result<Tensor, String> {
    let t = Tensor::from_raw_buffer(raw, dtype, size, &Device::Cpu)
        .map_err(|e| format!("cannot build tensor: {e}"))?;
    if dtype.is_float() && dtype != DType::F32 {
        t.to_dtype(DType::F32).map_err(|e| e.to_string())
    } else {
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    /// A torch.save-like zip holding one tensor record with the given size / stride / offset.
    fn archive(offset: u8, size: (u8, u8), stride: (u8, u8), storage: &[f32]) -> Vec<u8> {
        let dims = [b'K', size.0, b'K', size.1, 0x86];
        let strides = [b'K', stride.0, b'K', stride.1, 0x86];
        archive_ops(offset, &dims, &strides, storage)
    }

    /// [`archive`] with the size and stride tuples given as pickle opcodes.
    fn archive_ops(offset: u8, size: &[u8], stride: &[u8], storage: &[f32]) -> Vec<u8> {
        let mut p: Vec<u8> = b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(".to_vec();
        p.extend_from_slice(b"(X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x000");
        p.extend_from_slice(b"X\x03\x00\x00\x00cpuK");
        p.push(storage.len() as u8);
        p.extend_from_slice(b"tQK");
        p.push(offset);
        p.extend_from_slice(size);
        p.extend_from_slice(stride);
        p.extend_from_slice(b"\x89ccollections\nOrderedDict\n)RtR.");
        let mut z = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let o = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        z.start_file("archive/data.pkl", o).unwrap();
        z.write_all(&p).unwrap();
        z.start_file("archive/byteorder", o).unwrap();
        z.write_all(b"little").unwrap();
        z.start_file("archive/data/0", o).unwrap();
        for v in storage {
            z.write_all(&v.to_le_bytes()).unwrap();
        }
        z.finish().unwrap().into_inner()
    }

    #[test]
    fn strided_and_offset_views_are_rebuilt() {
        let data: Vec<f32> = (0..7).map(|i| i as f32).collect();
        // a transposed (2, 3) view: element [i][j] = storage[i + 2 j]
        let a = TorchArchive::read(archive(0, (2, 3), (1, 2), &data)).unwrap();
        assert!(a.is_tensor(&a.pickle.root));
        let t = a.tensor(&a.pickle.root).unwrap();
        assert_eq!(
            t.to_vec2::<f32>().unwrap(),
            vec![vec![0., 2., 4.], vec![1., 3., 5.]]
        );
        // contiguous with an offset
        let a = TorchArchive::read(archive(1, (2, 3), (3, 1), &data)).unwrap();
        let t = a.tensor(&a.pickle.root).unwrap();
        assert_eq!(
            t.to_vec2::<f32>().unwrap(),
            vec![vec![1., 2., 3.], vec![4., 5., 6.]]
        );
        // a view reaching past its storage is refused, not read out of bounds
        let a = TorchArchive::read(archive(2, (2, 3), (3, 1), &data)).unwrap();
        assert!(a.tensor(&a.pickle.root).unwrap_err().contains("needs"));
        // a stride-0 view of one element declared 4 GiB large is refused before allocating
        let mut size = vec![b'J'];
        size.extend_from_slice(&(1i32 << 26).to_le_bytes());
        size.extend_from_slice(&[b'K', 16, 0x86]);
        let a = TorchArchive::read(archive_ops(0, &size, b"K\x00K\x00\x86", &data)).unwrap();
        let e = a.tensor(&a.pickle.root).unwrap_err();
        assert!(e.contains("repeats"), "{e}");
        // a small one is rebuilt
        let a = TorchArchive::read(archive(1, (2, 2), (0, 0), &data)).unwrap();
        let t = a.tensor(&a.pickle.root).unwrap();
        assert_eq!(
            t.to_vec2::<f32>().unwrap(),
            vec![vec![1., 1.], vec![1., 1.]]
        );
    }
}
