//! Module weights as named tensors: collects every float parameter of a module under its path
//! (`model.blocks.0.mlp.fc1.weight`), saves them as safetensors and loads them back with the
//! shape of every tensor checked. Used for checkpoints and the reference weight conversion.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use crate::error::{Error, Result};

/// A named tensor in host memory: shape and f32 values in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub data: Vec<f32>,
}

impl HostTensor {
    /// Wraps values with a shape (panics if they disagree: a programming error).
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        assert_eq!(
            shape.iter().product::<usize>(),
            data.len(),
            "shape {shape:?} vs {} values",
            data.len()
        );
        Self { shape, data }
    }

    /// Copies a device tensor to the host.
    pub fn from_tensor<const D: usize>(t: &Tensor<D>) -> Self {
        let data = t.to_data().convert::<f32>();
        Self {
            shape: data.shape().to_vec(),
            data: data.try_to_vec::<f32>().expect("f32 data"),
        }
    }

    /// Copies to a device tensor of rank `D`.
    pub fn to_tensor<const D: usize>(&self, device: &burn::tensor::Device) -> Tensor<D> {
        self.clone().into_tensor(device)
    }

    /// Moves to a device tensor of rank `D` (the values are not copied on the host).
    pub fn into_tensor<const D: usize>(self, device: &burn::tensor::Device) -> Tensor<D> {
        Tensor::from_data(TensorData::new(self.data, self.shape), device)
    }
}

/// What [`visit_paths`] does at each float parameter of a module, told its dotted path
/// (`model.blocks.0.mlp.fc1.weight`).
pub(crate) trait VisitPath {
    /// Called once per float parameter, in module order.
    fn visit<const D: usize>(&mut self, path: &str, param: &Param<Tensor<D>>);
}

/// What [`map_paths`] does to each float parameter of a module, told its dotted path.
pub(crate) trait MapPath {
    /// The parameter's new value (or the parameter itself, to keep it).
    fn map<const D: usize>(&mut self, path: &str, param: Param<Tensor<D>>) -> Param<Tensor<D>>;
}

/// The one module visitor and mapper that tracks parameter paths: it hands every float
/// parameter with its dotted path to a [`VisitPath`] or [`MapPath`].
struct Paths<A> {
    path: Vec<String>,
    at: A,
}

impl<A: VisitPath> ModuleVisitor for Paths<A> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.at.visit(&self.path.join("."), param);
    }
}

impl<A: MapPath> ModuleMapper for Paths<A> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        self.at.map(&self.path.join("."), param)
    }
}

/// Hands every float parameter of `module` with its path to `at`; returns `at`.
pub(crate) fn visit_paths<M: Module, A: VisitPath>(module: &M, at: A) -> A {
    let mut paths = Paths {
        path: Vec::new(),
        at,
    };
    module.visit(&mut paths);
    paths.at
}

/// Maps every float parameter of `module` with `at`, told its path; returns the new module.
pub(crate) fn map_paths<M: Module, A: MapPath>(module: M, at: A) -> M {
    module.map(&mut Paths {
        path: Vec::new(),
        at,
    })
}

struct Collector(BTreeMap<String, HostTensor>);

impl VisitPath for Collector {
    fn visit<const D: usize>(&mut self, path: &str, param: &Param<Tensor<D>>) {
        self.0
            .insert(path.to_string(), HostTensor::from_tensor(&param.val()));
    }
}

/// Every float parameter of `module` by dotted path.
pub fn collect<M: Module>(module: &M) -> BTreeMap<String, HostTensor> {
    visit_paths(module, Collector(BTreeMap::new())).0
}

/// Applies `f(path, shape) -> Option<new value>` to every float parameter, keeping gradient
/// tracking as it was.
struct Replace<F>(F);

/// What a [`Replace`] callback returns for one parameter.
type Replacement = Option<HostTensor>;

impl<F: FnMut(&str, &[usize]) -> Replacement> MapPath for Replace<F> {
    fn map<const D: usize>(&mut self, path: &str, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let shape = param.lazy_shape().to_vec();
        match (self.0)(path, &shape) {
            Some(new) => param.map(|old| {
                let device = old.device();
                let req = old.is_require_grad();
                let t: Tensor<D> = new.into_tensor(&device.clone().inner());
                let t = if device.is_autodiff() {
                    t.autodiff()
                } else {
                    t
                };
                if req {
                    t.require_grad()
                } else {
                    t
                }
            }),
            None => param,
        }
    }
}

/// Replaces the parameters of `module` by the tensors of `tensors` (by path). Every parameter must
/// be present with the right shape; extra tensors are an error too. `source` names the file in
/// errors.
pub fn load_into<M: Module>(
    module: M,
    tensors: &BTreeMap<String, HostTensor>,
    source: &Path,
) -> Result<M> {
    load_into_owned(module, tensors.clone(), source)
}

/// [`load_into`], moving the tensors into the module instead of copying them (for large
/// networks: the host values become the parameters).
pub fn load_into_owned<M: Module>(
    module: M,
    mut tensors: BTreeMap<String, HostTensor>,
    source: &Path,
) -> Result<M> {
    let mut problems = Vec::new();
    let module = map_paths(
        module,
        Replace(|name: &str, shape: &[usize]| match tensors.get(name) {
            Some(t) if t.shape == shape => tensors.remove(name),
            Some(t) => {
                problems.push(format!(
                    "`{name}` has shape {:?}, the model expects {shape:?}",
                    t.shape
                ));
                None
            }
            None => {
                problems.push(format!("missing tensor `{name}` (shape {shape:?})"));
                None
            }
        }),
    );
    // What is left was not taken: of the wrong shape (named above) or unexpected.
    for name in tensors.keys() {
        if !problems.iter().any(|p| p.contains(&format!("`{name}`"))) {
            problems.push(format!("unexpected tensor `{name}`"));
        }
    }
    if problems.is_empty() {
        Ok(module)
    } else {
        let n = problems.len();
        problems.truncate(8);
        Err(Error::TensorFile {
            path: source.to_path_buf(),
            reason: format!("{n} problem(s), e.g.: {}", problems.join("; ")),
        })
    }
}

/// Serialises named tensors (f32) with optional string metadata to safetensors bytes.
pub fn to_safetensors_bytes(
    tensors: &BTreeMap<String, HostTensor>,
    metadata: Option<HashMap<String, String>>,
) -> Vec<u8> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| (k.clone(), f32_le_bytes(&t.data), t.shape.clone()))
        .collect();
    let views: Vec<(String, TensorView<'_>)> = bytes
        .iter()
        .map(|(k, b, s)| {
            (
                k.clone(),
                TensorView::new(Dtype::F32, s.clone(), b).expect("consistent view"),
            )
        })
        .collect();
    safetensors::serialize(views, metadata).expect("serialise safetensors")
}

/// Little-endian bytes of f32 values, written into one allocation of the final size.
fn f32_le_bytes(values: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 * values.len());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Reads every tensor of a safetensors file as f32 (f64, f16, bf16 and integer tensors are
/// converted), with its metadata. Truncated or foreign files give an error naming the file.
///
/// The file is read one tensor at a time, so that reading holds the values about once (not the
/// file's bytes beside them).
pub fn read_safetensors(
    path: &Path,
) -> Result<(BTreeMap<String, HostTensor>, HashMap<String, String>)> {
    use std::io::Read;
    let bad = |reason: String| Error::TensorFile {
        path: path.to_path_buf(),
        reason,
    };
    let len = regular_file_len(path, MAX_TENSOR_FILE_BYTES)?;
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut read = |n: usize| -> Result<Vec<u8>> {
        let mut buf = vec![0u8; n];
        f.read_exact(&mut buf)
            .map_err(|e| bad(format!("not a valid safetensors file ({e})")))?;
        Ok(buf)
    };
    let header_len = u64::from_le_bytes(read(8)?.try_into().map_err(|_| bad("no header".into()))?);
    if header_len > SAFETENSORS_MAX_HEADER || 8 + header_len > len {
        return Err(bad(format!(
            "not a valid safetensors file (header of {header_len} bytes in a file of {len})"
        )));
    }
    let header = read(header_len as usize)?;
    let (infos, metadata) = parse_header(&header).map_err(|e| bad(format!("bad header ({e})")))?;
    if 8 + header_len + infos.data_len() as u64 != len {
        return Err(bad(format!(
            "not a valid safetensors file (the header describes {} bytes of data, the file has {})",
            infos.data_len(),
            len - 8 - header_len
        )));
    }
    let mut out = BTreeMap::new();
    for name in infos.offset_keys() {
        let info = infos
            .info(&name)
            .ok_or_else(|| bad(format!("bad header (no entry for `{name}`)")))?;
        let raw = read(info.data_offsets.1 - info.data_offsets.0)?;
        let data = decode(info.dtype, &raw).ok_or_else(|| {
            bad(format!(
                "tensor `{name}` has unsupported dtype {:?}",
                info.dtype
            ))
        })?;
        out.insert(name, HostTensor::new(info.shape.clone(), data));
    }
    Ok((out, metadata))
}

/// The safetensors format's limit on the header (100 MB).
const SAFETENSORS_MAX_HEADER: u64 = 100_000_000;

/// A safetensors header: every tensor's dtype, shape and byte range (checked as the format
/// requires: contiguous, in order, of the size their shape and dtype say), and the metadata.
fn parse_header(
    header: &[u8],
) -> std::result::Result<(safetensors::tensor::Metadata, HashMap<String, String>), String> {
    use safetensors::tensor::{Metadata, TensorInfo};
    let text = std::str::from_utf8(header).map_err(|e| e.to_string())?;
    let mut entries: HashMap<String, serde_json::Value> =
        serde_json::from_str(text).map_err(|e| e.to_string())?;
    let metadata: HashMap<String, String> = match entries.remove("__metadata__") {
        Some(m) => serde_json::from_value(m).map_err(|e| format!("__metadata__: {e}"))?,
        None => HashMap::new(),
    };
    let mut tensors = entries
        .into_iter()
        .map(|(name, v)| {
            serde_json::from_value::<TensorInfo>(v)
                .map(|info| (name.clone(), info))
                .map_err(|e| format!("`{name}`: {e}"))
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    tensors.sort_by_key(|(_, info)| info.data_offsets);
    let infos = Metadata::new(None, tensors).map_err(|e| e.to_string())?;
    Ok((infos, metadata))
}

/// Little-endian values of `dtype` as f32, or `None` for a dtype this reader does not take.
fn decode(dtype: Dtype, raw: &[u8]) -> Option<Vec<f32>> {
    Some(match dtype {
        Dtype::F32 => raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F64 => raw
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or_default()) as f32)
            .collect(),
        Dtype::F16 => raw
            .chunks_exact(2)
            .map(|c| half_to_f32(u16::from_le_bytes([c[0], c[1]])))
            .collect(),
        Dtype::BF16 => raw
            .chunks_exact(2)
            .map(|c| half::bf16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
            .collect(),
        Dtype::I64 => raw
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap_or_default()) as f32)
            .collect(),
        Dtype::I32 => raw
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32)
            .collect(),
        Dtype::U8 | Dtype::BOOL => raw.iter().map(|&b| b as f32).collect(),
        _ => return None,
    })
}

/// Largest tensor file read (64 GiB: well above the paper configs' 1.4 GB checkpoints).
pub const MAX_TENSOR_FILE_BYTES: u64 = 64 << 30;

/// Reads a regular file of at most `limit` bytes. A device, FIFO or directory (also through a
/// symlink, e.g. to `/dev/zero`) or a longer file is an error naming the path, never an endless
/// or unbounded read.
pub fn read_bounded(path: &Path, limit: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let len = regular_file_len(path, limit)?;
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut bytes = Vec::with_capacity(len as usize);
    // `take` bounds the read even if the file grows while it is read.
    f.take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > limit {
        return Err(Error::io(
            path,
            std::io::Error::other(format!("longer than the limit of {limit} bytes")),
        ));
    }
    Ok(bytes)
}

/// The length of the regular file `path`, or an error naming it: not a regular file (a
/// device, FIFO or directory, also through a symlink), or longer than `limit` bytes.
fn regular_file_len(path: &Path, limit: u64) -> Result<u64> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::io(path, std::io::Error::other("not a regular file")));
    }
    if meta.len() > limit {
        return Err(Error::io(
            path,
            std::io::Error::other(format!(
                "{} bytes, more than the limit of {limit}",
                meta.len()
            )),
        ));
    }
    Ok(meta.len())
}

/// [`read_bounded`] as UTF-8 text.
pub fn read_text_bounded(path: &Path, limit: u64) -> Result<String> {
    String::from_utf8(read_bounded(path, limit)?)
        .map_err(|_| Error::io(path, std::io::Error::other("not UTF-8 text")))
}

/// As [`read_safetensors`], from bytes; `path` is only used in errors.
pub fn parse_safetensors(
    bytes: &[u8],
    path: &Path,
) -> Result<(BTreeMap<String, HostTensor>, HashMap<String, String>)> {
    let bad = |reason: String| Error::TensorFile {
        path: path.to_path_buf(),
        reason,
    };
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| bad(format!("not a valid safetensors file ({e})")))?;
    let (_, meta) =
        SafeTensors::read_metadata(bytes).map_err(|e| bad(format!("bad header ({e})")))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        let data = decode(view.dtype(), view.data()).ok_or_else(|| {
            bad(format!(
                "tensor `{name}` has unsupported dtype {:?}",
                view.dtype()
            ))
        })?;
        out.insert(name, HostTensor::new(view.shape().to_vec(), data));
    }
    Ok((out, metadata))
}

/// IEEE 754 half-precision bits to f32 (also used for f16 arrays on the wire).
pub fn half_to_f32(h: u16) -> f32 {
    half::f16::from_bits(h).to_f32()
}

/// Writes bytes to `path` atomically: a temporary file in the same folder, fsync, rename. Errors
/// name `path` (a missing folder as such); the temporary file never outlives a failure.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !parent.is_dir() {
        return Err(Error::io(
            path,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("the folder {} does not exist", parent.display()),
            ),
        ));
    }
    let tmp = parent.join(format!(
        ".{}.tmp-{}",
        path.file_name().unwrap_or_default().to_string_lossy(),
        std::process::id()
    ));
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    });
    written.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

#[cfg(test)]
pub(crate) mod tests_support {
    use burn::module::{ModuleMapper, Param};
    use burn::tensor::{Distribution, Tensor};

    /// Adds N(0, std) noise to every float parameter (tests need non-trivial networks: a fresh
    /// DiT-X predicts exactly zero).
    pub struct Perturb {
        pub std: f64,
        pub seed: u64,
    }

    impl ModuleMapper for Perturb {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            self.seed += 1;
            let std = self.std;
            let seed = self.seed;
            param.map(|t| {
                let device = t.device();
                device.seed(seed);
                let noise = Tensor::random(t.shape(), Distribution::Normal(0.0, std), &device);
                t + noise
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::Device;

    #[derive(Module, Debug)]
    struct Two {
        a: Linear,
        layers: Vec<Linear>,
    }

    fn two(device: &Device) -> Two {
        Two {
            a: LinearConfig::new(2, 3).init(device),
            layers: vec![LinearConfig::new(3, 1).init(device)],
        }
    }

    #[test]
    fn paths_and_round_trip() {
        let device = Device::flex();
        let m = two(&device);
        let params = collect(&m);
        let names: Vec<&str> = params.keys().map(|s| s.as_str()).collect();
        assert_eq!(
            names,
            vec!["a.bias", "a.weight", "layers.0.bias", "layers.0.weight"]
        );
        let bytes = to_safetensors_bytes(&params, None);
        let (back, _) = parse_safetensors(&bytes, Path::new("mem")).unwrap();
        assert_eq!(back, params);
        let fresh = load_into(two(&device), &back, Path::new("mem")).unwrap();
        assert_eq!(collect(&fresh), params);
    }

    #[test]
    fn missing_wrong_shape_and_foreign_files_are_named() {
        let device = Device::flex();
        let mut params = collect(&two(&device));
        params.remove("a.bias");
        params.insert(
            "layers.0.weight".into(),
            HostTensor::new(vec![1, 3], vec![0.0; 3]),
        );
        let err = load_into(two(&device), &params, Path::new("w.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("missing tensor `a.bias`")
                && err.contains("layers.0.weight")
                && err.contains("w.safetensors"),
            "{err}"
        );
        let bytes = to_safetensors_bytes(&collect(&two(&device)), None);
        let err = parse_safetensors(&bytes[..bytes.len() - 3], Path::new("cut.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("cut.safetensors"), "{err}");
        assert!(parse_safetensors(b"hello world, not tensors", Path::new("x")).is_err());
    }

    #[test]
    fn the_streaming_reader_agrees_with_the_parser_and_names_bad_files() {
        let dir = std::env::temp_dir().join(format!("mf-st-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut tensors = collect(&two(&Device::flex()));
        tensors.insert("empty".into(), HostTensor::new(vec![0, 4], vec![]));
        let meta = HashMap::from([("k".to_string(), "v".to_string())]);
        let bytes = to_safetensors_bytes(&tensors, Some(meta.clone()));
        // f16 and bf16 tensors, written by the safetensors crate directly.
        let half_bytes: Vec<u8> = [0x3c00u16, 0xc000]
            .iter()
            .flat_map(|h| h.to_le_bytes())
            .collect();
        let bf_bytes: Vec<u8> = [0x3f80u16, 0x4040]
            .iter()
            .flat_map(|h| h.to_le_bytes())
            .collect();
        let halves = safetensors::tensor::serialize(
            [
                (
                    "h",
                    TensorView::new(Dtype::F16, vec![2], &half_bytes).unwrap(),
                ),
                (
                    "b",
                    TensorView::new(Dtype::BF16, vec![2], &bf_bytes).unwrap(),
                ),
            ],
            None,
        )
        .unwrap();
        let cases: Vec<(&str, Vec<u8>)> = vec![
            ("whole", bytes.clone()),
            ("halves", halves),
            ("cut", bytes[..bytes.len() - 3].to_vec()),
            ("trailing", [bytes.clone(), vec![0u8; 4]].concat()),
            ("header-only", bytes[..20].to_vec()),
            ("huge-header", u64::MAX.to_le_bytes().to_vec()),
            ("text", b"hello world, not tensors".to_vec()),
            ("tiny", vec![1, 2]),
        ];
        for (name, b) in cases {
            let path = dir.join(format!("{name}.safetensors"));
            std::fs::write(&path, &b).unwrap();
            let streamed = read_safetensors(&path);
            match parse_safetensors(&b, &path) {
                Ok(parsed) => assert_eq!(streamed.unwrap(), parsed, "{name}"),
                Err(_) => {
                    let e = streamed.unwrap_err().to_string();
                    assert!(e.contains(&format!("{name}.safetensors")), "{name}: {e}");
                }
            }
        }
        let (back, m) = read_safetensors(&dir.join("whole.safetensors")).unwrap();
        assert_eq!((back, m), (tensors, meta));
        let (h, _) = read_safetensors(&dir.join("halves.safetensors")).unwrap();
        assert_eq!(
            (h["h"].data.clone(), h["b"].data.clone()),
            (vec![1.0, -2.0], vec![1.0, 3.0])
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn half_conversion() {
        assert_eq!(half_to_f32(0x3c00), 1.0);
        assert_eq!(half_to_f32(0xc000), -2.0);
        assert_eq!(half_to_f32(0x0000), 0.0);
        assert_eq!(half_to_f32(0x0001), 2f32.powi(-24)); // smallest subnormal
        assert_eq!(half_to_f32(0x7c00), f32::INFINITY);
        assert!(half_to_f32(0x7e00).is_nan());
    }

    /// Issue 32: a write into a missing folder names the file and the folder (it named the
    /// temporary file), and a failed write leaves no temporary file behind.
    #[test]
    fn atomic_writes_name_the_target_and_leave_nothing_on_failure() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("missing/out.json");
        let e = write_atomic(&target, b"{}").unwrap_err().to_string();
        assert!(
            e.contains("out.json") && e.contains("does not exist") && !e.contains(".tmp-"),
            "{e}"
        );
        // The rename fails (the target is a non-empty folder): the temporary file goes.
        let blocked = dir.path().join("blocked");
        std::fs::create_dir(&blocked).unwrap();
        std::fs::write(blocked.join("x"), "x").unwrap();
        let e = write_atomic(&blocked, b"{}").unwrap_err().to_string();
        assert!(e.contains("blocked"), "{e}");
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        assert_eq!(names, vec!["blocked".to_string()]);
        write_atomic(&dir.path().join("ok.json"), b"{}").unwrap();
        assert_eq!(std::fs::read(dir.path().join("ok.json")).unwrap(), b"{}");
    }
}
