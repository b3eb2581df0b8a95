//! The trainable parameters' one fixed order, shared by both training engines, the optimiser
//! and the checkpoints (which store Adam's moments by position: `optim.m.{i}`).
//!
//! The order is not written out here: it is the parameter tree's canonical order
//! ([`crate::weights::tree`]) without the BatchNorm running statistics, and [`ParamIndex`] is
//! that tree with each parameter's position at its place.

use crate::config::ModelConfig;
use crate::weights::{tensor_specs, BatchNorm, GraphConv, ModelWeights, TensorKind, TensorSpec};

/// Parameters (or gradients, or optimiser moments) as flat vectors, in [`ParamIndex`] order.
pub type Params = Vec<Vec<f32>>;

/// The trainable tensors' specs, in the trainer's order.
pub fn trainable_tensors(c: &ModelConfig) -> Vec<TensorSpec> {
    tensor_specs(c).into_iter().filter(|spec| spec.kind == TensorKind::Parameter).collect()
}

/// The trainable values of a model, borrowed, in the trainer's order.
///
/// # Panics
/// As [`ModelWeights::named_tensors`]: only on weights assembled inconsistently with their config.
pub fn trainable_values(w: &ModelWeights) -> Vec<&[f32]> {
    match w.tensors() {
        Ok(tensors) => tensors.into_iter().filter(|(spec, _)| spec.kind == TensorKind::Parameter).map(|(_, values)| values).collect(),
        Err(e) => panic!("{e}"),
    }
}

/// The trainable values of a model, copied, in the trainer's order.
pub fn params_from_weights(w: &ModelWeights) -> Params {
    trainable_values(w).into_iter().map(<[f32]>::to_vec).collect()
}

/// Where each parameter sits in [`Params`]: the model's tree with, at each parameter, its
/// position (at each running statistic, its position among the statistics, which no caller
/// asks for). Block layers are numbered `l = 2 * block + j`, `j` = 0 for the block's first
/// graph convolution and BatchNorm, 1 for its second.
#[derive(Clone, Debug)]
pub struct ParamIndex {
    names: Vec<String>,
    at: ModelWeights<usize>,
}

impl ParamIndex {
    pub fn new(c: &ModelConfig) -> Self {
        let mut names = Vec::new();
        let mut statistics = 0;
        let at = ModelWeights::from_specs(c, |spec| match spec.kind {
            TensorKind::Parameter => {
                names.push(spec.name);
                names.len() - 1
            }
            TensorKind::RunningStatistic => {
                statistics += 1;
                statistics - 1
            }
        });
        ParamIndex { names, at }
    }

    /// How many parameter tensors there are.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// The reference name of parameter `i`.
    pub fn name(&self, i: usize) -> &str {
        &self.names[i]
    }

    /// Block layer `l`: its graph convolution and the BatchNorm after it.
    fn layer(&self, l: usize) -> (&GraphConv<usize>, &BatchNorm<usize>) {
        self.at.blocks[l / 2].layers()[l % 2]
    }

    pub fn conv_w(&self, bank: usize) -> usize {
        self.at.tim[bank].weight
    }
    pub fn conv_b(&self, bank: usize) -> usize {
        self.at.tim[bank].bias
    }
    /// The first BatchNorm's (`bn1`, over the TIM) scale.
    pub fn bn1_w(&self) -> usize {
        self.at.bn1.weight
    }
    pub fn bn1_b(&self) -> usize {
        self.at.bn1.bias
    }
    pub fn gc_w(&self, l: usize) -> usize {
        self.layer(l).0.weight
    }
    pub fn gc_att(&self, l: usize) -> usize {
        self.layer(l).0.att
    }
    pub fn gc_bias(&self, l: usize) -> usize {
        self.layer(l).0.bias
    }
    pub fn bn_w(&self, l: usize) -> usize {
        self.layer(l).1.weight
    }
    pub fn bn_b(&self, l: usize) -> usize {
        self.layer(l).1.bias
    }
    pub fn final_w(&self) -> usize {
        self.at.final_weight
    }
    pub fn final_b(&self) -> usize {
        self.at.final_bias
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Checkpoints store Adam's moments by position, so this layout is a file format: the
    /// committed checkpoints were written with it (the order the trainer had before it was
    /// derived from the reference names). A change here must come with a checkpoint migration.
    #[test]
    fn positions_are_the_checkpoint_layout() {
        let c = ModelConfig::paper(10, 25);
        let idx = ParamIndex::new(&c);
        let banks = c.banks.len();
        assert_eq!(idx.len(), 2 * banks + 2 + 10 * c.blocks + 2);
        for i in 0..banks {
            assert_eq!((idx.conv_w(i), idx.conv_b(i)), (2 * i, 2 * i + 1));
        }
        assert_eq!((idx.bn1_w(), idx.bn1_b()), (2 * banks, 2 * banks + 1));
        for l in 0..2 * c.blocks {
            let block = 2 * banks + 2 + 10 * (l / 2);
            let gc = block + 3 * (l % 2);
            assert_eq!((idx.gc_w(l), idx.gc_att(l), idx.gc_bias(l)), (gc, gc + 1, gc + 2), "layer {l}");
            let bn = block + 6 + 2 * (l % 2);
            assert_eq!((idx.bn_w(l), idx.bn_b(l)), (bn, bn + 1), "layer {l}");
        }
        assert_eq!((idx.final_w(), idx.final_b()), (idx.len() - 2, idx.len() - 1));
        assert_eq!(idx.name(idx.gc_att(3)), "gcbs.1.gc2.att");
        assert_eq!(idx.name(idx.bn_b(22)), "gcbs.11.bn1.bias");
    }

    #[test]
    fn params_follow_the_index() {
        let c = ModelConfig::paper(10, 10);
        let w = ModelWeights::random(&c, 7);
        let idx = ParamIndex::new(&c);
        let p = params_from_weights(&w);
        let shapes = trainable_tensors(&c);
        assert_eq!(p.len(), idx.len());
        assert_eq!(shapes.len(), idx.len());
        for (i, (values, spec)) in p.iter().zip(&shapes).enumerate() {
            assert_eq!(idx.name(i), spec.name);
            assert_eq!(values.len(), spec.shape.iter().product::<usize>(), "{}", spec.name);
        }
        assert_eq!(p[idx.gc_att(5)], w.blocks[2].gc2.att);
        assert_eq!(p[idx.bn_w(0)], w.blocks[0].bn1.weight);
        assert_eq!(p[idx.conv_b(4)], w.tim[4].bias);
        assert_eq!(p[idx.final_b()], w.final_bias);
    }
}
