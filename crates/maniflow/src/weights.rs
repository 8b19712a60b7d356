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

    /// Moves to a device tensor of rank `D`.
    pub fn to_tensor<const D: usize>(&self, device: &burn::tensor::Device) -> Tensor<D> {
        Tensor::from_data(
            TensorData::new(self.data.clone(), self.shape.clone()),
            device,
        )
    }
}

struct Collector {
    path: Vec<String>,
    out: BTreeMap<String, HostTensor>,
}

impl ModuleVisitor for Collector {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out
            .insert(self.path.join("."), HostTensor::from_tensor(&param.val()));
    }
}

/// Every float parameter of `module` by dotted path.
pub fn collect<M: Module>(module: &M) -> BTreeMap<String, HostTensor> {
    let mut c = Collector {
        path: Vec::new(),
        out: BTreeMap::new(),
    };
    module.visit(&mut c);
    c.out
}

/// Applies `f(path, tensor) -> Option<new value>` to every float parameter, keeping gradient
/// tracking as it was.
pub(crate) struct PathMapper<F> {
    path: Vec<String>,
    f: F,
}

impl<F> PathMapper<F> {
    pub(crate) fn new(f: F) -> Self {
        Self {
            path: Vec::new(),
            f,
        }
    }
}

/// What a [`PathMapper`] callback returns for one parameter.
pub(crate) type Replacement = Option<HostTensor>;

impl<F: FnMut(&str, &[usize]) -> Replacement> ModuleMapper for PathMapper<F> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let name = self.path.join(".");
        let shape = param.lazy_shape().to_vec();
        match (self.f)(&name, &shape) {
            Some(new) => param.map(|old| {
                let device = old.device();
                let req = old.is_require_grad();
                let t: Tensor<D> = new.to_tensor(&device.clone().inner());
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
    let mut problems = Vec::new();
    let mut used = std::collections::BTreeSet::new();
    let module = module.map(&mut PathMapper::new(
        |name: &str, shape: &[usize]| match tensors.get(name) {
            Some(t) if t.shape == shape => {
                used.insert(name.to_string());
                Some(t.clone())
            }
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
        },
    ));
    for name in tensors.keys() {
        if !used.contains(name) && !problems.iter().any(|p| p.contains(&format!("`{name}`"))) {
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
        .map(|(k, t)| {
            (
                k.clone(),
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                t.shape.clone(),
            )
        })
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

/// Reads every tensor of a safetensors file as f32 (f64, f16, bf16 and integer tensors are
/// converted), with its metadata. Truncated or foreign files give an error naming the file.
pub fn read_safetensors(
    path: &Path,
) -> Result<(BTreeMap<String, HostTensor>, HashMap<String, String>)> {
    let bytes = read_bounded(path, MAX_TENSOR_FILE_BYTES)?;
    parse_safetensors(&bytes, path)
}

/// Largest tensor file read (64 GiB: well above the paper configs' 1.4 GB checkpoints).
pub const MAX_TENSOR_FILE_BYTES: u64 = 64 << 30;

/// Reads a regular file of at most `limit` bytes. A device, FIFO or directory (also through a
/// symlink, e.g. to `/dev/zero`) or a longer file is an error naming the path, never an endless
/// or unbounded read.
pub fn read_bounded(path: &Path, limit: u64) -> Result<Vec<u8>> {
    use std::io::Read;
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
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut bytes = Vec::with_capacity(meta.len() as usize);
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
        let raw = view.data();
        let data: Vec<f32> = match view.dtype() {
            Dtype::F32 => raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::F64 => raw
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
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
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f32)
                .collect(),
            Dtype::I32 => raw
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as f32)
                .collect(),
            Dtype::U8 | Dtype::BOOL => raw.iter().map(|&b| b as f32).collect(),
            other => {
                return Err(bad(format!(
                    "tensor `{name}` has unsupported dtype {other:?}"
                )))
            }
        };
        out.insert(name, HostTensor::new(view.shape().to_vec(), data));
    }
    Ok((out, metadata))
}

/// IEEE 754 half-precision bits to f32 (also used for f16 arrays on the wire).
pub fn half_to_f32(h: u16) -> f32 {
    half::f16::from_bits(h).to_f32()
}

/// Writes bytes to `path` atomically: a temporary file in the same folder, fsync, rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp = parent.join(format!(
        ".{}.tmp-{}",
        path.file_name().unwrap_or_default().to_string_lossy(),
        std::process::id()
    ));
    let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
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
    fn half_conversion() {
        assert_eq!(half_to_f32(0x3c00), 1.0);
        assert_eq!(half_to_f32(0xc000), -2.0);
        assert_eq!(half_to_f32(0x0000), 0.0);
        assert_eq!(half_to_f32(0x0001), 2f32.powi(-24)); // smallest subnormal
        assert_eq!(half_to_f32(0x7c00), f32::INFINITY);
        assert!(half_to_f32(0x7e00).is_nan());
    }
}
