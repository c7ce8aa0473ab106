//! Adam with its moments in plain tensors, so they can be written to a checkpoint (tch's
//! optimiser wrapper does not expose its state).
//!
//! tch 0.27 binds neither libtorch's fused Adam nor its `_foreach_` kernels, so the update
//! is seven in-place or out-variant operations per variable; it runs them block by block
//! ([`BLOCK`] values at a time) so that a block's parameter, gradient, both moments and
//! the scratch stay in the cores' caches across the seven passes, and each value travels
//! from memory about once each way, as in a fused kernel.
//!
//! Two ways to step: [`Adam::step`] on the variables' accumulated `.grad`, or
//! [`Adam::begin_step`] then, for each variable, either [`Adam::update`] (of the variable
//! or of one row of a stacked ensemble variable) with a gradient in hand, or
//! [`Adam::stage`] of its rows' gradients one by one and [`Adam::update_staged`]. The
//! learner's steps update each critic's large weight matrices right after its backward,
//! with no gradient buffer in between, and stage the small vectors (biases, LayerNorm
//! gains and shifts) to update each of them once for all critics.

use super::nets::sorted_variables;
use tch::{Tensor, nn};

/// Values per block of the update: 128 Ki floats, 512 KiB per tensor, 2.5 MiB for the
/// five tensors a block touches, split between the threads' caches.
pub const BLOCK: i64 = 1 << 17;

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

/// The coefficients of one Adam step, from [`Adam::begin_step`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamStep {
    beta1: f64,
    beta2: f64,
    /// `−c1 / (lr·√c2)` with `c_k = 1 − β_k^t`.
    scale: f64,
    /// `−ε·c1 / lr`.
    offset: f64,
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

    /// The index of the variable that is `tensor` (the same storage), for [`Adam::update`].
    pub fn index_of(&self, tensor: &Tensor) -> Option<usize> {
        let ptr = tensor.data_ptr();
        self.params
            .iter()
            .position(|(_, p)| p.data_ptr() == ptr && p.size() == tensor.size())
    }

    /// One bias-corrected Adam step on the current gradients (variables without one are
    /// left alone).
    pub fn step(&mut self) {
        let step = self.begin_step();
        for index in 0..self.params.len() {
            let g = self.params[index].1.grad();
            if g.defined() {
                self.update(&step, index, None, &g);
            }
        }
    }

    /// Starts a step: counts it and returns its coefficients. Every variable the step
    /// trains then gets its [`Adam::update`], exactly once.
    pub fn begin_step(&mut self) -> AdamStep {
        self.steps += 1;
        let t = self.steps as f64;
        let correction1 = 1.0 - self.beta1.powf(t);
        let correction2 = 1.0 - self.beta2.powf(t);
        // p ← p − lr/c1 · m / (√v/√c2 + ε) = p + m / d with d = √v·scale + offset.
        AdamStep {
            beta1: self.beta1,
            beta2: self.beta2,
            scale: -correction1 / (self.lr * correction2.sqrt()),
            offset: -self.eps * correction1 / self.lr,
        }
    }

    /// Updates variable `index` (in name order; see [`Adam::index_of`]), or only its row
    /// `row` along the first dimension (one member of a stacked ensemble variable), with
    /// `grad`, the gradient of that variable or row (any shape with as many values).
    ///
    /// Every operation writes in place or into the variable's scratch buffer (fresh
    /// multi-megabyte temporaries would cost more in page faults than the arithmetic), on
    /// one block of [`BLOCK`] values after the other.
    pub fn update(&self, step: &AdamStep, index: usize, row: Option<i64>, grad: &Tensor) {
        self.update_with(step, index, row, grad);
    }

    /// Copies `grad` into row `row` of variable `index`'s staging buffer (or the whole
    /// buffer), for [`Adam::update_staged`]; every row must be staged before that.
    pub fn stage(&self, index: usize, row: Option<i64>, grad: &Tensor) {
        let scratch = &self.scratch[index];
        let target = match row {
            Some(r) => scratch.get(r),
            None => scratch.shallow_clone(),
        };
        tch::no_grad(|| target.view([-1]).copy_(&grad.reshape([-1])));
    }

    /// Updates variable `index` with the gradient staged by [`Adam::stage`].
    pub fn update_staged(&self, step: &AdamStep, index: usize) {
        // The update reads each block of the gradient before it first writes the scratch,
        // so the staged gradient may live in the scratch itself.
        self.update_with(step, index, None, &self.scratch[index]);
    }

    fn update_with(&self, step: &AdamStep, index: usize, row: Option<i64>, grad: &Tensor) {
        // Views, never copies: the variable and its moments are contiguous.
        let pick = |t: &Tensor| match row {
            Some(r) => t.get(r).view([-1]),
            None => t.view([-1]),
        };
        tch::no_grad(|| {
            let p = pick(&self.params[index].1);
            let m = pick(&self.first[index]);
            let v = pick(&self.second[index]);
            let g = grad.reshape([-1]);
            let s = pick(&self.scratch[index]);
            let numel = p.size()[0];
            let mut start = 0;
            while start < numel {
                let len = BLOCK.min(numel - start);
                let block = |x: &Tensor| x.narrow(0, start, len);
                let (mut p, g, mut m, mut v, mut s) =
                    (block(&p), block(&g), block(&m), block(&v), block(&s));
                // m ← β1·m + (1−β1)·g; v ← β2·v + (1−β2)·g².
                let _ = m.lerp_(&g, 1.0 - step.beta1);
                let _ = g.mul_out(&s, &g);
                let _ = v.lerp_(&s, 1.0 - step.beta2);
                // s ← d = √v·scale + offset; p ← p + m / d.
                let _ = v.sqrt_out(&s);
                let _ = s.g_mul_scalar_(step.scale);
                let _ = s.g_add_scalar_(step.offset);
                let _ = p.addcdiv_(&m, &s);
                start += len;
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

    #[test]
    fn row_updates_and_staged_updates_equal_a_whole_step() {
        let grads = [
            Tensor::from_slice(&[0.5f32, -2.0, 0.0, 3.0, 1.0, -1.0]).reshape([2, 3]),
            Tensor::from_slice(&[1.0f32, 1.0, -1.0, 0.25, -4.0, 2.0]).reshape([2, 3]),
        ];
        let run = |how: usize| {
            let vs = nn::VarStore::new(Device::Cpu);
            let p = vs.root().var("p", &[2, 3], nn::Init::Const(1.0));
            let mut adam = Adam::new(&vs, 0.1);
            let index = adam.index_of(&p).expect("p is a variable");
            for g in &grads {
                match how {
                    0 => {
                        adam.zero_grad();
                        (&p * g).sum(Kind::Float).backward();
                        adam.step();
                    }
                    1 => {
                        let step = adam.begin_step();
                        for row in 0..2 {
                            adam.update(&step, index, Some(row), &g.get(row));
                        }
                    }
                    _ => {
                        let step = adam.begin_step();
                        for row in 0..2 {
                            adam.stage(index, Some(row), &g.get(row));
                        }
                        adam.update_staged(&step, index);
                    }
                }
            }
            assert_eq!(adam.steps(), 2);
            Vec::<f32>::try_from(p.reshape([-1])).expect("floats")
        };
        let whole = run(0);
        assert_eq!(run(1), whole);
        assert_eq!(run(2), whole);
        assert!(
            whole.iter().all(|&x| x != 1.0),
            "every value moved: {whole:?}"
        );
    }
}
