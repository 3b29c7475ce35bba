//! Hyper-parameters of the network (architecture §1) and how they are found for a checkpoint.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::weights::{Checkpoint, WeightsError};

/// The network's hyper-parameters. Stage widths derive from `embed_dim` (`C_i = embed_dim·2^i`):
/// the reference hard-codes `[96, 192, 384, 768]`, the same thing at 96 (architecture §1.1,
/// quirk 1).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EreformerConfig {
    pub embed_dim: usize,
    /// Swin blocks per encoder stage.
    #[serde(alias = "depth")]
    pub depths: [usize; 4],
    /// Heads per scale: encoder stage i, GRViT_i and every decoder block at scale i.
    pub num_heads: [usize; 4],
    pub window_size: usize,
    /// Input channels; the reference ignores its config value, so the engine takes it from
    /// the patch embedding's weight shape.
    #[serde(default = "default_in_chans")]
    pub in_chans: usize,
}

fn default_in_chans() -> usize {
    3
}

/// Named configurations (architecture §1.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// The paper's "Swin-T": 96; 2,2,6,2; 3,6,12,24.
    SwinT,
    /// The reference's shipped config: 96; 2,2,18,2; 3,6,12,24.
    SwinS,
    /// The golden test model: 6; 2,2,2,2; 2,3,4,6.
    Tiny,
}

impl Preset {
    pub const ALL: [Preset; 3] = [Preset::SwinT, Preset::SwinS, Preset::Tiny];

    pub fn name(self) -> &'static str {
        match self {
            Preset::SwinT => "swin-t",
            Preset::SwinS => "swin-s",
            Preset::Tiny => "tiny",
        }
    }

    pub fn config(self) -> EreformerConfig {
        match self {
            Preset::SwinT => EreformerConfig::new(96, [2, 2, 6, 2], [3, 6, 12, 24]),
            Preset::SwinS => EreformerConfig::new(96, [2, 2, 18, 2], [3, 6, 12, 24]),
            Preset::Tiny => EreformerConfig::new(6, [2, 2, 2, 2], [2, 3, 4, 6]),
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                format!(
                    "unknown preset `{s}` (known: {})",
                    Preset::ALL.map(Preset::name).join(", ")
                )
            })
    }
}

impl EreformerConfig {
    pub fn new(embed_dim: usize, depths: [usize; 4], num_heads: [usize; 4]) -> Self {
        Self {
            embed_dim,
            depths,
            num_heads,
            window_size: 7,
            in_chans: 3,
        }
    }

    pub fn with_in_chans(mut self, in_chans: usize) -> Self {
        self.in_chans = in_chans;
        self
    }

    /// Width of scale `i` (0 = 1/4 … 3 = 1/32).
    pub fn width(&self, i: usize) -> usize {
        self.embed_dim << i
    }

    pub fn widths(&self) -> [usize; 4] {
        [0, 1, 2, 3].map(|i| self.width(i))
    }

    /// Checks what the network needs to be buildable.
    pub fn validate(&self) -> Result<(), String> {
        if self.embed_dim == 0 || self.window_size == 0 || self.in_chans == 0 {
            return Err("embed_dim, window_size and in_chans must be positive".into());
        }
        for i in 0..4 {
            let (c, nh) = (self.width(i), self.num_heads[i]);
            if nh == 0 || c % nh != 0 {
                return Err(format!(
                    "stage {i}: width {c} is not divisible by num_heads {nh}"
                ));
            }
            if self.depths[i] == 0 {
                return Err(format!("stage {i}: depth must be at least 1"));
            }
        }
        Ok(())
    }

    /// Parses the reference's `config['model']` section (extra keys such as `img_size`,
    /// `pretrained`, `gpu` are ignored, but a `patch_size` other than 4 or `num_decoders`
    /// other than 4 is rejected: the network is defined only for those).
    pub fn from_reference_json(model: &Value) -> Result<Self, String> {
        let mut config: EreformerConfig =
            serde_json::from_value(model.clone()).map_err(|e| e.to_string())?;
        if let Some(p) = model.get("patch_size").and_then(Value::as_u64) {
            if p != 4 {
                return Err(format!(
                    "patch_size {p} is not supported (the encoder always uses 4)"
                ));
            }
        }
        if let Some(n) = model.get("num_decoders").and_then(Value::as_u64) {
            if n != 4 {
                return Err(format!(
                    "num_decoders {n} is not supported (the network has 4 scales)"
                ));
            }
        }
        if config.in_chans == 0 {
            config.in_chans = 3;
        }
        Ok(config)
    }

    /// The reference's JSON layout (`depth`, not `depths`), for writing into metadata.
    pub fn to_reference_json(&self) -> Value {
        serde_json::json!({
            "embed_dim": self.embed_dim,
            "depth": self.depths,
            "num_heads": self.num_heads,
            "window_size": self.window_size,
            "in_chans": self.in_chans,
            "patch_size": 4,
            "num_decoders": 4,
        })
    }

    /// Derives every hyper-parameter the weights determine (architecture §12.2): widths and
    /// input channels from the patch embedding, the window from the bias tables, depths by
    /// counting blocks, heads from the encoder's bias tables.
    pub fn from_weights(checkpoint: &Checkpoint) -> Result<Self, WeightsError> {
        let err = |reason: String| WeightsError::Config {
            path: checkpoint.path.clone(),
            reason,
        };
        let proj = "SwinTransformer.patch_embed.projection.weight";
        let shape = checkpoint
            .shape(proj)
            .ok_or_else(|| err(format!("no `{proj}`: not an EReFormer checkpoint")))?;
        let &[embed_dim, in_chans, 4, 4] = shape else {
            return Err(err(format!(
                "`{proj}` has shape {shape:?}, expected [C, in, 4, 4]"
            )));
        };
        let mut depths = [0; 4];
        let mut num_heads = [0; 4];
        let mut window_size = 0;
        for i in 0..4 {
            while checkpoint
                .shape(&format!(
                    "SwinTransformer.stages.{i}.blocks.{}.norm1.weight",
                    depths[i]
                ))
                .is_some()
            {
                depths[i] += 1;
            }
            let table = format!(
                "SwinTransformer.stages.{i}.blocks.0.attn.w_msa.relative_position_bias_table"
            );
            let shape = checkpoint
                .shape(&table)
                .ok_or_else(|| err(format!("missing `{table}`")))?;
            let &[t, nh] = shape else {
                return Err(err(format!(
                    "`{table}` has shape {shape:?}, expected [T, heads]"
                )));
            };
            let side = (t as f64).sqrt().round() as usize;
            if side * side != t || side % 2 == 0 {
                return Err(err(format!("`{table}` has {t} rows, not (2·ws − 1)²")));
            }
            window_size = side.div_ceil(2);
            num_heads[i] = nh;
        }
        Ok(Self {
            embed_dim,
            depths,
            num_heads,
            window_size,
            in_chans,
        })
    }

    /// The configuration for a checkpoint, from (in order) the checkpoint's own `config['model']`
    /// or safetensors metadata, else `config_file` (a JSON file's contents), else the weights
    /// alone; then the keys of `overrides` replace those found. The weights have the last word
    /// on everything they determine: a configuration that disagrees with them is an error.
    pub fn resolve(
        checkpoint: &Checkpoint,
        config_file: Option<&Value>,
        overrides: Option<&Value>,
    ) -> Result<Self, WeightsError> {
        let derived = Self::from_weights(checkpoint)?;
        let config_err = |reason: String| WeightsError::Config {
            path: checkpoint.path.clone(),
            reason,
        };
        let mut merged = match checkpoint
            .model_config
            .as_ref()
            .or(config_file.map(|c| c.get("model").unwrap_or(c)))
        {
            Some(Value::Object(map)) => map.clone(),
            Some(other) => {
                return Err(config_err(format!(
                    "the model configuration is not an object: {other}"
                )))
            }
            None => match derived.to_reference_json() {
                Value::Object(map) => map,
                _ => serde_json::Map::new(),
            },
        };
        if let Some(overrides) = overrides {
            let Value::Object(over) = overrides else {
                return Err(config_err(format!(
                    "overrides must be a JSON object, got {overrides}"
                )));
            };
            for (k, v) in over {
                merged.insert(k.clone(), v.clone());
            }
        }
        let mut stated = Self::from_reference_json(&Value::Object(merged)).map_err(config_err)?;
        // The reference never reads `in_chans` (it always builds 3); the weights are the truth.
        stated.in_chans = derived.in_chans;
        if stated != derived {
            return Err(config_err(format!(
                "the configuration says {stated:?} but the weights have {derived:?}"
            )));
        }
        stated.validate().map_err(config_err)?;
        Ok(stated)
    }
}
