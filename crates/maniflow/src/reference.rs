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

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::Device;

use crate::config::Config;
use crate::data::{ChannelNormalizer, Normalizer};
use crate::error::{Error, Result};
use crate::features::{keys, Features};
use crate::policy::{Policy, PolicyNet};
use crate::weights::{load_into, HostTensor};

/// Renames one PyTorch key; `None` for keys that carry no parameter of ours.
pub fn map_name(name: &str) -> Option<String> {
    if name == "_dummy_variable"
        || name.contains(".cond_modulation.")
        || name.starts_with("normalizer.")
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

/// Builds the normaliser from the `normalizer.params_dict.*` tensors.
fn normalizer_from_state_dict(
    sd: &BTreeMap<String, HostTensor>,
    source: &Path,
) -> Result<Normalizer> {
    let mut norm = Normalizer::default();
    for key in [keys::POINT_CLOUD, keys::AGENT_POS, keys::ACTION] {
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

/// Converts a reference state_dict (already read from `source`) into a policy for `config`.
pub fn policy_from_state_dict(
    sd: &BTreeMap<String, HostTensor>,
    config: &Config,
    source: &Path,
    device: &Device,
) -> Result<Policy> {
    let mut mapped = BTreeMap::new();
    for (name, t) in sd {
        let Some(new) = map_name(name) else { continue };
        let t = if t.shape.len() == 2 {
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
    let net = load_into(PolicyNet::new(config, device), &mapped, source)?;
    let normalizer = normalizer_from_state_dict(sd, source)?;
    let want = Features::from_config(config).point_cloud().channels();
    let pc = normalizer.get(keys::POINT_CLOUD)?.channels();
    if pc < want {
        return Err(Error::TensorFile {
            path: source.to_path_buf(),
            reason: format!("point-cloud normaliser has {pc} channels, config needs {want}"),
        });
    }
    Ok(Policy {
        config: config.clone(),
        normalizer,
        net,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
