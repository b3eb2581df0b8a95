//! The eval-mode model both inference backends run: every BatchNorm (with the graph
//! convolution's bias before it) folded into one per-(node, feature) affine `x * scale + shift`,
//! computed here once at load for the CPU backend and the GPU upload alike.

use super::tree::{gc_block, GcBlock};
use super::{BatchNorm, ModelWeights};

/// Per-(node, feature) affine: `y = x * scale + shift`, over the flattened (node, feature) vector.
#[derive(Clone, Debug, PartialEq)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

impl BatchNorm {
    /// Eval-mode BatchNorm as `y = x * scale + shift`, with a bias `pre_bias[f]` added to the
    /// input first (the graph convolution's bias, one per feature, the same for every node).
    pub fn fold(&self, eps: f32, pre_bias: Option<&[f32]>) -> Affine {
        let n = self.weight.len();
        let mut scale = Vec::with_capacity(n);
        let mut shift = Vec::with_capacity(n);
        for i in 0..n {
            let s = self.weight[i] / (self.running_var[i] + eps).sqrt();
            let b = pre_bias.map_or(0.0, |p| p[i % p.len()]);
            scale.push(s);
            shift.push((b - self.running_mean[i]) * s + self.bias[i]);
        }
        Affine { scale, shift }
    }
}

/// One graph convolution of the eval-mode forward: `tanh((att @ (x @ weight)) * scale + shift)`.
pub struct FoldedLayer<'a> {
    /// The graph convolution's reference name, `gcbs.{block}.gc{1,2}`.
    pub name: String,
    /// (F, F) row-major, `x @ weight`.
    pub weight: &'a [f32],
    /// (nodes, nodes) row-major.
    pub att: &'a [f32],
    /// Its bias and the BatchNorm after it.
    pub affine: Affine,
}

/// The eval-mode model's BatchNorms folded; the TIM and the output layer are used as they are.
pub struct Folded<'a> {
    /// The first BatchNorm (`bn1`, over the TIM's output).
    pub bn1: Affine,
    /// Two layers per block, in forward order: gc1 (+ bn1, tanh), gc2 (+ bn2, tanh, + the
    /// block's input).
    pub layers: Vec<FoldedLayer<'a>>,
}

impl ModelWeights {
    pub fn folded(&self) -> Folded<'_> {
        let eps = self.config.bn_eps;
        let mut layers = Vec::with_capacity(2 * self.blocks.len());
        for (i, block) in self.blocks.iter().enumerate() {
            for (name, (gc, bn)) in GcBlock::<Vec<f32>>::gc_prefixes(&gc_block(i)).into_iter().zip(block.layers()) {
                layers.push(FoldedLayer { name: name.to_string(), weight: &gc.weight, att: &gc.att, affine: bn.fold(eps, Some(&gc.bias)) });
            }
        }
        Folded { bn1: self.bn1.fold(eps, None), layers }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;

    /// The fold is the eval-mode BatchNorm of (x + bias), element by element.
    #[test]
    fn folded_affine_is_batchnorm_of_the_biased_input() {
        let c = ModelConfig::paper(10, 10);
        let w = ModelWeights::random(&c, 5);
        let folded = w.folded();
        assert_eq!(folded.layers.len(), 24);
        assert_eq!(folded.layers[3].name, "gcbs.1.gc2");
        let (gc, bn) = (&w.blocks[1].gc2, &w.blocks[1].bn2);
        let f = c.features();
        for i in [0, 1, f, 5 * f + 7, c.nodes * f - 1] {
            let x = 0.37f32;
            let want = ((x + gc.bias[i % f]) - bn.running_mean[i]) / (bn.running_var[i] + c.bn_eps).sqrt() * bn.weight[i] + bn.bias[i];
            let a = &folded.layers[3].affine;
            let got = x * a.scale[i] + a.shift[i];
            assert!((got - want).abs() < 1e-5, "{i}: {got} vs {want}");
        }
        let input = &folded.bn1;
        let want = (0.37 - w.bn1.running_mean[9]) / (w.bn1.running_var[9] + c.bn_eps).sqrt() * w.bn1.weight[9] + w.bn1.bias[9];
        assert!((0.37 * input.scale[9] + input.shift[9] - want).abs() < 1e-5);
        assert_eq!(folded.layers[3].att, &gc.att[..]);
    }
}
