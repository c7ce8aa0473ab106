//! Adam with its moments in plain tensors, so they can be written to a checkpoint (tch's
//! optimiser wrapper does not expose its state).
//!
//! tch 0.27 binds neither libtorch's fused Adam nor its `_foreach_` kernels. On the CPU
//! the update is therefore one fused pass of plain Rust arithmetic over the tensors'
//! memory ([`AdamSlice::update`]): each value of the parameter and its two moments is read
//! and written once, the gradient read once. On another device it is seven in-place
//! libtorch operations, block by block ([`BLOCK`] values at a time) so that a block stays
//! in cache across the seven passes.
//!
//! Two ways to step: [`Adam::step`] on the variables' accumulated `.grad`, or
//! [`Adam::begin_step`] then, for each variable, either [`Adam::update`] (of the variable
//! or of one row of a stacked ensemble variable) with a gradient in hand, or
//! [`Adam::stage`] of its rows' gradients one by one and [`Adam::update_staged`]; an
//! [`AdamSlice`] does either for one row from another thread. The learner's critic step
//! updates each critic's rows of the large weight matrices from its own gradient, on the
//! thread that computed it, and stages the small vectors (biases, LayerNorm gains and
//! shifts) to update each of them once for all critics.

use super::simd::vectorised;
use crate::learner::nets::sorted_variables;
use tch::{Device, Kind, Tensor, nn};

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
    /// `grad`, the gradient of that variable or row (any shape with as many values), as
    /// [`AdamSlice::update`] does it.
    pub fn update(&self, step: &AdamStep, index: usize, row: Option<i64>, grad: &Tensor) {
        self.slice(index, row).update(step, grad);
    }

    /// Copies `grad` into row `row` of variable `index`'s staging buffer (or the whole
    /// buffer), for [`Adam::update_staged`]; every row must be staged before that.
    pub fn stage(&self, index: usize, row: Option<i64>, grad: &Tensor) {
        self.slice(index, row).stage(grad);
    }

    /// Updates variable `index` with the gradient staged by [`Adam::stage`].
    pub fn update_staged(&self, step: &AdamStep, index: usize) {
        // The update reads each block of the gradient before it first writes the scratch,
        // so the staged gradient may live in the scratch itself.
        self.slice(index, None).update(step, &self.scratch[index]);
    }

    /// Variable `index`'s row `row` (or the whole variable), its moments and its scratch
    /// as views: an [`AdamSlice`] updates or stages them from another thread (libtorch
    /// tensors are `Send`, not `Sync`). Slices of different rows touch disjoint memory.
    pub fn slice(&self, index: usize, row: Option<i64>) -> AdamSlice {
        // Views, never copies: the variable and its moments are contiguous.
        let pick = |t: &Tensor| {
            tch::no_grad(|| match row {
                Some(r) => t.get(r).view([-1]),
                None => t.view([-1]),
            })
        };
        AdamSlice {
            param: pick(&self.params[index].1),
            first: pick(&self.first[index]),
            second: pick(&self.second[index]),
            scratch: pick(&self.scratch[index]),
        }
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

/// One variable, or one row of it, with its Adam moments and scratch, as views
/// ([`Adam::slice`]).
#[derive(Debug)]
pub struct AdamSlice {
    param: Tensor,
    first: Tensor,
    second: Tensor,
    scratch: Tensor,
}

impl AdamSlice {
    /// One Adam update of the slice with `grad` (any shape with as many values).
    ///
    /// On the CPU, one pass of plain arithmetic over the slice's memory: each value of
    /// the parameter and its moments is read and written once, the gradient read once
    /// (`fused_update`). Elsewhere (a GPU), libtorch operations block by block
    /// ([`AdamSlice::update_by_blocks`]).
    pub fn update(&self, step: &AdamStep, grad: &Tensor) {
        let grad = grad.reshape([-1]);
        let on_cpu =
            |t: &Tensor| t.device() == Device::Cpu && t.kind() == Kind::Float && t.is_contiguous();
        let n = self.param.numel();
        let parts = [&self.param, &self.first, &self.second, &grad];
        if !parts.iter().all(|t| on_cpu(t) && t.numel() == n) {
            self.update_by_blocks(step, &grad);
            return;
        }
        if n == 0 {
            return;
        }
        let float = |t: &Tensor| t.data_ptr().cast::<f32>();
        let (p, m, v, g) = (
            float(&self.param),
            float(&self.first),
            float(&self.second),
            float(&grad),
        );
        // SAFETY: the four tensors are contiguous float32 CPU tensors of `n` values each,
        // so each pointer addresses `n` live floats. The parameter and the two moments
        // are three distinct allocations ([`Adam::new`]); the gradient is another
        // tensor's memory (a fresh gradient, or the scratch buffer, a fourth allocation).
        // No other thread touches these values during a step: a slice is one
        // variable's row, and the rows of one variable are updated by one thread each.
        unsafe {
            fused_update(
                step,
                std::slice::from_raw_parts_mut(p, n),
                std::slice::from_raw_parts_mut(m, n),
                std::slice::from_raw_parts_mut(v, n),
                std::slice::from_raw_parts(g, n),
            );
        }
    }

    /// [`AdamSlice::update`] as libtorch operations, in place or into the scratch
    /// (fresh multi-megabyte temporaries would cost more in page faults than the
    /// arithmetic), on one block of [`BLOCK`] values after the other.
    pub fn update_by_blocks(&self, step: &AdamStep, grad: &Tensor) {
        tch::no_grad(|| {
            let g = grad.reshape([-1]);
            let numel = self.param.size()[0];
            let mut start = 0;
            while start < numel {
                let len = BLOCK.min(numel - start);
                let block = |x: &Tensor| x.narrow(0, start, len);
                let (mut p, g, mut m, mut v, mut s) = (
                    block(&self.param),
                    block(&g),
                    block(&self.first),
                    block(&self.second),
                    block(&self.scratch),
                );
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

    /// Copies `grad` into the slice's scratch, the staging buffer of
    /// [`Adam::update_staged`].
    pub fn stage(&self, grad: &Tensor) {
        let mut scratch = self.scratch.shallow_clone();
        tch::no_grad(|| scratch.copy_(&grad.reshape([-1])));
    }
}

vectorised! {
    /// One Adam step over plain memory, the same arithmetic as the block-by-block libtorch
    /// operations: `m ← m + (1−β1)(g − m)`, `v ← v + (1−β2)(g² − v)`,
    /// `p ← p + m / (√v·scale + offset)`, in float32.
    fused_update(step: &AdamStep, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
        let w1 = (1.0 - step.beta1) as f32;
        let w2 = (1.0 - step.beta2) as f32;
        let scale = step.scale as f32;
        let offset = step.offset as f32;
        for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
            *m += w1 * (g - *m);
            *v += w2 * (g * g - *v);
            *p += *m / (v.sqrt() * scale + offset);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::rng::LearnerRng;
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

    #[test]
    fn the_fused_cpu_pass_equals_the_block_by_block_operations() {
        // More values than one block, and not a multiple of it.
        let n = BLOCK * 2 + 777;
        // Draws from a stream of the test's own: libtorch's global generator is shared
        // with (and reseeded by) the tests running alongside.
        let normal = |rng: &mut LearnerRng| {
            let mut values = vec![0f32; n as usize];
            rng.fill_normal(&mut values);
            Tensor::from_slice(&values)
        };
        let run = |fused: bool, steps: usize| {
            let mut rng = LearnerRng::from_seed(11);
            let vs = nn::VarStore::new(Device::Cpu);
            let p = vs.root().var_copy("p", &normal(&mut rng));
            let mut adam = Adam::new(&vs, 0.01);
            for _ in 0..steps {
                let g = normal(&mut rng);
                let step = adam.begin_step();
                let slice = adam.slice(0, None);
                if fused {
                    slice.update(&step, &g);
                } else {
                    slice.update_by_blocks(&step, &g);
                }
            }
            Vec::<f32>::try_from(&p).expect("floats")
        };
        let (fused, blocks, start) = (run(true, 3), run(false, 3), run(true, 0));
        let worst = fused
            .iter()
            .zip(&blocks)
            .map(|(a, b)| (a - b).abs() / a.abs().max(1e-3))
            .fold(0.0f32, f32::max);
        // libtorch's vector kernels may fuse a multiply-add; nothing else differs.
        assert!(worst < 1e-5, "largest relative difference {worst}");
        assert!(
            fused.iter().zip(&start).all(|(a, b)| a != b),
            "every value moved"
        );
    }
}
