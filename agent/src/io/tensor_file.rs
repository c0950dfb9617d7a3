//! safetensors files: named little-endian tensors with string metadata, written atomically and
//! read with every offset and shape checked. Demonstrations (`demos`) and checkpoints
//! (`checkpoint`) are both such files, so Python reads them with NumPy alone.
//!
//! Layout: an 8-byte little-endian header length, a JSON header (`{name: {dtype, shape,
//! data_offsets}, "__metadata__": {str: str}}`, padded with spaces to 8 bytes), then the data.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use serde_json::{Value as Json, json};

use crate::error::{Error, Result};

/// Builds a file in memory; [`TensorWriter::save`] writes it atomically.
#[derive(Default)]
pub struct TensorWriter {
    metadata: BTreeMap<String, String>,
    tensors: Vec<(String, &'static str, Vec<usize>, Vec<u8>)>,
}

impl TensorWriter {
    /// An empty file.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a metadata entry.
    pub fn meta(&mut self, key: &str, value: impl Into<String>) -> &mut Self {
        self.metadata.insert(key.to_string(), value.into());
        self
    }

    /// Adds an F64 tensor; `values.len()` must be the product of `shape`.
    pub fn f64(&mut self, name: &str, shape: &[usize], values: &[f64]) -> &mut Self {
        debug_assert_eq!(values.len(), shape.iter().product::<usize>());
        self.tensors.push((name.into(), "F64", shape.to_vec(), values.iter().flat_map(|v| v.to_le_bytes()).collect()));
        self
    }

    /// Adds an I64 tensor.
    pub fn i64(&mut self, name: &str, shape: &[usize], values: &[i64]) -> &mut Self {
        debug_assert_eq!(values.len(), shape.iter().product::<usize>());
        self.tensors.push((name.into(), "I64", shape.to_vec(), values.iter().flat_map(|v| v.to_le_bytes()).collect()));
        self
    }

    /// Writes to a temporary file next to `path` and renames it over `path`, so a failure or a
    /// kill leaves either the old file or the new one, never a part.
    pub fn save(&self, path: &Path) -> Result<()> {
        let file_err = |e: std::io::Error| Error::File { path: path.display().to_string(), reason: e.to_string() };
        let mut header = serde_json::Map::new();
        let mut offset = 0usize;
        for (name, dtype, shape, bytes) in &self.tensors {
            header.insert(
                name.clone(),
                json!({"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + bytes.len()]}),
            );
            offset += bytes.len();
        }
        header.insert("__metadata__".into(), json!(self.metadata));
        let mut head = Json::Object(header).to_string().into_bytes();
        while !head.len().is_multiple_of(8) {
            head.push(b' ');
        }
        let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let name = path.file_name().ok_or_else(|| Error::File {
            path: path.display().to_string(),
            reason: "expected a file path, e.g. demos.safetensors".into(),
        })?;
        let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
        let write = || -> std::io::Result<()> {
            let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
            f.write_all(&(head.len() as u64).to_le_bytes())?;
            f.write_all(&head)?;
            for (_, _, _, bytes) in &self.tensors {
                f.write_all(bytes)?;
            }
            f.into_inner().map_err(|e| e.into_error())?.sync_all()?;
            std::fs::rename(&tmp, path)
        };
        write().map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            file_err(e)
        })
    }
}

/// A file read into memory with its header parsed; tensors are decoded on request.
pub struct TensorReader {
    path: String,
    header: serde_json::Map<String, Json>,
    metadata: serde_json::Map<String, Json>,
    data: Vec<u8>,
    start: usize,
}

impl TensorReader {
    /// Reads `path` and checks the header; `format` must match the `format` metadata entry.
    pub fn open(path: &Path, format: &str) -> Result<TensorReader> {
        let p = path.display().to_string();
        let bad = |reason: String| Error::File { path: p.clone(), reason };
        let data = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        if data.len() < 8 {
            return Err(bad(format!(
                "{} bytes is too short for a safetensors file; the file is truncated",
                data.len()
            )));
        }
        let hlen = u64::from_le_bytes(data[..8].try_into().expect("8 bytes")) as usize;
        if hlen > data.len() - 8 {
            return Err(bad(format!(
                "header of {hlen} bytes does not fit in the {} bytes after the length; the file is truncated or not safetensors",
                data.len() - 8
            )));
        }
        let mut header: serde_json::Map<String, Json> = serde_json::from_slice(&data[8..8 + hlen])
            .map_err(|e| bad(format!("header is not a JSON object ({e}); expected a safetensors header")))?;
        let metadata = match header.remove("__metadata__") {
            Some(Json::Object(m)) => m,
            _ => return Err(bad(format!("no __metadata__; expected a {format} file"))),
        };
        let r = TensorReader { path: p, header, metadata, data, start: 8 + hlen };
        let f = r.meta("format")?;
        if f != format {
            return Err(r.bad(format!("format is {f:?}; expected {format:?}")));
        }
        Ok(r)
    }

    /// An error about this file.
    pub fn bad(&self, reason: String) -> Error {
        Error::File { path: self.path.clone(), reason }
    }

    /// A metadata string.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata.get(key).and_then(Json::as_str).ok_or_else(|| self.bad(format!("metadata has no string {key:?}")))
    }

    /// A metadata entry parsed as an integer.
    pub fn meta_usize(&self, key: &str) -> Result<usize> {
        self.meta(key)?.parse().map_err(|_| self.bad(format!("metadata {key:?} is not a non-negative integer")))
    }

    fn raw(&self, name: &str, dtype: &str) -> Result<(Vec<usize>, &[u8])> {
        let e = self.header.get(name).ok_or_else(|| self.bad(format!("tensor {name:?} is missing")))?;
        if e.get("dtype").and_then(Json::as_str) != Some(dtype) {
            return Err(self.bad(format!(
                "tensor {name:?} has dtype {}; expected {dtype}",
                e.get("dtype").unwrap_or(&Json::Null)
            )));
        }
        let shape: Vec<usize> = e
            .get("shape")
            .and_then(|s| serde_json::from_value(s.clone()).ok())
            .ok_or_else(|| self.bad(format!("tensor {name:?} has no valid shape")))?;
        let off: [usize; 2] = e
            .get("data_offsets")
            .and_then(|s| serde_json::from_value(s.clone()).ok())
            .ok_or_else(|| self.bad(format!("tensor {name:?} has no valid data_offsets")))?;
        let numel = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if off[1] < off[0] || numel.and_then(|n| n.checked_mul(8)) != Some(off[1] - off[0]) {
            return Err(
                self.bad(format!("tensor {name:?}: offsets {off:?} do not hold shape {shape:?} of 8-byte values"))
            );
        }
        let data = &self.data[self.start..];
        if off[1] > data.len() {
            return Err(self.bad(format!(
                "tensor {name:?} ends at byte {} of the data but there are only {}; the file is truncated",
                off[1],
                data.len()
            )));
        }
        Ok((shape, &data[off[0]..off[1]]))
    }

    /// An F64 tensor of shape `want` (or any shape when `None`), checked finite.
    pub fn f64(&self, name: &str, want: Option<&[usize]>) -> Result<(Vec<usize>, Vec<f64>)> {
        let (shape, b) = self.raw(name, "F64")?;
        if let Some(w) = want
            && shape != w
        {
            return Err(self.bad(format!("tensor {name:?} has shape {shape:?}; the metadata implies {w:?}")));
        }
        let v: Vec<f64> = b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(self.bad(format!("tensor {name:?} entry {i} is {}; expected finite values", v[i])));
        }
        Ok((shape, v))
    }

    /// An I64 tensor.
    pub fn i64(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>)> {
        let (shape, b) = self.raw(name, "I64")?;
        Ok((shape, b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()))
    }
}
