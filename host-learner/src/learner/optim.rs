//! Adam with its moments in plain tensors, so they can be written to a checkpoint (tch's
//! optimiser wrapper does not expose its state).

use super::nets::sorted_variables;
use tch::{Tensor, nn};

/// Adam (Kingma & Ba) over the variables of one var store, in name order.
#[derive(Debug)]
pub struct Adam {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    steps: u64,
    params: Vec<(String, Tensor)>,
    first: Vec<Tensor>,
    second: Vec<Tensor>,
    scratch: Vec<Tensor>,
}

impl Adam {
    /// Adam with PyTorch's defaults (β = 0.9, 0.999, ε = 1e-8) at step size `lr`.
    pub fn new(vs: &nn::VarStore, lr: f64) -> Self {
        let params = sorted_variables(vs);
        let zeros = |p: &(String, Tensor)| p.1.zeros_like();
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            steps: 0,
            first: params.iter().map(zeros).collect(),
            second: params.iter().map(zeros).collect(),
            scratch: params.iter().map(zeros).collect(),
            params,
        }
    }

    /// Clears the gradients of every variable.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// One bias-corrected Adam step on the current gradients.
    ///
    /// Every operation writes in place or into a per-variable scratch buffer: fresh
    /// multi-megabyte temporaries would cost more in page faults than the arithmetic.
    pub fn step(&mut self) {
        self.steps += 1;
        let t = self.steps as f64;
        let correction1 = 1.0 - self.beta1.powf(t);
        let correction2 = 1.0 - self.beta2.powf(t);
        let step_size = self.lr / correction1;
        let inv_sqrt_correction2 = 1.0 / correction2.sqrt();
        tch::no_grad(|| {
            for ((((_, p), m), v), s) in self
                .params
                .iter_mut()
                .zip(&mut self.first)
                .zip(&mut self.second)
                .zip(&mut self.scratch)
            {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                // m ← β1·m + (1−β1)·g; v ← β2·v + (1−β2)·g².
                let _ = m.lerp_(&g, 1.0 - self.beta1);
                let _ = g.mul_out(s, &g);
                let _ = v.lerp_(s, 1.0 - self.beta2);
                // p ← p − lr/(1−β1^t) · m / (√v / √(1−β2^t) + ε).
                let _ = v.sqrt_out(s);
                let _ = s.g_mul_scalar_(inv_sqrt_correction2);
                let _ = s.g_add_scalar_(self.eps);
                let _ = m.div_out(s, s);
                let _ = s.g_mul_scalar_(-step_size);
                let _ = p.g_add_(s);
            }
        });
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The state as named tensors: `m.<var>` and `v.<var>`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for (((name, _), m), v) in self.params.iter().zip(&self.first).zip(&self.second) {
            out.push((format!("m.{name}"), m.shallow_clone()));
            out.push((format!("v.{name}"), v.shallow_clone()));
        }
        out
    }

    /// Restores the step count; moments are restored through [`Adam::state`]'s tensors.
    pub fn set_steps(&mut self, steps: u64) {
        self.steps = steps;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn matches_the_adam_formula_for_two_steps() {
        let vs = nn::VarStore::new(Device::Cpu);
        let p = vs.root().var("p", &[3], nn::Init::Const(1.0));
        let mut adam = Adam::new(&vs, 0.1);
        let grads = [[0.5f64, -2.0, 0.0], [1.0, 1.0, -1.0]];
        let (mut m, mut v, mut x) = ([0.0f64; 3], [0.0f64; 3], [1.0f64; 3]);
        for (t, g) in grads.iter().enumerate() {
            adam.zero_grad();
            let coeffs = Tensor::from_slice(&g.map(|x| x as f32));
            (&p * &coeffs).sum(Kind::Float).backward();
            adam.step();
            let t = (t + 1) as i32;
            for i in 0..3 {
                m[i] = 0.9 * m[i] + 0.1 * g[i];
                v[i] = 0.999 * v[i] + 0.001 * g[i] * g[i];
                let mhat = m[i] / (1.0 - 0.9f64.powi(t));
                let vhat = v[i] / (1.0 - 0.999f64.powi(t));
                x[i] -= 0.1 * mhat / (vhat.sqrt() + 1e-8);
            }
        }
        let got = Vec::<f32>::try_from(&p).expect("floats");
        for (g, w) in got.iter().zip(x) {
            assert!((f64::from(*g) - w).abs() < 1e-5, "{got:?} vs {x:?}");
        }
        assert_eq!(adam.steps(), 2);
    }
}
