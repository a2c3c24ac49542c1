//! Reading PyTorch checkpoints (`torch.save` zip archives) without Python.
//!
//! A zip checkpoint holds `<archive>/data.pkl` (a pickle of the saved object, whose tensors are
//! persistent ids pointing at `<archive>/data/<key>` storages) plus the raw storages. candle's
//! pickle VM (`candle_core::pickle`) decodes the object; this module picks one entry of the
//! top-level dict (`state_dict` for a GR-1 snapshot, `model` for MAE, none for a flat
//! `pytorch_model.bin`), reads its tensors, and explains every file it cannot read: legacy
//! non-zip pickles (torch < 1.6 or `_use_new_zipfile_serialization=False`), TorchScript archives
//! (OpenAI's `ViT-B-32.pt`), truncated archives, a missing entry.
//!
//! [`write_torch`] writes the same format (pickle protocol 2, one stored, 64-byte aligned record
//! per tensor), so weights can go back to the official PyTorch code with `torch.load`.

use std::collections::BTreeMap;
use std::io::Read as _;
use std::path::Path;

use candle_core::pickle::{Object, Stack};
use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};

/// The tensors of one entry of a checkpoint.
#[derive(Debug, Default)]
pub struct TorchEntry {
    /// The tensors, by state-dict key.
    pub tensors: BTreeMap<String, Tensor>,
    /// Keys whose values are not tensors gr1 can read (with the reason).
    pub skipped: Vec<String>,
    /// The top-level keys of the file (for messages).
    pub top_level_keys: Vec<String>,
}

fn format_err(path: &Path, message: impl Into<String>) -> Error {
    Error::Format {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Whether a file starts like a zip archive (a `torch.save` file of torch >= 1.6).
pub fn looks_like_zip(path: &Path) -> bool {
    let mut magic = [0u8; 4];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut magic))
        .map(|_| &magic == b"PK\x03\x04")
        .unwrap_or(false)
}

/// Whether a file starts with a pickle protocol marker (a legacy, non-zip `torch.save` file).
pub fn looks_like_pickle(path: &Path) -> bool {
    let mut magic = [0u8; 2];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut magic))
        .map(|_| magic[0] == 0x80 && magic[1] <= 5)
        .unwrap_or(false)
}

/// Reads the state dict of the PyTorch zip checkpoint at `path`: the value of the first of
/// `entries` that the top-level dict has (e.g. `state_dict`, `model`), else the top-level dict
/// itself (a flat `pytorch_model.bin`).
pub fn read_torch(path: &Path, entries: &[&str]) -> Result<TorchEntry> {
    let io = |e: std::io::Error| Error::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let mut magic = [0u8; 4];
    let n = std::fs::File::open(path)
        .map_err(io)?
        .read(&mut magic)
        .map_err(io)?;
    if n < 4 {
        return Err(format_err(
            path,
            "empty or truncated file (not a PyTorch checkpoint)",
        ));
    }
    if &magic != b"PK\x03\x04" {
        if magic[0] == 0x80 && magic[1] <= 5 {
            return Err(format_err(
                path,
                "a legacy (non-zip) PyTorch pickle, as written by torch < 1.6 or with \
                 _use_new_zipfile_serialization=False; re-save it with a current torch: \
                 `torch.save(torch.load(path, map_location='cpu'), new_path)`",
            ));
        }
        return Err(format_err(
            path,
            "not a PyTorch checkpoint (expected a zip archive written by torch.save)",
        ));
    }
    let file = std::fs::File::open(path).map_err(io)?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file)).map_err(|e| {
        format_err(
            path,
            format!("truncated or damaged zip archive ({e}); download the file again"),
        )
    })?;
    let names: Vec<String> = zip
        .file_names()
        .filter_map(|n| n.ok())
        .map(|n| n.into_owned())
        .collect();
    if names
        .iter()
        .any(|n| n.ends_with("/constants.pkl") || n.contains("/code/"))
    {
        return Err(format_err(
            path,
            "a TorchScript archive (like OpenAI's ViT-B-32.pt), which gr1 cannot read; use the \
             hub weights (--clip hub) or export the state dict with `torch.save(model.state_dict(), p)`",
        ));
    }
    let pkl = names
        .iter()
        .find(|n| n.ends_with("data.pkl"))
        .ok_or_else(|| {
            format_err(
                path,
                "zip archive without data.pkl: not a torch.save checkpoint",
            )
        })?
        .clone();
    let dir = Path::new(pkl.strip_suffix(".pkl").expect("ends with .pkl")).to_path_buf();
    let limits = gr1_io::Limits::default();
    let object = {
        let bytes = gr1_io::read_member(&mut zip, &pkl, limits.max_bytes)
            .map_err(|e| format_err(path, format!("{pkl}: {e}")))?;
        // candle's pickle VM recurses over nesting and copies memo references: bound both first.
        gr1_io::pickle::check(&bytes, &limits)
            .map_err(|e| format_err(path, format!("{pkl}: {e}")))?;
        let mut reader = std::io::Cursor::new(bytes);
        let mut stack = Stack::empty();
        stack
            .read_loop(&mut reader)
            .map_err(|e| format_err(path, format!("cannot decode {pkl}: {e}")))?;
        stack
            .finalize()
            .map_err(|e| format_err(path, format!("cannot decode {pkl}: {e}")))?
    };
    let top = match object {
        Object::Dict(items) => items,
        _ => {
            return Err(format_err(
                path,
                "the saved object is not a dict of tensors",
            ))
        }
    };
    let key_name = |k: &Object| match k {
        Object::Unicode(s) => s.clone(),
        other => format!("{other:?}"),
    };
    let top_level_keys: Vec<String> = top.iter().map(|(k, _)| key_name(k)).collect();
    let chosen = entries
        .iter()
        .find(|e| top_level_keys.iter().any(|k| k == *e))
        .copied();
    let state = match chosen {
        None => top,
        Some(entry) => match top
            .into_iter()
            .find(|(k, _)| matches!(k, Object::Unicode(s) if s == entry))
        {
            Some((_, Object::Dict(items))) => items,
            _ => {
                return Err(format_err(
                    path,
                    format!("entry `{entry}` is not a dict of tensors"),
                ))
            }
        },
    };
    let mut out = TorchEntry {
        top_level_keys,
        ..Default::default()
    };
    for (key, value) in state {
        let name = key_name(&key);
        match value.into_tensor_info(key, &dir) {
            Ok(Some(info)) => {
                let t = read_storage(&mut zip, &info)
                    .map_err(|e| format_err(path, format!("tensor `{name}`: {e}")))?;
                out.tensors.insert(name, t);
            }
            Ok(None) => out.skipped.push(format!("{name} (not a tensor)")),
            Err(e) => out.skipped.push(format!("{name} ({e})")),
        }
    }
    if out.tensors.is_empty() {
        let wanted = if entries.is_empty() {
            "at the top level".to_string()
        } else {
            format!("in an entry [{}] or at the top level", entries.join(", "))
        };
        return Err(format_err(
            path,
            format!(
                "found no tensors {wanted}; the file's top-level keys are [{}]",
                out.top_level_keys.join(", ")
            ),
        ));
    }
    Ok(out)
}

fn read_storage<R: std::io::Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    info: &candle_core::pickle::TensorInfo,
) -> std::result::Result<Tensor, String> {
    let layout = &info.layout;
    let dims = layout.dims().to_vec();
    let fortran = layout.is_fortran_contiguous() && dims.len() > 1;
    if !layout.is_contiguous() && !fortran {
        return Err(format!(
            "non-contiguous storage (strides {:?}); save a .contiguous() copy",
            layout.stride()
        ));
    }
    // The tensor's bytes, checked against the storage before anything is allocated for them.
    let need = gr1_io::bytes_of(&dims, info.dtype.size_in_bytes())
        .ok_or_else(|| format!("shape {dims:?} overflows the address space"))?;
    let storage = gr1_io::read_member(zip, &info.path, gr1_io::Limits::default().max_bytes)
        .map_err(|e| format!("storage {}: {e}", info.path))?;
    // candle's pickle reader stores the storage offset already scaled to bytes.
    let skip = layout.start_offset();
    let bytes = skip
        .checked_add(need)
        .and_then(|end| storage.get(skip..end))
        .ok_or_else(|| {
            format!(
                "storage {} holds {} bytes, the tensor needs {need} from byte {skip}",
                info.path,
                storage.len()
            )
        })?;
    let stored: Vec<usize> = if fortran {
        dims.iter().rev().copied().collect()
    } else {
        dims.clone()
    };
    let t = Tensor::from_raw_buffer(bytes, info.dtype, &stored, &Device::Cpu)
        .map_err(|e| e.to_string())?;
    if fortran {
        let perm: Vec<usize> = (0..dims.len()).rev().collect();
        t.permute(perm)
            .and_then(|t| t.contiguous())
            .map_err(|e| e.to_string())
    } else {
        Ok(t)
    }
}

fn storage_class(dtype: DType) -> Option<&'static str> {
    Some(match dtype {
        DType::F32 => "FloatStorage",
        DType::F64 => "DoubleStorage",
        DType::F16 => "HalfStorage",
        DType::BF16 => "BFloat16Storage",
        DType::U8 => "ByteStorage",
        DType::I64 => "LongStorage",
        _ => return None,
    })
}

/// A minimal protocol-2 pickle writer for `torch.save`'s object layout.
struct Pickle(Vec<u8>);

impl Pickle {
    fn op(&mut self, code: u8) {
        self.0.push(code);
    }
    fn str(&mut self, s: &str) {
        self.op(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
    }
    fn global(&mut self, module: &str, name: &str) {
        self.op(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
    }
    fn int(&mut self, v: usize) {
        match u8::try_from(v) {
            Ok(b) => {
                self.op(b'K');
                self.0.push(b);
            }
            Err(_) => {
                self.op(b'J');
                self.0.extend((v as i32).to_le_bytes());
            }
        }
    }
    fn tuple(&mut self, items: &[usize]) {
        if items.is_empty() {
            self.op(b')');
            return;
        }
        self.op(b'(');
        for &v in items {
            self.int(v);
        }
        self.op(b't');
    }
    fn ordered_dict(&mut self) {
        self.global("collections", "OrderedDict");
        self.op(b')');
        self.op(b'R');
    }
}

/// Writes `tensors` as a `torch.save` zip checkpoint: `{entry: OrderedDict(tensors)}`, or the
/// bare `OrderedDict` when `entry` is None. Written to a temporary file and renamed.
pub fn write_torch(
    path: &Path,
    entry: Option<&str>,
    tensors: &BTreeMap<String, Tensor>,
) -> Result<()> {
    let err = |m: String| format_err(path, m);
    let archive = path
        .file_stem()
        .and_then(|s| s.to_str())
        .filter(|s| !s.is_empty() && s.is_ascii())
        .unwrap_or("archive")
        .to_string();
    let mut p = Pickle(vec![0x80, 2]);
    if let Some(entry) = entry {
        p.op(b'}');
        p.str(entry);
    }
    p.ordered_dict();
    let mut records = Vec::new();
    if !tensors.is_empty() {
        p.op(b'(');
    }
    for (i, (name, t)) in tensors.iter().enumerate() {
        let class = storage_class(t.dtype()).ok_or_else(|| {
            err(format!(
                "tensor `{name}`: dtype {:?} has no PyTorch storage here",
                t.dtype()
            ))
        })?;
        let dims = t.dims().to_vec();
        let strides: Vec<usize> = (0..dims.len())
            .map(|d| dims[d + 1..].iter().product())
            .collect();
        p.str(name);
        p.global("torch._utils", "_rebuild_tensor_v2");
        p.op(b'(');
        p.op(b'(');
        p.str("storage");
        p.global("torch", class);
        p.str(&i.to_string());
        p.str("cpu");
        p.int(t.elem_count());
        p.op(b't');
        p.op(b'Q');
        p.int(0);
        p.tuple(&dims);
        p.tuple(&strides);
        p.op(0x89); // requires_grad = False
        p.ordered_dict(); // backward hooks
        p.op(b't');
        p.op(b'R');
        records.push((i.to_string(), t));
    }
    if !tensors.is_empty() {
        p.op(b'u');
    }
    if entry.is_some() {
        p.op(b's');
    }
    p.op(b'.');

    let tmp = path.with_extension("tmp");
    let io = |e: std::io::Error| Error::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let file = std::fs::File::create(&tmp).map_err(io)?;
    let mut zip = zip::ZipWriter::new(std::io::BufWriter::new(file));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .large_file(true)
        .with_alignment(64);
    let zerr = |e: zip::result::ZipError| err(format!("cannot write the zip archive: {e}"));
    use std::io::Write as _;
    zip.start_file(format!("{archive}/data.pkl"), opts)
        .map_err(zerr)?;
    zip.write_all(&p.0).map_err(io)?;
    zip.start_file(format!("{archive}/byteorder"), opts)
        .map_err(zerr)?;
    zip.write_all(b"little").map_err(io)?;
    for (key, t) in records {
        zip.start_file(format!("{archive}/data/{key}"), opts)
            .map_err(zerr)?;
        let bytes = tensor_bytes(t).map_err(|e| err(format!("tensor {key}: {e}")))?;
        zip.write_all(&bytes).map_err(io)?;
    }
    zip.start_file(format!("{archive}/version"), opts)
        .map_err(zerr)?;
    zip.write_all(b"3\n").map_err(io)?;
    let inner = zip.finish().map_err(zerr)?;
    let file = inner.into_inner().map_err(|e| io(e.into_error()))?;
    file.sync_all().map_err(io)?;
    drop(file);
    std::fs::rename(&tmp, path).map_err(io)
}

fn tensor_bytes(t: &Tensor) -> candle_core::Result<Vec<u8>> {
    let t = t.flatten_all()?;
    Ok(match t.dtype() {
        DType::F32 => t
            .to_vec1::<f32>()?
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
        DType::F64 => t
            .to_vec1::<f64>()?
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
        DType::F16 => t
            .to_vec1::<half::f16>()?
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
        DType::BF16 => t
            .to_vec1::<half::bf16>()?
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
        DType::U8 => t.to_vec1::<u8>()?,
        DType::I64 => t
            .to_vec1::<i64>()?
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
        other => candle_core::bail!("unsupported dtype {other:?}"),
    })
}
