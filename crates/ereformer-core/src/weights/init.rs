//! Fresh weights for a configuration, drawn the way the reference initialises a model
//! (architecture §15.7), so a preset can run end to end before trained weights exist.

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::{RawTensor, TensorValues};

/// How one tensor is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    Zeros,
    Ones,
    /// U(−bound, bound).
    Uniform(f64),
    /// N(0, std²) truncated to ±2 (timm's `trunc_normal_`, used for position embeddings and
    /// bias tables).
    TruncNormal(f64),
}

impl Init {
    /// PyTorch's default for Linear and Conv weights (kaiming uniform with a = √5):
    /// U(±1/√fan_in).
    pub fn fan_in_uniform(fan_in: usize) -> Self {
        Init::Uniform(1.0 / (fan_in.max(1) as f64).sqrt())
    }
}

/// Draws tensors from one seeded stream, in the order the model asks for them, and keeps them.
pub struct Initializer {
    rng: ChaCha8Rng,
    tensors: BTreeMap<String, RawTensor>,
}

impl Initializer {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            tensors: BTreeMap::new(),
        }
    }

    pub fn draw(&mut self, key: String, shape: &[usize], init: Init) -> Vec<f32> {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = match init {
            Init::Zeros => vec![0.0; n],
            Init::Ones => vec![1.0; n],
            Init::Uniform(bound) => (0..n)
                .map(|_| self.rng.random_range(-bound..=bound) as f32)
                .collect(),
            Init::TruncNormal(std) => {
                let normal = Normal::new(0.0, std)
                    .unwrap_or_else(|_| Normal::new(0.0, 1.0).expect("unit normal"));
                (0..n)
                    .map(|_| loop {
                        let v: f64 = normal.sample(&mut self.rng);
                        if v.abs() <= 2.0 {
                            break v as f32;
                        }
                    })
                    .collect()
            }
        };
        self.tensors.insert(
            key,
            RawTensor {
                shape: shape.to_vec(),
                values: TensorValues::F32(values.clone()),
            },
        );
        values
    }

    pub fn record_index(&mut self, key: String, shape: &[usize], values: &[i64]) {
        self.tensors.insert(
            key,
            RawTensor {
                shape: shape.to_vec(),
                values: TensorValues::I64(values.to_vec()),
            },
        );
    }

    pub fn into_tensors(self) -> BTreeMap<String, RawTensor> {
        self.tensors
    }
}
