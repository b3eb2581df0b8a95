//! The trainable parameters' one fixed order, shared by both training engines, the optimiser
//! and the checkpoints (which store Adam's moments by position: `optim.m.{i}`).
//!
//! The order is not written out here: it is the reference state_dict's order
//! ([`crate::weights::expected_tensors`]) without the BatchNorm running statistics, and every
//! position is found by name. Per TIM bank weight and bias; bn1 weight, bias; per block gc1
//! (weight, att, bias), gc2 (weight, att, bias), bn1 (weight, bias), bn2 (weight, bias); final
//! weight, bias.

use crate::config::ModelConfig;
use crate::weights::{conv_bias_name, conv_weight_name, expected_tensors, ModelWeights};

/// Parameters (or gradients, or optimiser moments) as flat vectors, in [`ParamIndex`] order.
pub type Params = Vec<Vec<f32>>;

/// Whether a reference tensor is learned by the optimiser (the running statistics are not).
pub fn is_trainable(name: &str) -> bool {
    !(name.ends_with(".running_mean") || name.ends_with(".running_var"))
}

/// The trainable tensors' reference names and shapes, in the trainer's order.
pub fn trainable_tensors(c: &ModelConfig) -> Vec<(String, Vec<usize>)> {
    expected_tensors(c).into_iter().filter(|(name, _)| is_trainable(name)).collect()
}

/// The trainable values of a model, borrowed, in the trainer's order.
pub fn trainable_values(w: &ModelWeights) -> Vec<&[f32]> {
    w.named_tensors().into_iter().filter(|(name, _, _)| is_trainable(name)).map(|(_, _, v)| v).collect()
}

/// The trainable values of a model, copied, in the trainer's order.
pub fn params_from_weights(w: &ModelWeights) -> Params {
    trainable_values(w).into_iter().map(<[f32]>::to_vec).collect()
}

/// Where each parameter sits in [`Params`]. Block layers are numbered `l = 2 * block + j`,
/// `j` = 0 for the block's first graph convolution and BatchNorm, 1 for its second.
#[derive(Clone, Debug)]
pub struct ParamIndex {
    names: Vec<String>,
    conv_w: Vec<usize>,
    conv_b: Vec<usize>,
    bn0_w: usize,
    bn0_b: usize,
    gc_w: Vec<usize>,
    gc_att: Vec<usize>,
    gc_bias: Vec<usize>,
    bn_w: Vec<usize>,
    bn_b: Vec<usize>,
    final_w: usize,
    final_b: usize,
}

impl ParamIndex {
    pub fn new(c: &ModelConfig) -> Self {
        let names: Vec<String> = trainable_tensors(c).into_iter().map(|(name, _)| name).collect();
        // Every name asked for below is one `expected_tensors` writes for this config, so a
        // miss is a bug in this file, never bad input.
        let at = |name: String| names.iter().position(|n| *n == name).unwrap_or_else(|| panic!("no trainable tensor {name}"));
        let layers = 2 * c.blocks;
        let per_layer = |module: &str, part: &str| -> Vec<usize> {
            (0..layers).map(|l| at(format!("gcbs.{}.{module}{}.{part}", l / 2, l % 2 + 1))).collect()
        };
        ParamIndex {
            conv_w: (0..c.banks.len()).map(|i| at(conv_weight_name(i))).collect(),
            conv_b: (0..c.banks.len()).map(|i| at(conv_bias_name(i))).collect(),
            bn0_w: at("bn1.weight".into()),
            bn0_b: at("bn1.bias".into()),
            gc_w: per_layer("gc", "weight"),
            gc_att: per_layer("gc", "att"),
            gc_bias: per_layer("gc", "bias"),
            bn_w: per_layer("bn", "weight"),
            bn_b: per_layer("bn", "bias"),
            final_w: at("final.weight".into()),
            final_b: at("final.bias".into()),
            names,
        }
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

    pub fn conv_w(&self, bank: usize) -> usize {
        self.conv_w[bank]
    }
    pub fn conv_b(&self, bank: usize) -> usize {
        self.conv_b[bank]
    }
    pub fn bn0_w(&self) -> usize {
        self.bn0_w
    }
    pub fn bn0_b(&self) -> usize {
        self.bn0_b
    }
    pub fn gc_w(&self, l: usize) -> usize {
        self.gc_w[l]
    }
    pub fn gc_att(&self, l: usize) -> usize {
        self.gc_att[l]
    }
    pub fn gc_bias(&self, l: usize) -> usize {
        self.gc_bias[l]
    }
    pub fn bn_w(&self, l: usize) -> usize {
        self.bn_w[l]
    }
    pub fn bn_b(&self, l: usize) -> usize {
        self.bn_b[l]
    }
    pub fn final_w(&self) -> usize {
        self.final_w
    }
    pub fn final_b(&self) -> usize {
        self.final_b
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
        assert_eq!((idx.bn0_w(), idx.bn0_b()), (2 * banks, 2 * banks + 1));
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
        for (i, (values, (name, shape))) in p.iter().zip(&shapes).enumerate() {
            assert_eq!(idx.name(i), name);
            assert_eq!(values.len(), shape.iter().product::<usize>(), "{name}");
        }
        assert_eq!(p[idx.gc_att(5)], w.blocks[2].gc2.att);
        assert_eq!(p[idx.bn_w(0)], w.blocks[0].bn1.weight);
        assert_eq!(p[idx.conv_b(4)], w.tim[4].bias);
        assert_eq!(p[idx.final_b()], w.final_bias);
    }
}
