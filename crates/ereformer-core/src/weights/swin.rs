//! Encoder initialisation from Microsoft Swin checkpoints (architecture §14), as the reference's
//! `SwinTransformer.init_weights(pretrained)` does before training: rename Microsoft's keys to
//! the mmseg layout, permute the patch-merging weights (architecture §4.3), and load what matches
//! into the encoder, leaving everything else (`norm0..3`, GRViT, decoder, head) as initialised.

use std::collections::BTreeMap;

use super::{Checkpoint, RawTensor, Result, TensorValues, WeightsError};

/// Prefix of the encoder's keys in the reference's state dict.
pub const ENCODER_PREFIX: &str = "SwinTransformer.";

/// What [`init_encoder`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct EncoderInit {
    /// Reference keys overwritten from the Swin checkpoint.
    pub loaded: Vec<String>,
    /// Swin keys with no counterpart in the network (`attn_mask`, the final `norm`, …), which
    /// the reference's `strict=False` load ignores too.
    pub unused: Vec<String>,
}

/// Microsoft's `layers.{i}.…` key (without `model.`/`module.`) → the reference's encoder key
/// (with [`ENCODER_PREFIX`]); `None` for `head.*`, which the reference drops.
pub fn reference_key(ms: &str) -> Option<String> {
    if ms.starts_with("head.") {
        return None;
    }
    let key = if let Some(rest) = ms.strip_prefix("layers.") {
        let renamed = rest
            .replacen(".attn.", ".attn.w_msa.", 1)
            .replacen(".mlp.fc1.", ".ffn.layers.0.0.", 1)
            .replacen(".mlp.fc2.", ".ffn.layers.1.", 1);
        format!("stages.{renamed}")
    } else if let Some(rest) = ms.strip_prefix("patch_embed.proj.") {
        format!("patch_embed.projection.{rest}")
    } else {
        ms.to_owned()
    };
    Some(format!("{ENCODER_PREFIX}{key}"))
}

/// The inverse of [`reference_key`] for encoder keys; `None` for keys Microsoft's layout has no
/// place for (`norm0..3`) and for keys outside the encoder.
pub fn microsoft_key(reference: &str) -> Option<String> {
    let key = reference.strip_prefix(ENCODER_PREFIX)?;
    if let Some(rest) = key.strip_prefix("stages.") {
        let renamed = rest
            .replacen(".attn.w_msa.", ".attn.", 1)
            .replacen(".ffn.layers.0.0.", ".mlp.fc1.", 1)
            .replacen(".ffn.layers.1.", ".mlp.fc2.", 1);
        return Some(format!("layers.{renamed}"));
    }
    if let Some(rest) = key.strip_prefix("patch_embed.projection.") {
        return Some(format!("patch_embed.proj.{rest}"));
    }
    if key.starts_with("patch_embed.norm.") {
        return Some(key.to_owned());
    }
    None
}

fn is_merge_tensor(reference: &str) -> bool {
    reference.contains(".downsample.reduction.") || reference.contains(".downsample.norm.")
}

/// Reorders the last axis (4C wide) of a merge tensor. `to_reference`: Microsoft's part-major
/// `(ki + 2kj)·C + c` → the reference's channel-major `c·4 + 2ki + kj` (architecture §4.3); else
/// back.
fn permute_merge(t: &RawTensor, to_reference: bool) -> std::result::Result<RawTensor, String> {
    let TensorValues::F32(values) = &t.values else {
        return Err("a merge tensor holds integers".into());
    };
    let four_c = *t.shape.last().ok_or("a merge tensor has no dimensions")?;
    if four_c % 4 != 0 {
        return Err(format!("last dimension {four_c} is not a multiple of 4"));
    }
    let c = four_c / 4;
    let rows = values.len() / four_c;
    let mut out = vec![0.0f32; values.len()];
    for r in 0..rows {
        for ch in 0..c {
            for ki in 0..2 {
                for kj in 0..2 {
                    let reference = r * four_c + ch * 4 + 2 * ki + kj;
                    let microsoft = r * four_c + (ki + 2 * kj) * c + ch;
                    if to_reference {
                        out[reference] = values[microsoft];
                    } else {
                        out[microsoft] = values[reference];
                    }
                }
            }
        }
    }
    Ok(RawTensor {
        shape: t.shape.clone(),
        values: TensorValues::F32(out),
    })
}

/// The encoder tensors of a reference checkpoint in Microsoft's layout (the inverse of what
/// [`init_encoder`] reads; for tests and for handing an encoder to Swin tooling).
pub fn to_microsoft(tensors: &BTreeMap<String, RawTensor>) -> Result<BTreeMap<String, RawTensor>> {
    let mut out = BTreeMap::new();
    for (key, t) in tensors {
        let Some(ms) = microsoft_key(key) else {
            continue;
        };
        let t = if is_merge_tensor(key) {
            permute_merge(t, false).map_err(|reason| WeightsError::Malformed {
                path: "<network>".into(),
                reason: format!("tensor `{key}`: {reason}"),
            })?
        } else {
            t.clone()
        };
        out.insert(ms, t);
    }
    Ok(out)
}

/// Overwrites the encoder tensors of `target` with those of the Microsoft Swin checkpoint
/// `swin` (its weights under `model.`, `state_dict.` or at the top, with or without `module.`).
/// Shapes must match: a checkpoint for other widths or another window size is an error naming
/// the key (the reference would resize a differently sized bias table; this does not).
pub fn init_encoder(target: &mut Checkpoint, swin: &Checkpoint) -> Result<EncoderInit> {
    let mut report = EncoderInit::default();
    for raw_key in swin.keys() {
        let key = raw_key
            .strip_prefix("model.")
            .or_else(|| raw_key.strip_prefix("state_dict."))
            .unwrap_or(raw_key);
        let key = key.strip_prefix("module.").unwrap_or(key);
        let Some(reference) = reference_key(key) else {
            continue;
        };
        let Some(expected) = target.shape(&reference).map(<[usize]>::to_vec) else {
            report.unused.push(raw_key.to_owned());
            continue;
        };
        // The target's shape is checked before the Swin tensor is read (a shape error names
        // the Swin file and key).
        let t = swin.read(raw_key, &expected)?;
        let value = if is_merge_tensor(&reference) {
            permute_merge(&t, true).map_err(|reason| WeightsError::Malformed {
                path: swin.path.clone(),
                reason: format!("tensor `{raw_key}`: {reason}"),
            })?
        } else {
            t
        };
        target.insert(reference.clone(), value);
        report.loaded.push(reference);
    }
    if report.loaded.is_empty() {
        return Err(WeightsError::Malformed {
            path: swin.path.clone(),
            reason: "no tensor in Microsoft Swin layout (`patch_embed.proj.*`, `layers.*`)".into(),
        });
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_mapping_follows_the_spec_table() {
        let cases = [
            (
                "layers.1.blocks.0.attn.qkv.weight",
                "stages.1.blocks.0.attn.w_msa.qkv.weight",
            ),
            (
                "layers.0.blocks.1.attn.relative_position_bias_table",
                "stages.0.blocks.1.attn.w_msa.relative_position_bias_table",
            ),
            (
                "layers.2.blocks.3.mlp.fc1.bias",
                "stages.2.blocks.3.ffn.layers.0.0.bias",
            ),
            (
                "layers.2.blocks.3.mlp.fc2.weight",
                "stages.2.blocks.3.ffn.layers.1.weight",
            ),
            (
                "layers.0.downsample.reduction.weight",
                "stages.0.downsample.reduction.weight",
            ),
            ("patch_embed.proj.weight", "patch_embed.projection.weight"),
            ("patch_embed.norm.bias", "patch_embed.norm.bias"),
        ];
        for (ms, reference) in cases {
            let full = format!("{ENCODER_PREFIX}{reference}");
            assert_eq!(reference_key(ms).as_deref(), Some(full.as_str()));
            assert_eq!(microsoft_key(&full).as_deref(), Some(ms));
        }
        assert_eq!(reference_key("head.weight"), None);
        assert_eq!(microsoft_key("SwinTransformer.norm0.weight"), None);
    }

    #[test]
    fn merge_permutation_by_hand() {
        // C = 2: Microsoft's order is [x00 c0, x00 c1, x10 c0, x10 c1, x01 c0, x01 c1, x11 c0,
        // x11 c1] (p = ki + 2kj); the reference's is channel-major [c0: 00 01 10 11, c1: …].
        let ms: Vec<f32> = (0..8).map(|v| v as f32).collect();
        let t = RawTensor {
            shape: vec![8],
            values: TensorValues::F32(ms.clone()),
        };
        let r = permute_merge(&t, true).unwrap();
        // c0: (0,0)→p0→0, (0,1)→p2→4, (1,0)→p1→2, (1,1)→p3→6; c1: the same + 1.
        assert_eq!(
            r.values,
            TensorValues::F32(vec![0.0, 4.0, 2.0, 6.0, 1.0, 5.0, 3.0, 7.0])
        );
        assert_eq!(
            permute_merge(&r, false).unwrap().values,
            TensorValues::F32(ms)
        );
    }
}
