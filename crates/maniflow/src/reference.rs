//! Conversion of the authors' PyTorch policy (`ManiFlowTransformerPointcloudPolicy`, GitHub
//! `geyan21/ManiFlow_Policy`) into a maniflow policy: every tensor of its `state_dict`, saved
//! with safetensors under the PyTorch names, is renamed, transposed where PyTorch stores
//! `[out, in]`, and loaded with its shape checked.
//!
//! Name map (PyTorch -> maniflow), applied to the whole key:
//!
//! | PyTorch | maniflow |
//! |---|---|
//! | `obs_encoder.extractor.mlp.{3i}.*` | `obs_encoder.extractor.stages.{i}.linear.*` |
//! | `obs_encoder.extractor.mlp.{3i+1}.{weight,bias}` | `obs_encoder.extractor.stages.{i}.norm.{gamma,beta}` |
//! | `obs_encoder.extractor.final_projection.0.*` (or `final_projection.*`) | `obs_encoder.extractor.final_projection.*` |
//! | `obs_encoder.extractor.final_projection.1.{weight,bias}` | `obs_encoder.extractor.final_norm.{gamma,beta}` |
//! | `obs_encoder.state_mlp.{2i}.*` | `obs_encoder.state_mlp.{i}.*` |
//! | `model.flow_timestep_encoder.{1,3}.*` (same for `flow_target_t_encoder`) | `model.flow_timestep_encoder.{fc1,fc2}.*` |
//! | `model.blocks.{k}.self_attn.in_proj_{weight,bias}` | `model.blocks.{k}.self_attn.in_proj.{weight,bias}` |
//! | `model.blocks.{k}.adaLN_modulation.1.*` | `model.blocks.{k}.adaln_modulation.*` |
//! | `*.q_norm.*`, `*.k_norm.*`, `*.norm_final.weight` | `*.{gamma,beta}` |
//! | `model.lang_adaptor.{0,2}.*` | `model.lang_adaptor.{fc1,fc2}.*` |
//! | `model.vis_norm.cond_modulation.2.*`, `_dummy_variable` | skipped (aliases / empty) |
//! | `normalizer.params_dict.{key}.{scale,offset,input_stats.{min,max,mean,std}}` | the normaliser of `key` |
//!
//! Every other name is kept. Rank-2 tensors (linear weights) are transposed, since Burn stores
//! `[in, out]`.
//!
//! The authors' `DP3` policy (`policy.network = "unet"`) has the same encoder names (with
//! `encoder.pointwise = false`); its U-Net `model.*` goes through [`map_unet_name`].

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::Device;

use crate::config::{Config, Network};
use crate::data::{ChannelNormalizer, Normalizer};
use crate::error::{Error, Result};
use crate::features::{keys, FeatureKind};
use crate::policy::{Policy, PolicyNet};
use crate::weights::{load_into, HostTensor};

/// Renames one PyTorch key; `None` for keys that carry no parameter of ours.
pub fn map_name(name: &str) -> Option<String> {
    // The frozen text encoder of a language-conditioned policy (`model.language_encoder.*`,
    // T5) is not part of the policy's weights: maniflow loads it from its own folder
    // (`features.<name>.encoder`).
    if name == "_dummy_variable"
        || name.contains(".cond_modulation.")
        || name.starts_with("normalizer.")
        || name.starts_with("model.language_encoder.")
    {
        return None;
    }
    let parts: Vec<&str> = name.split('.').collect();
    let mut out: Vec<String> = Vec::with_capacity(parts.len() + 1);
    let mut i = 0;
    while i < parts.len() {
        let p = parts[i];
        let next = parts.get(i + 1).copied();
        let index = next.and_then(|n| n.parse::<usize>().ok());
        match (p, index) {
            ("mlp", Some(k)) if out.last().map(String::as_str) == Some("extractor") => {
                out.push("stages".into());
                out.push((k / 3).to_string());
                out.push(if k % 3 == 0 {
                    "linear".into()
                } else {
                    "norm".into()
                });
                i += 2;
            }
            ("final_projection", Some(0)) => {
                out.push("final_projection".into());
                i += 2;
            }
            ("final_projection", Some(1)) => {
                out.push("final_norm".into());
                i += 2;
            }
            ("state_mlp", Some(k)) => {
                out.push("state_mlp".into());
                out.push((k / 2).to_string());
                i += 2;
            }
            ("flow_timestep_encoder" | "flow_target_t_encoder", Some(k)) => {
                out.push(p.into());
                out.push(if k <= 1 { "fc1".into() } else { "fc2".into() });
                i += 2;
            }
            ("lang_adaptor", Some(k)) => {
                out.push(p.into());
                out.push(if k == 0 { "fc1".into() } else { "fc2".into() });
                i += 2;
            }
            ("adaLN_modulation", Some(_)) => {
                out.push("adaln_modulation".into());
                i += 2;
            }
            ("in_proj_weight", _) => {
                out.extend(["in_proj".to_string(), "weight".to_string()]);
                i += 1;
            }
            ("in_proj_bias", _) => {
                out.extend(["in_proj".to_string(), "bias".to_string()]);
                i += 1;
            }
            _ => {
                out.push(p.into());
                i += 1;
            }
        }
    }
    // Norm layers: weight/bias -> gamma/beta.
    let n = out.len();
    if n >= 2 && (out[n - 2].ends_with("norm") || out[n - 2] == "norm_final") {
        match out[n - 1].as_str() {
            "weight" => out[n - 1] = "gamma".into(),
            "bias" => out[n - 1] = "beta".into(),
            _ => {}
        }
    }
    Some(out.join("."))
}

/// Renames one key of the authors' `ConditionalUnet1D` (`model.*` of their `DP3` policy) to
/// the U-Net of a `policy.network = "unet"` policy; `None` for other keys.
///
/// | PyTorch (`model.` prefix) | maniflow (`unet.` prefix) |
/// |---|---|
/// | `diffusion_step_encoder.{1,3}.*` | `diffusion_step_encoder.{fc1,fc2}.*` |
/// | `{down,up}_modules.{i}.{0,1}.*` | `{down,up}_modules.{i}.{res1,res2}.*` |
/// | `down_modules.{i}.2.conv.*` / `up_modules.{i}.2.conv.*` | `down_modules.{i}.downsample.*` / `up_modules.{i}.upsample.*` |
/// | `*.blocks.{j}.block.0.*` / `*.blocks.{j}.block.1.{weight,bias}` | `*.blocks.{j}.conv.*` / `*.blocks.{j}.norm.{gamma,beta}` |
/// | `*.cond_encoder.1.*` | `*.cond_encoder.*` |
/// | `final_conv.0.block.{0,1}.*` / `final_conv.1.*` | `final_block.{conv,norm}.*` / `final_conv.*` |
pub fn map_unet_name(name: &str) -> Option<String> {
    let rest = name.strip_prefix("model.")?;
    let parts: Vec<&str> = rest.split('.').collect();
    let mut out: Vec<String> = vec!["unet".into()];
    let mut i = 0;
    while i < parts.len() {
        let p = parts[i];
        let next = parts.get(i + 1).copied();
        match (p, next) {
            ("diffusion_step_encoder", Some(k)) => {
                out.push(p.into());
                out.push(if k == "1" { "fc1".into() } else { "fc2".into() });
                i += 2;
            }
            ("down_modules" | "up_modules", Some(level)) => {
                out.push(p.into());
                out.push(level.into());
                match parts.get(i + 2).copied() {
                    Some("0") => out.push("res1".into()),
                    Some("1") => out.push("res2".into()),
                    Some("2") if p == "down_modules" => out.push("downsample".into()),
                    Some("2") => out.push("upsample".into()),
                    _ => return None,
                }
                // `Downsample1d` / `Upsample1d` wrap their convolution as `.conv`.
                i += if parts.get(i + 2) == Some(&"2") { 4 } else { 3 };
            }
            ("block", Some(k)) => {
                out.push(if k == "0" {
                    "conv".into()
                } else {
                    "norm".into()
                });
                i += 2;
            }
            ("cond_encoder", Some("1")) => {
                out.push(p.into());
                i += 2;
            }
            ("final_conv", Some("0")) => {
                out.push("final_block".into());
                // `final_conv.0.block.{0,1}` is the block's conv / norm.
                i += 2;
            }
            ("final_conv", Some("1")) => {
                out.push("final_conv".into());
                i += 2;
            }
            _ => {
                out.push(p.into());
                i += 1;
            }
        }
    }
    let n = out.len();
    if out[n - 2] == "norm" {
        match out[n - 1].as_str() {
            "weight" => out[n - 1] = "gamma".into(),
            "bias" => out[n - 1] = "beta".into(),
            _ => {}
        }
    }
    Some(out.join("."))
}

/// Renames one key of the authors' image encoder (`TimmObsEncoder`, a timm ResNet-18 cut to
/// `Sequential(conv1, bn1, act1, maxpool, layer1..4)`):
/// `obs_encoder.key_model_map.<camera>.<i>...` -> `image_encoder.backbones.<k>...`, with `k`
/// the camera's place in `cameras` (the encoder order). `None` for other keys.
pub fn map_image_encoder_name(name: &str, cameras: &[String]) -> Option<String> {
    let rest = name.strip_prefix("obs_encoder.key_model_map.")?;
    let (camera, rest) = rest.split_once('.')?;
    let k = cameras.iter().position(|c| c == camera)?;
    let (stage, rest) = rest.split_once('.')?;
    let mut out = vec![
        "image_encoder".to_string(),
        "backbones".into(),
        k.to_string(),
    ];
    match stage {
        "0" => out.push("conv1".into()),
        "1" => out.push("bn1".into()),
        "4" | "5" | "6" | "7" => {
            out.push(format!("layer{}", stage.parse::<usize>().ok()? - 3));
        }
        _ => return None,
    }
    out.extend(
        rest.replace("downsample.0", "downsample.conv")
            .replace("downsample.1", "downsample.norm")
            .split('.')
            .map(str::to_string),
    );
    let n = out.len();
    if matches!(out[n - 2].as_str(), "bn1" | "bn2" | "norm") {
        match out[n - 1].as_str() {
            "weight" => out[n - 1] = "gamma".into(),
            "bias" => out[n - 1] = "beta".into(),
            _ => {}
        }
    }
    Some(out.join("."))
}

/// Builds the normaliser of `keys` from the `normalizer.params_dict.*` tensors.
fn normalizer_from_state_dict(
    sd: &BTreeMap<String, HostTensor>,
    keys: &[String],
    source: &Path,
) -> Result<Normalizer> {
    let mut norm = Normalizer::default();
    for key in keys {
        let get = |field: &str| -> Result<Vec<f32>> {
            let name = format!("normalizer.params_dict.{key}.{field}");
            sd.get(&name)
                .map(|t| t.data.clone())
                .ok_or_else(|| Error::TensorFile {
                    path: source.to_path_buf(),
                    reason: format!("missing normaliser tensor `{name}`"),
                })
        };
        norm.keys.insert(
            key.to_string(),
            ChannelNormalizer {
                scale: get("scale")?,
                offset: get("offset")?,
                min: get("input_stats.min")?,
                max: get("input_stats.max")?,
                mean: get("input_stats.mean")?,
                std: get("input_stats.std")?,
            },
        );
    }
    Ok(norm)
}

/// Renames, transposes and trims the tensors of a reference state_dict (already read from
/// `source`) into maniflow's parameter paths for `config` (the table above); the normaliser,
/// aliases and the frozen text encoder are left out. Also maps tensors laid out as parameters,
/// such as the reference's gradients or optimiser results.
pub fn map_state_dict(
    sd: &BTreeMap<String, HostTensor>,
    config: &Config,
    source: &Path,
) -> Result<BTreeMap<String, HostTensor>> {
    let features = config.observation_features();
    let cameras: Vec<String> = features
        .of_kind(FeatureKind::Rgb)
        .map(|f| f.name.clone())
        .collect();
    let unet = config.policy.network == Network::Unet;
    let mut mapped = BTreeMap::new();
    for (name, t) in sd {
        if name.ends_with("_dummy_variable") {
            continue;
        }
        let new = if name.starts_with("obs_encoder.key_model_map.") {
            map_image_encoder_name(name, &cameras).ok_or_else(|| Error::TensorFile {
                path: source.to_path_buf(),
                reason: format!(
                    "`{name}`: not a parameter of a ResNet-18 image encoder with cameras {cameras:?}"
                ),
            })?
        } else if unet && name.starts_with("model.") {
            map_unet_name(name).ok_or_else(|| Error::TensorFile {
                path: source.to_path_buf(),
                reason: format!("`{name}`: not a parameter of DP3's ConditionalUnet1D"),
            })?
        } else {
            let Some(new) = map_name(name) else { continue };
            new
        };
        let t = if t.shape.len() == 2 && !new.starts_with("image_encoder.") {
            let (r, c) = (t.shape[0], t.shape[1]);
            let mut data = vec![0f32; r * c];
            for i in 0..r {
                for j in 0..c {
                    data[j * r + i] = t.data[i * c + j];
                }
            }
            HostTensor::new(vec![c, r], data)
        } else {
            t.clone()
        };
        if mapped.insert(new.clone(), t).is_some() {
            return Err(Error::TensorFile {
                path: source.to_path_buf(),
                reason: format!("two tensors map to `{new}`"),
            });
        }
    }
    // The reference's context positional embedding has a row per possible token; only the
    // first `context_len` are ever used (`[:, :len]`).
    let context_len = config.context_layout().len();
    if let Some(pe) = mapped.get_mut("model.vis_cond_pos_embed") {
        if pe.shape.len() == 3 && pe.shape[1] > context_len {
            let w = pe.shape[2];
            *pe = HostTensor::new(vec![1, context_len, w], pe.data[..context_len * w].to_vec());
        }
    }
    Ok(mapped)
}

/// Converts a reference state_dict (already read from `source`) into a policy for `config`.
pub fn policy_from_state_dict(
    sd: &BTreeMap<String, HostTensor>,
    config: &Config,
    source: &Path,
    device: &Device,
) -> Result<Policy> {
    let features = config.observation_features();
    let mapped = map_state_dict(sd, config, source)?;
    let net = PolicyNet::new(config, device);
    let net = load_into(net, &mapped, source)?;
    let mut normalized: Vec<String> = features
        .iter()
        .filter(|f| f.kind.spec().normaliser_channels(f).is_some())
        .map(|f| f.name.clone())
        .collect();
    normalized.push(keys::ACTION.to_string());
    let normalizer = normalizer_from_state_dict(sd, &normalized, source)?;
    let want = features
        .of_kind(FeatureKind::PointCloud)
        .next()
        .map_or(0, |f| f.channels());
    let pc = normalizer
        .get(keys::POINT_CLOUD)
        .map_or(0, |n| n.channels());
    if pc < want {
        return Err(Error::TensorFile {
            path: source.to_path_buf(),
            reason: format!("point-cloud normaliser has {pc} channels, config needs {want}"),
        });
    }
    Ok(Policy::new(config.clone(), normalizer, net))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unet_names_map_as_documented() {
        for (torch, ours) in [
            (
                "model.diffusion_step_encoder.3.bias",
                "unet.diffusion_step_encoder.fc2.bias",
            ),
            (
                "model.down_modules.1.0.blocks.1.block.0.weight",
                "unet.down_modules.1.res1.blocks.1.conv.weight",
            ),
            (
                "model.up_modules.0.1.blocks.0.block.1.bias",
                "unet.up_modules.0.res2.blocks.0.norm.beta",
            ),
            (
                "model.down_modules.0.2.conv.weight",
                "unet.down_modules.0.downsample.weight",
            ),
            (
                "model.up_modules.1.2.conv.bias",
                "unet.up_modules.1.upsample.bias",
            ),
            (
                "model.mid_modules.1.cond_encoder.1.weight",
                "unet.mid_modules.1.cond_encoder.weight",
            ),
            (
                "model.up_modules.0.0.residual_conv.weight",
                "unet.up_modules.0.res1.residual_conv.weight",
            ),
            (
                "model.final_conv.0.block.1.weight",
                "unet.final_block.norm.gamma",
            ),
            ("model.final_conv.1.bias", "unet.final_conv.bias"),
        ] {
            assert_eq!(map_unet_name(torch).as_deref(), Some(ours), "{torch}");
        }
        assert_eq!(map_unet_name("model.down_modules.0.7.x"), None);
        assert_eq!(map_unet_name("obs_encoder.state_mlp.0.weight"), None);
    }

    #[test]
    fn names_map_as_documented() {
        let cases = [
            (
                "obs_encoder.extractor.mlp.0.weight",
                "obs_encoder.extractor.stages.0.linear.weight",
            ),
            (
                "obs_encoder.extractor.mlp.4.bias",
                "obs_encoder.extractor.stages.1.norm.beta",
            ),
            (
                "obs_encoder.extractor.mlp.9.weight",
                "obs_encoder.extractor.stages.3.linear.weight",
            ),
            (
                "obs_encoder.extractor.final_projection.1.weight",
                "obs_encoder.extractor.final_norm.gamma",
            ),
            (
                "obs_encoder.state_mlp.2.bias",
                "obs_encoder.state_mlp.1.bias",
            ),
            (
                "model.flow_target_t_encoder.3.weight",
                "model.flow_target_t_encoder.fc2.weight",
            ),
            (
                "model.blocks.1.self_attn.in_proj_weight",
                "model.blocks.1.self_attn.in_proj.weight",
            ),
            (
                "model.blocks.0.adaLN_modulation.1.bias",
                "model.blocks.0.adaln_modulation.bias",
            ),
            (
                "model.blocks.2.cross_attn.q_norm.weight",
                "model.blocks.2.cross_attn.q_norm.gamma",
            ),
            (
                "model.final_layer.norm_final.weight",
                "model.final_layer.norm_final.gamma",
            ),
            (
                "model.final_layer.ffn_final.fc2.bias",
                "model.final_layer.ffn_final.fc2.bias",
            ),
            (
                "model.vis_norm.cond_linear.weight",
                "model.vis_norm.cond_linear.weight",
            ),
            ("model.pos_emb", "model.pos_emb"),
        ];
        for (a, b) in cases {
            assert_eq!(map_name(a).as_deref(), Some(b), "{a}");
        }
        assert_eq!(map_name("model.vis_norm.cond_modulation.2.weight"), None);
        assert_eq!(map_name("normalizer.params_dict.action.scale"), None);
    }
}
