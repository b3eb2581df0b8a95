//! The model's parameter tree: one struct per layer of the authors' `state_dict`, each walking
//! its own tensors under a name prefix (as a candle-transformers layer is built from
//! `vb.pp("gc1")`), so that the struct tree is the state_dict and every tensor's name, shape,
//! kind and place in the order is written once, in the `try_map` of its layer.
//!
//! The structs are generic over what sits at each tensor: its values (`Vec<f32>`, the default,
//! the [`ModelWeights`] everyone uses), nothing (`()`: [`ModelWeights::skeleton`], the tree of
//! a config), a position (the trainer's `ParamIndex`), what a file holds under the name (the
//! config inference). `try_map` visits the tensors in the canonical order and builds the same
//! tree with something else at each; the rest follows from it: [`tensor_specs`] (every name
//! and shape a config has), [`ModelWeights::tensors`] (the export), the loader, the config
//! inference and the trainer's parameter order.
//!
//! The canonical order is the trainer's and the checkpoints' (Adam's moments are stored by
//! position, `optim.m.{i}`): per TIM bank weight, bias; `bn1`; per block `gc1`, `gc2`, `bn1`,
//! `bn2`; `final` weight, bias. It is not the authors' module order (their blocks register
//! `gc1, bn1, gc2, bn2`), and safetensors files sort their tensors by name anyway, so it
//! matters only for the positions, which the committed checkpoints fix.

use std::fmt;

use crate::config::{ModelConfig, TimBank};

use super::WeightError;

/// A layer's place in the state_dict: the dotted prefix of its tensors' names (candle's
/// `VarBuilder::pp`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Prefix(String);

impl Prefix {
    pub fn new(name: impl fmt::Display) -> Self {
        Prefix(name.to_string())
    }

    /// The sub-layer `part` of this one: `gcbs` then `0` is `gcbs.0`.
    pub fn pp(&self, part: impl fmt::Display) -> Self {
        Prefix(format!("{}.{part}", self.0))
    }

    fn tensor(&self, leaf: &str, shape: Vec<usize>, kind: TensorKind) -> TensorSpec {
        TensorSpec { name: format!("{}.{leaf}", self.0), layer: self.0.clone(), shape, kind }
    }
}

impl fmt::Display for Prefix {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// What the optimiser does with a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TensorKind {
    /// Learned by the optimiser.
    Parameter,
    /// A BatchNorm running mean or variance: updated by the training forward, not learned.
    RunningStatistic,
}

/// One tensor of the state_dict as the tree names it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// The full reference name, `gcbs.3.gc1.att`.
    pub name: String,
    /// The layer it belongs to, `gcbs.3.gc1`.
    pub layer: String,
    pub shape: Vec<usize>,
    pub kind: TensorKind,
}

/// The BatchNorm buffer PyTorch keeps beside the running statistics. posecast stores one count
/// for the whole model and writes it under every BatchNorm, so `load_state_dict(strict=True)`
/// accepts the file.
pub const NUM_BATCHES_TRACKED: &str = "num_batches_tracked";

use TensorKind::{Parameter, RunningStatistic};

/// BatchNorm1d over the flattened (node, feature) vector.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchNorm<T = Vec<f32>> {
    pub weight: T,
    pub bias: T,
    pub running_mean: T,
    pub running_var: T,
}

impl<T> BatchNorm<T> {
    /// The layer's tensors, each of `len` (nodes x features) values.
    pub fn try_map<'a, U, E>(
        &'a self,
        p: &Prefix,
        len: usize,
        f: &mut impl FnMut(TensorSpec, &'a T) -> Result<U, E>,
    ) -> Result<BatchNorm<U>, E> {
        Ok(BatchNorm {
            weight: f(p.tensor("weight", vec![len], Parameter), &self.weight)?,
            bias: f(p.tensor("bias", vec![len], Parameter), &self.bias)?,
            running_mean: f(p.tensor("running_mean", vec![len], RunningStatistic), &self.running_mean)?,
            running_var: f(p.tensor("running_var", vec![len], RunningStatistic), &self.running_var)?,
        })
    }
}

/// A graph convolution `att @ (x @ weight) + bias`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GraphConv<T = Vec<f32>> {
    /// (features_in, features_out), row-major, not transposed.
    pub weight: T,
    /// Learned adjacency (nodes, nodes), row-major.
    pub att: T,
    pub bias: T,
}

impl<T> GraphConv<T> {
    pub fn try_map<'a, U, E>(
        &'a self,
        p: &Prefix,
        (nodes, features): (usize, usize),
        f: &mut impl FnMut(TensorSpec, &'a T) -> Result<U, E>,
    ) -> Result<GraphConv<U>, E> {
        Ok(GraphConv {
            weight: f(p.tensor("weight", vec![features, features], Parameter), &self.weight)?,
            att: f(p.tensor("att", vec![nodes, nodes], Parameter), &self.att)?,
            bias: f(p.tensor("bias", vec![features], Parameter), &self.bias)?,
        })
    }
}

/// A residual block: `x + tanh(bn2(gc2(tanh(bn1(gc1(x))))))` (dropout after each tanh in
/// training).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GcBlock<T = Vec<f32>> {
    pub gc1: GraphConv<T>,
    pub bn1: BatchNorm<T>,
    pub gc2: GraphConv<T>,
    pub bn2: BatchNorm<T>,
}

impl<T> GcBlock<T> {
    /// The names of the block's two graph convolutions under its prefix, in the order the
    /// forward applies them (the GPU labels its buffers with them).
    pub fn gc_prefixes(p: &Prefix) -> [Prefix; 2] {
        [p.pp("gc1"), p.pp("gc2")]
    }

    /// The block's two layers, each a graph convolution and the BatchNorm that follows it.
    pub fn layers(&self) -> [(&GraphConv<T>, &BatchNorm<T>); 2] {
        [(&self.gc1, &self.bn1), (&self.gc2, &self.bn2)]
    }

    /// Both graph convolutions, then both BatchNorms: the canonical order (see the module docs).
    pub fn try_map<'a, U, E>(
        &'a self,
        p: &Prefix,
        (nodes, features): (usize, usize),
        f: &mut impl FnMut(TensorSpec, &'a T) -> Result<U, E>,
    ) -> Result<GcBlock<U>, E> {
        let [gc1, gc2] = Self::gc_prefixes(p);
        Ok(GcBlock {
            gc1: self.gc1.try_map(&gc1, (nodes, features), f)?,
            gc2: self.gc2.try_map(&gc2, (nodes, features), f)?,
            bn1: self.bn1.try_map(&p.pp("bn1"), nodes * features, f)?,
            bn2: self.bn2.try_map(&p.pp("bn2"), nodes * features, f)?,
        })
    }
}

/// One TIM convolution bank, an `nn.Conv1d(1, filters, kernel)`: weight (filters, 1, kernel)
/// flattened, bias (filters).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ConvBank<T = Vec<f32>> {
    pub weight: T,
    pub bias: T,
}

impl<T> ConvBank<T> {
    pub fn try_map<'a, U, E>(
        &'a self,
        p: &Prefix,
        bank: &TimBank,
        f: &mut impl FnMut(TensorSpec, &'a T) -> Result<U, E>,
    ) -> Result<ConvBank<U>, E> {
        Ok(ConvBank {
            weight: f(p.tensor("weight", vec![bank.filters, 1, bank.kernel_size], Parameter), &self.weight)?,
            bias: f(p.tensor("bias", vec![bank.filters], Parameter), &self.bias)?,
        })
    }
}

/// The whole model: the TIM banks, the first BatchNorm (`bn1`, after the TIM), the residual
/// blocks and the output layer, with the config that gives every shape and the file's
/// `__metadata__`.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelWeights<T = Vec<f32>> {
    pub config: ModelConfig,
    pub tim: Vec<ConvBank<T>>,
    pub bn1: BatchNorm<T>,
    pub blocks: Vec<GcBlock<T>>,
    /// (seq_len, features), row-major, as `nn.Linear` stores it.
    pub final_weight: T,
    pub final_bias: T,
    /// `__metadata__` as read (or to be written).
    pub metadata: std::collections::BTreeMap<String, String>,
}

/// The prefix of TIM bank `i`.
pub fn tim_bank(i: usize) -> Prefix {
    Prefix::new("temporal_inception_mod").pp("convolutions").pp(i).pp("conv")
}

/// The prefix of the first BatchNorm, over the TIM's output.
pub fn input_norm() -> Prefix {
    Prefix::new("bn1")
}

/// The prefix of residual block `i`.
pub fn gc_block(i: usize) -> Prefix {
    Prefix::new("gcbs").pp(i)
}

/// The output layer `final`, an `nn.Linear(features, seq_len)` whose two tensors sit on
/// [`ModelWeights`] itself.
pub fn final_linear<'a, T, U, E>(
    (weight, bias): (&'a T, &'a T),
    (seq_len, features): (usize, usize),
    f: &mut impl FnMut(TensorSpec, &'a T) -> Result<U, E>,
) -> Result<(U, U), E> {
    let p = Prefix::new("final");
    Ok((f(p.tensor("weight", vec![seq_len, features], Parameter), weight)?, f(p.tensor("bias", vec![seq_len], Parameter), bias)?))
}

impl<T> ModelWeights<T> {
    /// Every tensor in the canonical order, `f` of its spec and of what sits there, into a
    /// tree of the same shape (config and metadata copied). The tree's banks and blocks must
    /// be as many as its config's: a mismatch is an error, never a shorter walk.
    pub fn try_map<'a, U, E: From<WeightError>>(
        &'a self,
        f: &mut impl FnMut(TensorSpec, &'a T) -> Result<U, E>,
    ) -> Result<ModelWeights<U>, E> {
        let c = &self.config;
        let (k, feats) = (c.nodes, c.features());
        let count = |what: &str, found: usize, expected: usize| {
            if found == expected {
                Ok(())
            } else {
                Err(WeightError::Structure(format!("the weights hold {found} {what}, their config {expected}")))
            }
        };
        count("TIM convolution banks", self.tim.len(), c.banks.len())?;
        count("graph convolution blocks", self.blocks.len(), c.blocks)?;
        let tim = self
            .tim
            .iter()
            .zip(&c.banks)
            .enumerate()
            .map(|(i, (conv, bank))| conv.try_map(&tim_bank(i), bank, f))
            .collect::<Result<_, _>>()?;
        let bn1 = self.bn1.try_map(&input_norm(), k * feats, f)?;
        let blocks = self.blocks.iter().enumerate().map(|(i, b)| b.try_map(&gc_block(i), (k, feats), f)).collect::<Result<_, _>>()?;
        let (final_weight, final_bias) = final_linear((&self.final_weight, &self.final_bias), (c.seq_len(), feats), f)?;
        Ok(ModelWeights { config: c.clone(), tim, bn1, blocks, final_weight, final_bias, metadata: self.metadata.clone() })
    }
}

impl ModelWeights<()> {
    /// The tree of a config, with nothing at its tensors.
    pub fn skeleton(config: &ModelConfig) -> Self {
        ModelWeights {
            config: config.clone(),
            tim: vec![ConvBank::default(); config.banks.len()],
            bn1: BatchNorm::default(),
            blocks: vec![GcBlock::default(); config.blocks],
            final_weight: (),
            final_bias: (),
            metadata: Default::default(),
        }
    }

    /// The tree of a config with `f` of each tensor's spec at its place, in the canonical order.
    pub fn from_specs<U>(config: &ModelConfig, mut f: impl FnMut(TensorSpec) -> U) -> ModelWeights<U> {
        match Self::skeleton(config).try_map(&mut |spec, _| Ok::<U, WeightError>(f(spec))) {
            Ok(tree) => tree,
            // `try_map` fails only on counts that disagree with the config, and a skeleton's
            // are the config's.
            Err(e) => unreachable!("a skeleton of its own config: {e}"),
        }
    }
}

/// Every tensor a model of this config has, in the canonical order (without
/// `num_batches_tracked`, which carries no weights).
pub fn tensor_specs(config: &ModelConfig) -> Vec<TensorSpec> {
    let mut specs = Vec::new();
    ModelWeights::from_specs(config, |spec| specs.push(spec));
    specs
}

/// The BatchNorm layers (`bn1`, `gcbs.0.bn1`, ...), each once, in the canonical order.
pub fn batchnorm_layers(config: &ModelConfig) -> Vec<String> {
    let mut layers: Vec<String> = Vec::new();
    for spec in tensor_specs(config) {
        if spec.kind == RunningStatistic && layers.last() != Some(&spec.layer) {
            layers.push(spec.layer);
        }
    }
    layers
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_follow_the_tree() {
        let c = ModelConfig::paper(10, 25);
        let specs = tensor_specs(&c);
        assert_eq!(specs.len(), 2 * 5 + 4 + 12 * 14 + 2);
        assert_eq!(specs[0].name, "temporal_inception_mod.convolutions.0.conv.weight");
        assert_eq!(specs[0].shape, [12, 1, 2]);
        assert_eq!(specs[10].name, "bn1.weight");
        // Per block: gc1, gc2, then the BatchNorms.
        let block1: Vec<&str> = specs[14 + 14..14 + 28].iter().map(|s| s.name.as_str()).collect();
        assert_eq!(block1[..4], ["gcbs.1.gc1.weight", "gcbs.1.gc1.att", "gcbs.1.gc1.bias", "gcbs.1.gc2.weight"]);
        assert_eq!(block1[6..8], ["gcbs.1.bn1.weight", "gcbs.1.bn1.bias"]);
        assert_eq!(specs[specs.len() - 2].shape, [35, 223]);
        let statistics = specs.iter().filter(|s| s.kind == RunningStatistic).count();
        assert_eq!(statistics, 2 * (1 + 2 * 12));
        assert!(specs
            .iter()
            .filter(|s| s.kind == RunningStatistic)
            .all(|s| s.name.ends_with("running_mean") || s.name.ends_with("running_var")));
        let layers = batchnorm_layers(&c);
        assert_eq!(layers.len(), 25);
        assert_eq!(layers[..3], ["bn1", "gcbs.0.bn1", "gcbs.0.bn2"]);
    }

    #[test]
    fn a_tree_that_disagrees_with_its_config_is_an_error() {
        let c = ModelConfig::paper(10, 10);
        let mut tree = ModelWeights::skeleton(&c);
        tree.blocks.pop();
        let err = tree.try_map(&mut |_, _| Ok::<(), WeightError>(())).unwrap_err();
        assert_eq!(err.to_string(), "inconsistent weights: the weights hold 11 graph convolution blocks, their config 12");
        let mut tree = ModelWeights::skeleton(&c);
        tree.tim.push(ConvBank::default());
        assert!(tree.try_map(&mut |_, _| Ok::<(), WeightError>(())).unwrap_err().to_string().contains("6 TIM convolution banks"));
    }
}
