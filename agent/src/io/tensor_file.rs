//! safetensors files: named little-endian tensors with string metadata, through the
//! [`safetensors`] crate (the reference implementation's Rust side), written atomically and read
//! with every offset, dtype and shape checked. Demonstrations (`demos`) and checkpoints
//! (`checkpoint`) are both such files, so Python reads them with `safetensors` or NumPy alone.
//!
//! Layout: an 8-byte little-endian header length, a JSON header (`{name: {dtype, shape,
//! data_offsets}, "__metadata__": {str: str}}`, padded with spaces to 8 bytes), then the data.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use safetensors::tensor::{Metadata, TensorInfo, TensorView};
use safetensors::{Dtype, SafeTensorError, SafeTensors};
use serde::Serialize;

use crate::error::{Error, Result};

/// Builds a file in memory; [`TensorWriter::save`] writes it atomically.
#[derive(Default)]
pub struct TensorWriter {
    metadata: BTreeMap<String, String>,
    tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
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

    /// Adds an F64 tensor; `values.len()` must be the product of `shape` ([`TensorWriter::save`]
    /// refuses the file otherwise).
    pub fn f64(&mut self, name: &str, shape: &[usize], values: &[f64]) -> &mut Self {
        self.tensors.push((
            name.into(),
            Dtype::F64,
            shape.to_vec(),
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ));
        self
    }

    /// Adds an I64 tensor.
    pub fn i64(&mut self, name: &str, shape: &[usize], values: &[i64]) -> &mut Self {
        self.tensors.push((
            name.into(),
            Dtype::I64,
            shape.to_vec(),
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ));
        self
    }

    /// The file's bytes: the crate's layout (tensors ordered by dtype, then name) with the header
    /// keys sorted. Sorting matters because the crate keeps `__metadata__` in a `HashMap`, whose
    /// order changes from process to process, while a checkpoint must be the same bytes whoever
    /// wrote it (a resumed run is compared with an uninterrupted one byte for byte).
    fn to_bytes(&self) -> std::result::Result<Vec<u8>, String> {
        let mut names = BTreeSet::new();
        for (name, ..) in &self.tensors {
            if name == "__metadata__" || !names.insert(name.as_str()) {
                return Err(format!("tensor name {name:?} is used twice or reserved; expected unique names"));
            }
        }
        let views = self
            .tensors
            .iter()
            .map(|(name, dtype, shape, bytes)| {
                TensorView::new(*dtype, shape.clone(), bytes)
                    .map(|v| (name.as_str(), v))
                    .map_err(|e| format!("tensor {name:?}: {e}"))
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        // Collected into whatever map the crate's build uses (std's or hashbrown's).
        let metadata = Some(self.metadata.iter().map(|(k, v)| (k.clone(), v.clone())).collect());
        let mut file = safetensors::serialize(views, metadata).map_err(|e| e.to_string())?;
        let (len, header) = SafeTensors::read_metadata(&file).map_err(|e| e.to_string())?;
        let sorted = SortedHeader {
            metadata: header.metadata().iter().flatten().map(|(k, v)| (k.as_str(), v.as_str())).collect(),
            tensors: header.tensors().into_iter().collect(),
        };
        let mut head = serde_json::to_vec(&sorted).map_err(|e| e.to_string())?;
        head.resize(head.len().next_multiple_of(8), b' ');
        let prefix: Vec<u8> = (head.len() as u64).to_le_bytes().into_iter().chain(head).collect();
        file.splice(..8 + len, prefix);
        Ok(file)
    }

    /// Writes atomically ([`crate::run::write_atomic`]): a failure or a kill leaves either the old
    /// file or the new one, never a part. A file that would be malformed
    /// (duplicate names, values that do not fill their shape) is refused before anything is
    /// written.
    pub fn save(&self, path: &Path) -> Result<()> {
        let file_err = |reason: String| Error::File { path: path.display().to_string(), reason };
        if path.file_name().is_none() {
            return Err(file_err("expected a file path, e.g. demos.safetensors".into()));
        }
        let bytes = self.to_bytes().map_err(file_err)?;
        crate::run::write_atomic(path, &bytes)
    }
}

/// A safetensors header with its keys in sorted order; see [`TensorWriter::to_bytes`].
#[derive(Serialize)]
struct SortedHeader<'a> {
    #[serde(rename = "__metadata__")]
    metadata: BTreeMap<&'a str, &'a str>,
    #[serde(flatten)]
    tensors: BTreeMap<String, &'a TensorInfo>,
}

/// A file read into memory with its header parsed and validated by the crate (offsets
/// contiguous and inside the file, each tensor's bytes matching its shape and dtype); tensors
/// are decoded on request.
pub struct TensorReader {
    path: String,
    header: Metadata,
    data: Vec<u8>,
    /// Where the tensor data begins: after the length and the header.
    start: usize,
}

impl TensorReader {
    /// Reads `path` and checks the header; `format` must match the `format` metadata entry.
    pub fn open(path: &Path, format: &str) -> Result<TensorReader> {
        let p = path.display().to_string();
        let bad = |reason: String| Error::File { path: p.clone(), reason };
        let data = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        let (len, header) = SafeTensors::read_metadata(&data).map_err(|e| bad(explain(&e, &data)))?;
        if header.metadata().is_none() {
            return Err(bad(format!("no __metadata__; expected a {format} file")));
        }
        let r = TensorReader { path: p, header, data, start: 8 + len };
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
        self.header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(key))
            .map(String::as_str)
            .ok_or_else(|| self.bad(format!("metadata has no string {key:?}")))
    }

    /// A metadata entry parsed as an integer.
    pub fn meta_usize(&self, key: &str) -> Result<usize> {
        self.meta(key)?.parse().map_err(|_| self.bad(format!("metadata {key:?} is not a non-negative integer")))
    }

    fn raw(&self, name: &str, dtype: Dtype) -> Result<(Vec<usize>, &[u8])> {
        let info = self.header.info(name).ok_or_else(|| self.bad(format!("tensor {name:?} is missing")))?;
        if info.dtype != dtype {
            return Err(self.bad(format!("tensor {name:?} has dtype {}; expected {dtype}", info.dtype)));
        }
        let (a, b) = info.data_offsets;
        // `read_metadata` checked that the offsets tile the data exactly; `get` keeps that a
        // checked fact here rather than a reason to panic.
        let bytes = self.data.get(self.start..).and_then(|d| d.get(a..b)).ok_or_else(|| {
            self.bad(format!("tensor {name:?} at bytes {a}..{b} lies outside the data; the file is truncated"))
        })?;
        Ok((info.shape.clone(), bytes))
    }

    /// An F64 tensor of shape `want` (or any shape when `None`), checked finite.
    pub fn f64(&self, name: &str, want: Option<&[usize]>) -> Result<(Vec<usize>, Vec<f64>)> {
        let (shape, b) = self.raw(name, Dtype::F64)?;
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
        let (shape, b) = self.raw(name, Dtype::I64)?;
        Ok((shape, b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()))
    }
}

/// The crate's parse error of `data` as a sentence saying what is wrong with the file and what
/// was expected (the crate's own messages, e.g. "invalid header length", name neither).
fn explain(e: &SafeTensorError, data: &[u8]) -> String {
    let len = data.len();
    let header = data.first_chunk::<8>().map_or(0, |b| u64::from_le_bytes(*b));
    let after = len.saturating_sub(8);
    match e {
        SafeTensorError::HeaderTooSmall => {
            format!("{len} bytes is too short for a safetensors file; the file is truncated")
        }
        SafeTensorError::InvalidHeaderLength => format!(
            "header of {header} bytes does not fit in the {after} bytes after the length; the file is truncated or not \
             safetensors"
        ),
        SafeTensorError::HeaderTooLarge if header > after as u64 => format!(
            "header of {header} bytes does not fit in the {after} bytes after the length; the file is truncated or not \
             safetensors"
        ),
        SafeTensorError::HeaderTooLarge => {
            format!("header of {header} bytes is over the 100 MB safetensors allows; the file is not safetensors")
        }
        SafeTensorError::InvalidHeader(e) => format!("header is not UTF-8 ({e}); the file is not safetensors"),
        SafeTensorError::InvalidHeaderDeserialization(e) => format!(
            "header is not a JSON object of tensor entries and string metadata ({e}); expected a safetensors header"
        ),
        SafeTensorError::InvalidOffset(name) => {
            format!("tensor {name:?} does not start where the previous one ends; the header is corrupt")
        }
        SafeTensorError::TensorInvalidInfo => {
            "a tensor's data_offsets do not span its shape of its dtype; the header is corrupt".into()
        }
        SafeTensorError::ValidationOverflow => {
            "a tensor's shape overflows the address space; the header is corrupt".into()
        }
        SafeTensorError::MetadataIncompleteBuffer => format!(
            "the header's tensors do not end where the file does ({} bytes of data); the file is truncated or has \
             bytes appended",
            after.saturating_sub(usize::try_from(header).unwrap_or(usize::MAX))
        ),
        e => format!("{e}; expected a safetensors file"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("gcl-tensor-file-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn sample() -> TensorWriter {
        let mut w = TensorWriter::new();
        w.meta("format", "test-format").meta("version", "1").meta("zeta", "last").meta("alpha", "first");
        w.f64("x", &[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, -6.5]);
        w.i64("n", &[3], &[-1, 0, 1 << 40]);
        w.f64("empty", &[0, 4], &[]);
        w.f64("scalar", &[], &[0.25]);
        w
    }

    #[test]
    fn round_trips_and_checks_dtype_shape_and_names() {
        let dir = tmp("round");
        let path = dir.join("t.safetensors");
        sample().save(&path).unwrap();
        let r = TensorReader::open(&path, "test-format").unwrap();
        assert_eq!(r.f64("x", Some(&[2, 3])).unwrap(), (vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, -6.5]));
        assert_eq!(r.i64("n").unwrap(), (vec![3], vec![-1, 0, 1 << 40]));
        assert_eq!(r.f64("empty", None).unwrap(), (vec![0, 4], vec![]));
        assert_eq!(r.f64("scalar", None).unwrap(), (vec![], vec![0.25]));
        assert_eq!((r.meta("alpha").unwrap(), r.meta_usize("version").unwrap()), ("first", 1));
        let err = |e: Error| e.to_string();
        assert!(err(r.f64("n", None).unwrap_err()).contains("tensor \"n\" has dtype I64; expected F64"));
        assert!(err(r.f64("x", Some(&[3, 2])).unwrap_err()).contains("has shape [2, 3]; the metadata implies [3, 2]"));
        assert!(err(r.i64("y").unwrap_err()).contains("tensor \"y\" is missing"));
        assert!(err(r.meta("nope").unwrap_err()).contains("metadata has no string \"nope\""));
        assert!(err(r.meta_usize("alpha").unwrap_err()).contains("not a non-negative integer"));
        let e = err(TensorReader::open(&path, "other").err().unwrap());
        assert!(e.contains("format is \"test-format\"; expected \"other\"") && e.contains("t.safetensors"), "{e}");
        // Non-finite values are refused on reading.
        let mut w = TensorWriter::new();
        w.meta("format", "f").f64("v", &[2], &[1.0, f64::NAN]);
        w.save(&path).unwrap();
        let r = TensorReader::open(&path, "f").unwrap();
        assert!(err(r.f64("v", None).unwrap_err()).contains("entry 1 is NaN; expected finite values"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_bytes_do_not_depend_on_the_order_things_were_added() {
        // Each std HashMap gets its own random order, so two writes in one process would differ
        // if the crate's metadata order leaked into the file.
        let mut a = TensorWriter::new();
        let mut b = TensorWriter::new();
        for k in 0..20 {
            a.meta(&format!("k{k}"), k.to_string());
            b.meta(&format!("k{}", 19 - k), (19 - k).to_string());
        }
        a.f64("p", &[1], &[1.0]).f64("q", &[1], &[2.0]);
        b.f64("q", &[1], &[2.0]).f64("p", &[1], &[1.0]);
        let bytes = a.to_bytes().unwrap();
        assert_eq!(bytes, b.to_bytes().unwrap());
        for _ in 0..5 {
            assert_eq!(a.to_bytes().unwrap(), bytes);
        }
        let (len, _) = SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(len % 8, 0, "the header is padded to 8 bytes");
    }

    #[test]
    fn the_crate_reads_our_files_and_we_read_the_crates() {
        let dir = tmp("interop");
        let ours = dir.join("ours.safetensors");
        sample().save(&ours).unwrap();
        let bytes = std::fs::read(&ours).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let x = st.tensor("x").unwrap();
        assert_eq!((x.dtype(), x.shape()), (Dtype::F64, &[2, 3][..]));
        let want: Vec<u8> = [1.0f64, 2.0, 3.0, 4.0, 5.0, -6.5].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(x.data(), &want[..]);
        assert_eq!(st.tensor("n").unwrap().dtype(), Dtype::I64);
        let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
        let meta = meta.metadata().clone().unwrap();
        assert_eq!((meta.len(), meta["format"].as_str(), meta["zeta"].as_str()), (4, "test-format", "last"));

        // The crate's own writer, metadata and all.
        let theirs = dir.join("theirs.safetensors");
        let data: Vec<u8> = [0.5f64, -1.5].iter().flat_map(|v| v.to_le_bytes()).collect();
        let idx: Vec<u8> = [7i64, 9, 11].iter().flat_map(|v| v.to_le_bytes()).collect();
        let tensors = [
            ("w", TensorView::new(Dtype::F64, vec![2, 1], &data).unwrap()),
            ("i", TensorView::new(Dtype::I64, vec![3], &idx).unwrap()),
        ];
        let metadata = Some(
            [("format", "their-format"), ("count", "3")].iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
        );
        safetensors::serialize_to_file(tensors, metadata, &theirs).unwrap();
        let r = TensorReader::open(&theirs, "their-format").unwrap();
        assert_eq!(r.f64("w", Some(&[2, 1])).unwrap().1, vec![0.5, -1.5]);
        assert_eq!((r.i64("i").unwrap().1, r.meta_usize("count").unwrap()), (vec![7, 9, 11], 3));
        // Without metadata it is no file of ours.
        safetensors::serialize_to_file([("w", TensorView::new(Dtype::F64, vec![2], &data).unwrap())], None, &theirs)
            .unwrap();
        let e = TensorReader::open(&theirs, "their-format").err().unwrap().to_string();
        assert!(e.contains("no __metadata__; expected a their-format file"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn malformed_files_say_what_is_wrong() {
        let dir = tmp("bad");
        let path = dir.join("t.safetensors");
        sample().save(&path).unwrap();
        let good = std::fs::read(&path).unwrap();
        let open = |bytes: &[u8]| {
            std::fs::write(&path, bytes).unwrap();
            TensorReader::open(&path, "test-format").err().unwrap().to_string()
        };
        let header = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
        assert!(open(&good[..5]).contains("5 bytes is too short for a safetensors file; the file is truncated"));
        assert!(open(&good[..40]).contains(&format!("header of {header} bytes does not fit in the 32 bytes")));
        let e = open(&good[..good.len() - 8]);
        assert!(e.contains("do not end where the file does") && e.contains("truncated"), "{e}");
        let mut longer = good.clone();
        longer.extend([0; 8]);
        assert!(open(&longer).contains("has bytes appended"));
        let mut json = good.clone();
        json[8] = b'[';
        assert!(open(&json).contains("header is not a JSON object"));
        let mut huge = good.clone();
        huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(open(&huge).contains("does not fit"));
        let mut utf8 = good.clone();
        utf8[9] = 0xff;
        assert!(open(&utf8).contains("not UTF-8"));
        // A shape that does not match the offsets: `[2,3]` rewritten as `[3,3]`.
        let text = String::from_utf8_lossy(&good[8..8 + header]).to_string();
        let at = 8 + text.find("[2,3]").unwrap();
        let mut shape = good.clone();
        shape[at + 1] = b'3';
        assert!(open(&shape).contains("the header is corrupt"));
        let missing = std::fs::remove_file(&path).map(|()| TensorReader::open(&path, "x").err().unwrap().to_string());
        assert!(missing.unwrap().contains("t.safetensors"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn malformed_writes_are_refused_and_leave_nothing() {
        let dir = tmp("refuse");
        let path = dir.join("t.safetensors");
        let mut w = TensorWriter::new();
        w.f64("a", &[2], &[1.0, 2.0]).f64("a", &[2], &[1.0, 2.0]);
        assert!(w.save(&path).unwrap_err().to_string().contains("tensor name \"a\" is used twice"));
        let mut w = TensorWriter::new();
        w.f64("a", &[3], &[1.0, 2.0]);
        let e = w.save(&path).unwrap_err().to_string();
        assert!(e.contains("tensor \"a\"") && e.contains("16 bytes"), "{e}");
        assert!(TensorWriter::new().save(Path::new("/")).unwrap_err().to_string().contains("expected a file path"));
        assert!(TensorWriter::new().save(&dir.join("no/such/dir.safetensors")).is_err());
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
