//! Adam (as `torch.optim.Adam`, no weight decay) with its state exposed for checkpoints, and
//! gradient-norm clipping (as `clip_grad_norm_`).

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

pub struct Adam {
    pub vars: Vec<Var>,
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
    pub step: u64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Adam {
    pub fn new(vars: Vec<Var>) -> Result<Self> {
        let m = vars.iter().map(|v| v.as_tensor().zeros_like()).collect::<Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Adam { vars, m, v, step: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8 })
    }

    /// Clip the gradients to a total L2 norm of `max_norm`, then take one step at `lr`.
    /// Returns the norm before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64, max_norm: Option<f64>) -> Result<f64> {
        let gs: Vec<Tensor> = self
            .vars
            .iter()
            .map(|v| match grads.get(v.as_tensor()) {
                // Detached: a gradient still linked to the step's graph would keep every
                // earlier step's graph alive through the moments.
                Some(g) => Ok(g.detach()),
                None => v.as_tensor().zeros_like(),
            })
            .collect::<Result<_>>()?;
        let mut total = 0f64;
        for g in &gs {
            total += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        let norm = total.sqrt();
        let scale = match max_norm {
            Some(max) if norm.is_finite() => (max / (norm + 1e-6)).min(1.0),
            _ => 1.0,
        };
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        for (i, var) in self.vars.iter().enumerate() {
            let g = if scale < 1.0 { (&gs[i] * scale)? } else { gs[i].clone() };
            self.m[i] = ((&self.m[i] * self.beta1)? + (&g * (1.0 - self.beta1))?)?.detach();
            self.v[i] = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?.detach();
            let denom = ((self.v[i].sqrt()? / bc2.sqrt())? + self.eps)?;
            let update = ((&self.m[i] / denom)? * (lr / bc1))?;
            var.set(&(var.as_tensor() - update)?)?;
        }
        Ok(norm)
    }
}
