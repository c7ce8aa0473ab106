//! One ensemble member's forward and backward written out by hand over CPU memory, for
//! the learner's steps on the CPU.
//!
//! Autograd runs each `B × W` layer as a chain of separate operations (the product, the
//! bias, LayerNorm's statistics and affine, ReLU; then each one's backward), every one
//! into a fresh tensor: the dispatch, the page faults of the fresh multi-megabyte
//! buffers and the passes over memory cost a good part of what the matrix products do.
//! Here the products stay libtorch's (`mm` into buffers that live from step to step,
//! [`Workspace`]) and everything between them is plain Rust, row by row while a row is
//! in cache: bias, LayerNorm and ReLU forward in three passes over a row, their backward
//! (with the bias, gain and shift gradients) in two.
//!
//! The math is the autograd path's, to rounding: the learner's tests check both against
//! autograd through the batched ensemble. Nothing here runs on a GPU; there the learner
//! keeps autograd.

use super::simd::vectorised;
use crate::learner::nets::MemberMlp;
use std::sync::Mutex;
use tch::{Device, Kind, Tensor};

/// LayerNorm's epsilon, as [`super::nets`] uses (PyTorch's default).
const LAYER_NORM_EPS: f32 = 1e-5;

/// The first layer's input: one tensor, or `[fixed, varying]` columns whose first-layer
/// product is split at the boundary (so a gradient into the input costs `varying`'s
/// columns only).
#[derive(Debug, Clone, Copy)]
pub enum Input<'a> {
    /// The whole input `[B, in]`.
    Whole(&'a Tensor),
    /// `[B, k]` and `[B, in − k]`.
    Split {
        /// The leading columns.
        fixed: &'a Tensor,
        /// The trailing columns, which [`input_gradient`] differentiates.
        varying: &'a Tensor,
    },
}

/// One hidden layer's saved forward values.
#[derive(Debug)]
struct LayerBuffers {
    /// The normalised pre-activation `x̂`, `[B, W]`.
    normalised: Tensor,
    /// The layer's output `relu(x̂·gain + shift)`, `[B, W]`.
    output: Tensor,
    /// `1/√(var + ε)` per row.
    inv_std: Vec<f32>,
}

impl LayerBuffers {
    /// From the gradient of this layer's output, the gradient of its pre-activation into
    /// `pre_grad` (and with `sums`, the bias, gain and shift gradients added in).
    fn backward(
        &self,
        output_grad: &Tensor,
        gain: &Tensor,
        pre_grad: &mut Tensor,
        sums: Option<ParameterSums<'_>>,
    ) {
        norm_relu_backward(
            floats(output_grad),
            floats(&self.normalised),
            floats(&self.output),
            &self.inv_std,
            floats(gain),
            floats_mut(pre_grad),
            sums,
        );
    }
}

/// The buffers of one member's pass at one batch size, reused from step to step (one per
/// thread, from a [`WorkspacePool`]).
#[derive(Debug)]
pub struct Workspace {
    /// The parameter shapes and batch size the buffers were made for.
    key: (i64, Vec<Vec<i64>>),
    layers: Vec<LayerBuffers>,
    /// A hidden layer's product `x·W`, `[B, W]`, before the bias and LayerNorm. The row
    /// pass reads it and writes elsewhere: writing into a matrix product's output right
    /// after the product measured several times slower than writing another buffer.
    product: Tensor,
    /// The network's output, `[B, out]`.
    output: Tensor,
    /// The loss's gradient with respect to [`Workspace::output`], `[B, out]`.
    output_grad: Tensor,
    /// The gradient with respect to a hidden layer's output, `[B, W]`.
    hidden_grad: Tensor,
    /// The gradient with respect to a hidden layer's pre-activation, `[B, W]`.
    pre_grad: Tensor,
    /// The parameter gradients, in [`MemberMlp::parameters`] order.
    gradients: Vec<Tensor>,
}

impl Workspace {
    /// What a workspace is made for: the batch size and `net`'s parameter shapes.
    fn key(batch: i64, net: &MemberMlp) -> (i64, Vec<Vec<i64>>) {
        (batch, net.parameters().iter().map(|p| p.size()).collect())
    }

    /// Buffers for a [`Workspace::key`].
    fn new(key: (i64, Vec<Vec<i64>>)) -> Self {
        let (batch, shapes) = (key.0, &key.1);
        let zeros = |dims: &[i64]| Tensor::zeros(dims, (Kind::Float, Device::Cpu));
        // [in, W] first weight, …, [W, out] output weight, [1, out] output bias.
        let hidden = shapes.len().saturating_sub(2) / 4;
        let columns = |dims: Option<&Vec<i64>>| dims.and_then(|d| d.get(1)).copied().unwrap_or(0);
        let width = columns(shapes.first());
        let out = columns(shapes.len().checked_sub(2).and_then(|i| shapes.get(i)));
        let layers = (0..hidden)
            .map(|_| LayerBuffers {
                normalised: zeros(&[batch, width]),
                output: zeros(&[batch, width]),
                inv_std: vec![0.0; usize::try_from(batch).unwrap_or(0)],
            })
            .collect();
        Self {
            layers,
            product: zeros(&[batch, width]),
            output: zeros(&[batch, out]),
            output_grad: zeros(&[batch, out]),
            hidden_grad: zeros(&[batch, width]),
            pre_grad: zeros(&[batch, width]),
            gradients: shapes.iter().map(|s| zeros(s)).collect(),
            key,
        }
    }

    /// The network's output `[B, out]` from the last [`forward`] (the workspace's own
    /// buffer: copy it to keep it past the next pass).
    pub fn output(&self) -> &Tensor {
        &self.output
    }

    /// The network's output `[B, out]` from the last [`forward`], and its gradient
    /// `[B, out]`, which the caller writes before a backward (row-major floats).
    pub fn output_and_grad(&mut self) -> (&[f32], &mut [f32]) {
        (floats(&self.output), floats_mut(&mut self.output_grad))
    }

    /// Adds `other`'s parameter gradients to this workspace's (the same network's, over
    /// other rows of the batch).
    pub fn add_gradients(&mut self, other: &Workspace) {
        for (mine, theirs) in self.gradients.iter_mut().zip(&other.gradients) {
            let theirs = floats(theirs);
            for (a, b) in floats_mut(mine).iter_mut().zip(theirs) {
                *a += b;
            }
        }
    }

    /// The parameter gradients from the last [`weight_gradients`], in
    /// [`MemberMlp::parameters`] order.
    pub fn gradients(&self) -> &[Tensor] {
        &self.gradients
    }
}

/// Workspaces for the threads of a step: each job takes one and gives it back, so there
/// are as many as jobs ever ran at once.
#[derive(Debug, Default)]
pub struct WorkspacePool {
    free: Mutex<Vec<Workspace>>,
}

impl WorkspacePool {
    /// A workspace fitting `net` at batch `batch`: a free one if one fits, else a new one.
    pub fn take(&self, batch: i64, net: &MemberMlp) -> Workspace {
        let key = Workspace::key(batch, net);
        let mut free = self.free.lock().unwrap_or_else(|e| e.into_inner());
        match free.iter().position(|w| w.key == key) {
            Some(i) => free.swap_remove(i),
            None => Workspace::new(key),
        }
    }

    /// Returns a workspace for the next job.
    pub fn give_back(&self, workspace: Workspace) {
        self.free
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(workspace);
    }
}

/// `net`'s parameters as `(weight, bias, gain, shift)` per hidden layer and the output
/// layer's `(weight, bias)`.
fn layers(net: &MemberMlp) -> (Vec<[&Tensor; 4]>, [&Tensor; 2]) {
    let params = net.parameters();
    let (hidden, out) = params.split_at(params.len() - 2);
    (
        hidden
            .chunks_exact(4)
            .map(|l| [l[0], l[1], l[2], l[3]])
            .collect(),
        [out[0], out[1]],
    )
}

/// `net` on `input`: fills the workspace's saved values and [`Workspace::output`].
/// Panics if the workspace was made for another network or batch size (a product into
/// it would otherwise be resized rather than fail), or if a tensor is not contiguous
/// float32 on the CPU (the learner's never are).
pub fn forward(net: &MemberMlp, input: Input<'_>, ws: &mut Workspace) {
    let rows = match input {
        Input::Whole(x) | Input::Split { fixed: x, .. } => x.size()[0],
    };
    assert!(
        ws.key == Workspace::key(rows, net),
        "a workspace for another network or batch size than {rows} rows"
    );
    let (hidden, [out_weight, out_bias]) = layers(net);
    for (l, [weight, bias, gain, shift]) in hidden.iter().enumerate() {
        let (done, rest) = ws.layers.split_at_mut(l);
        let layer = &mut rest[0];
        let product = &mut ws.product;
        match (l, input) {
            (0, Input::Whole(x)) => {
                let _ = x.mm_out(product, weight);
            }
            (0, Input::Split { fixed, varying }) => {
                let k = fixed.size()[1];
                let rows = weight.size()[0];
                let _ = fixed.mm_out(product, &weight.narrow(0, 0, k));
                let _ = product.addmm_(varying, &weight.narrow(0, k, rows - k));
            }
            _ => {
                let _ = done[l - 1].output.mm_out(product, weight);
            }
        }
        norm_relu_forward(
            floats(product),
            floats_mut(&mut layer.normalised),
            floats_mut(&mut layer.output),
            &mut layer.inv_std,
            floats(bias),
            floats(gain),
            floats(shift),
        );
    }
    let last = ws.layers.last().map(|l| &l.output);
    match (last, input) {
        (Some(h), _) | (None, Input::Whole(h)) => {
            let _ = h.mm_out(&ws.output, out_weight);
        }
        (None, Input::Split { .. }) => unreachable!("the learner's networks have hidden layers"),
    }
    add_rows(floats_mut(&mut ws.output), floats(out_bias));
}

/// The gradient of every parameter of `net` from [`Workspace::output_and_grad`], after a
/// [`forward`] on `Input::Whole(x)`: into [`Workspace::gradients`].
pub fn weight_gradients(net: &MemberMlp, x: &Tensor, ws: &mut Workspace) {
    let (hidden, [out_weight, _]) = layers(net);
    let count = hidden.len();
    let grads = &mut ws.gradients;
    // Output layer: dW = hᵀ·g, db = Σ_rows g, dh = g·Wᵀ.
    let last_output = ws.layers.last().map_or(x, |l| &l.output);
    let _ = last_output.tr().mm_out(&grads[4 * count], &ws.output_grad);
    column_sums(
        floats(&ws.output_grad),
        floats_mut(&mut grads[4 * count + 1]),
    );
    let _ = ws.output_grad.mm_out(&ws.hidden_grad, &out_weight.tr());
    for l in (0..count).rev() {
        let [weight, _, gain, _] = hidden[l];
        let layer = &ws.layers[l];
        let [dw, db, dgain, dshift] = &mut grads[4 * l..4 * l + 4] else {
            unreachable!("four gradients per hidden layer")
        };
        // The rows add into these (the buffers hold the last step's).
        for sums in [&mut *db, &mut *dgain, &mut *dshift] {
            floats_mut(sums).fill(0.0);
        }
        let sums = ParameterSums {
            bias: floats_mut(db),
            gain: floats_mut(dgain),
            shift: floats_mut(dshift),
        };
        layer.backward(&ws.hidden_grad, gain, &mut ws.pre_grad, Some(sums));
        let below = if l == 0 { x } else { &ws.layers[l - 1].output };
        let _ = below.tr().mm_out(dw, &ws.pre_grad);
        if l > 0 {
            let _ = ws.pre_grad.mm_out(&ws.hidden_grad, &weight.tr());
        }
    }
}

/// The gradient with respect to the `varying` columns, from
/// [`Workspace::output_and_grad`], after a [`forward`] on an [`Input::Split`] whose
/// fixed part had `fixed_columns` columns. No parameter gradient is computed.
pub fn input_gradient(net: &MemberMlp, fixed_columns: i64, ws: &mut Workspace) -> Tensor {
    let (hidden, [out_weight, _]) = layers(net);
    let _ = ws.output_grad.mm_out(&ws.hidden_grad, &out_weight.tr());
    for l in (0..hidden.len()).rev() {
        let [weight, _, gain, _] = hidden[l];
        let layer = &ws.layers[l];
        layer.backward(&ws.hidden_grad, gain, &mut ws.pre_grad, None);
        if l > 0 {
            let _ = ws.pre_grad.mm_out(&ws.hidden_grad, &weight.tr());
        }
    }
    let first = hidden[0][0];
    let rows = first.size()[0];
    ws.pre_grad
        .mm(&first.narrow(0, fixed_columns, rows - fixed_columns).tr())
}

/// A tensor's values, read-only. Panics unless it is contiguous float32 on the CPU.
pub fn floats(t: &Tensor) -> &[f32] {
    check_plain(t);
    let n = t.numel();
    if n == 0 {
        return &[];
    }
    // SAFETY: a contiguous float32 CPU tensor of `n` values addresses `n` live floats
    // from its data pointer; the borrow of the handle keeps the storage alive. The
    // learner writes no tensor while a slice of it is read (each member's pass reads its
    // own rows and buffers; other threads touch other members).
    unsafe { std::slice::from_raw_parts(t.data_ptr().cast::<f32>(), n) }
}

/// A tensor's values, writable. Panics unless it is contiguous float32 on the CPU.
pub fn floats_mut(t: &mut Tensor) -> &mut [f32] {
    check_plain(t);
    let n = t.numel();
    if n == 0 {
        return &mut [];
    }
    // SAFETY: as in `floats`; the buffers written are a workspace's own allocations,
    // which no other handle reads while the slice lives.
    unsafe { std::slice::from_raw_parts_mut(t.data_ptr().cast::<f32>(), n) }
}

fn check_plain(t: &Tensor) {
    assert!(
        t.device() == Device::Cpu && t.kind() == Kind::Float && t.is_contiguous(),
        "a contiguous float32 CPU tensor, not {:?} {:?} of strides {:?}",
        t.device(),
        t.kind(),
        t.stride()
    );
}

/// The bias, gain and shift gradients a backward accumulates (each row adds to them).
struct ParameterSums<'a> {
    bias: &'a mut [f32],
    gain: &'a mut [f32],
    shift: &'a mut [f32],
}

/// Lanes of the partial sums: 64 floats, four AVX-512 registers (eight AVX2 ones), so
/// the compiler turns each reduction into vector adds on independent accumulators rather
/// than one chain of adds, each waiting for the last.
const LANES: usize = 64;

/// The sum of [`LANES`] partial sums, as a tree of vector adds (64 → 16 → 8 → … → 1):
/// one chain of 64 scalar adds would cost more than the row's arithmetic.
#[inline(always)]
fn reduce(acc: [f32; LANES]) -> f32 {
    let mut v = [0f32; 16];
    for k in 0..16 {
        v[k] = (acc[k] + acc[k + 16]) + (acc[k + 32] + acc[k + 48]);
    }
    for half in [8, 4, 2, 1] {
        for k in 0..half {
            v[k] += v[k + half];
        }
    }
    v[0]
}

vectorised! {
    /// Per row of the product `pre` (`[B, W]`): `v = pre + bias`,
    /// `x̂ = (v − mean v)/√(var v + ε)` into `normalised`, `out = relu(x̂·gain + shift)`,
    /// and the row's `1/√(var + ε)` into `inv_std`. Three passes over a row: the mean,
    /// the variance about it, the rest.
    norm_relu_forward(
        pre: &[f32],
        normalised: &mut [f32],
        out: &mut [f32],
        inv_std: &mut [f32],
        bias: &[f32],
        gain: &[f32],
        shift: &[f32]
    ) {
        let width = bias.len();
        let inv_width = 1.0 / width as f32;
        let (bias_blocks, bias_tail) = bias.as_chunks::<LANES>();
        for (((p, x), h), s) in pre
            .chunks_exact(width)
            .zip(normalised.chunks_exact_mut(width))
            .zip(out.chunks_exact_mut(width))
            .zip(inv_std.iter_mut())
        {
            let (blocks, tail) = p.as_chunks::<LANES>();
            let mut acc = [0f32; LANES];
            for (p, b) in blocks.iter().zip(bias_blocks) {
                for k in 0..LANES {
                    acc[k] += p[k] + b[k];
                }
            }
            let tail_sum: f32 = tail.iter().zip(bias_tail).map(|(p, b)| p + b).sum();
            let mean = (reduce(acc) + tail_sum) * inv_width;
            let mut acc = [0f32; LANES];
            for (p, b) in blocks.iter().zip(bias_blocks) {
                for k in 0..LANES {
                    let d = p[k] + b[k] - mean;
                    acc[k] += d * d;
                }
            }
            let tail_sum: f32 = tail
                .iter()
                .zip(bias_tail)
                .map(|(p, b)| (p + b - mean) * (p + b - mean))
                .sum();
            let rstd = 1.0 / ((reduce(acc) + tail_sum) * inv_width + LAYER_NORM_EPS).sqrt();
            *s = rstd;
            for ((((p, b), x), h), (g, sh)) in p
                .iter()
                .zip(bias)
                .zip(x.iter_mut())
                .zip(h.iter_mut())
                .zip(gain.iter().zip(shift))
            {
                *x = (p + b - mean) * rstd;
                let y = *x * g + sh;
                // NaN stays NaN, as libtorch's ReLU keeps it.
                *h = if y < 0.0 { 0.0 } else { y };
            }
        }
    }
}

vectorised! {
    /// Per row: from the gradient `grad_out` of a layer's output, the gradient `grad_pre`
    /// of its pre-activation through ReLU and LayerNorm, and with `sums`, each row's share
    /// of the bias, gain and shift gradients added in. Two passes over a row: `dx̂` with
    /// its two means (and the gain and shift sums), then `dv`.
    norm_relu_backward(
        grad_out: &[f32],
        normalised: &[f32],
        out: &[f32],
        inv_std: &[f32],
        gain: &[f32],
        grad_pre: &mut [f32],
        sums: Option<ParameterSums<'_>>
    ) {
        let width = gain.len();
        let inv_width = 1.0 / width as f32;
        let mut sums = sums;
        for ((((dh, x), h), &rstd), dv) in grad_out
            .chunks_exact(width)
            .zip(normalised.chunks_exact(width))
            .zip(out.chunks_exact(width))
            .zip(inv_std)
            .zip(grad_pre.chunks_exact_mut(width))
        {
            // dy through ReLU (zero where the output is) and dx̂ = dy·gain into `dv`;
            // with `sums`, Σ_rows dy·x̂ and Σ_rows dy.
            match sums.as_mut() {
                Some(sums) => {
                    for ((((dv, &dh), &h), (&x, &g)), (dg, ds)) in dv
                        .iter_mut()
                        .zip(dh)
                        .zip(h)
                        .zip(x.iter().zip(gain))
                        .zip(sums.gain.iter_mut().zip(sums.shift.iter_mut()))
                    {
                        let dy = if h > 0.0 { dh } else { 0.0 };
                        *dg += dy * x;
                        *ds += dy;
                        *dv = dy * g;
                    }
                }
                None => {
                    for (((dv, &dh), &h), &g) in dv.iter_mut().zip(dh).zip(h).zip(gain) {
                        *dv = if h > 0.0 { dh * g } else { 0.0 };
                    }
                }
            }
            // dv = (dx̂ − mean dx̂ − x̂·mean(dx̂·x̂)) / σ.
            let (total, dot) = sum_and_dot(dv, x);
            let (mean, projection) = (total * inv_width, dot * inv_width);
            match sums.as_mut() {
                Some(sums) => {
                    for ((dv, &x), db) in dv.iter_mut().zip(x).zip(sums.bias.iter_mut()) {
                        *dv = rstd * (*dv - mean - x * projection);
                        *db += *dv;
                    }
                }
                None => {
                    for (dv, &x) in dv.iter_mut().zip(x) {
                        *dv = rstd * (*dv - mean - x * projection);
                    }
                }
            }
        }
    }
}

/// `(Σ xs, Σ xs·ys)`, each in [`LANES`] partial sums.
#[inline(always)]
fn sum_and_dot(xs: &[f32], ys: &[f32]) -> (f32, f32) {
    let (x_blocks, x_tail) = xs.as_chunks::<LANES>();
    let (y_blocks, y_tail) = ys.as_chunks::<LANES>();
    let (mut acc_sum, mut acc_dot) = ([0f32; LANES], [0f32; LANES]);
    for (x, y) in x_blocks.iter().zip(y_blocks) {
        for k in 0..LANES {
            acc_sum[k] += x[k];
            acc_dot[k] += x[k] * y[k];
        }
    }
    let (mut s, mut d) = (reduce(acc_sum), reduce(acc_dot));
    for (x, y) in x_tail.iter().zip(y_tail) {
        s += x;
        d += x * y;
    }
    (s, d)
}

vectorised! {
    /// `rows[r] += bias` for every row of `rows` (`[B, W]` with `W = bias.len()`).
    add_rows(rows: &mut [f32], bias: &[f32]) {
        for row in rows.chunks_exact_mut(bias.len()) {
            for (x, b) in row.iter_mut().zip(bias) {
                *x += b;
            }
        }
    }
}

vectorised! {
    /// `sums = Σ_rows rows` (`[B, W]` with `W = sums.len()`).
    column_sums(rows: &[f32], sums: &mut [f32]) {
        sums.fill(0.0);
        for row in rows.chunks_exact(sums.len()) {
            for (s, x) in sums.iter_mut().zip(row) {
                *s += x;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::nets::EnsembleMlp;
    use tch::nn;

    /// Deterministic values of a given shape (`sin` of the index, scaled and shifted).
    fn values(dims: &[i64], scale: f64, shift: f64) -> Tensor {
        let n: i64 = dims.iter().product();
        Tensor::arange(n, (Kind::Float, Device::Cpu))
            .sin()
            .reshape(dims)
            * scale
            + shift
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a.reshape([-1]) - b.reshape([-1]))
            .abs()
            .max()
            .double_value(&[])
    }

    /// Two members of 9 inputs, two hidden layers of 70 units (one block of lanes and a
    /// tail of 6), 3 outputs; LayerNorm gains and shifts away from 1 and 0.
    fn ensemble() -> (nn::VarStore, EnsembleMlp) {
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = EnsembleMlp::new(&vs.root(), 2, 9, 70, 2, 3, 1.0, 5);
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                if name.contains("norm") {
                    t.copy_(&values(&t.size(), 0.5, 0.8));
                }
            }
        });
        (vs, mlp)
    }

    #[test]
    fn the_passes_equal_autograd_at_a_width_with_a_tail() {
        let (_vs, mlp) = ensemble();
        let x = values(&[5, 9], 1.5, 0.1);
        let weights = values(&[5, 3], 1.0, 0.2);
        let pool = WorkspacePool::default();
        let plain = mlp.member(1, false);
        let mut ws = pool.take(5, &plain);

        // Forward and every parameter gradient of Σ weights·f(x).
        let reference = mlp.member(1, true);
        let out = reference.forward(&x);
        let loss = (&out * &weights).sum(Kind::Float);
        let want = Tensor::run_backward(&[&loss], &reference.parameters(), false, false);
        forward(&plain, Input::Whole(&x), &mut ws);
        assert!(max_diff(ws.output(), &out) < 1e-5);
        ws.output_and_grad().1.copy_from_slice(floats(&weights));
        weight_gradients(&plain, &x, &mut ws);
        for (k, (got, want)) in ws.gradients().iter().zip(&want).enumerate() {
            let scale = want.abs().max().double_value(&[]).max(1e-6);
            assert!(max_diff(got, want) < 1e-4 * scale, "parameter {k}");
        }

        // The gradient into the trailing 5 columns, with the first layer split.
        let (fixed, varying) = (x.narrow(1, 0, 4), x.narrow(1, 4, 5).contiguous());
        let leaf = varying.detach().set_requires_grad(true);
        let out = plain.forward_split(&fixed, &leaf);
        let loss = (&out * &weights).sum(Kind::Float);
        let want = Tensor::run_backward(&[&loss], &[&leaf], false, false);
        let split = Input::Split {
            fixed: &fixed,
            varying: &varying,
        };
        forward(&plain, split, &mut ws);
        assert!(max_diff(ws.output(), &out) < 1e-5);
        ws.output_and_grad().1.copy_from_slice(floats(&weights));
        let got = input_gradient(&plain, 4, &mut ws);
        assert_eq!(got.size(), [5, 5]);
        let scale = want[0].abs().max().double_value(&[]);
        assert!(max_diff(&got, &want[0]) < 1e-4 * scale);
    }

    #[test]
    fn a_workspace_for_another_batch_size_is_refused() {
        let (_vs, mlp) = ensemble();
        let net = mlp.member(0, false);
        let mut ws = WorkspacePool::default().take(4, &net);
        let x = values(&[5, 9], 1.0, 0.0);
        let refused = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            forward(&net, Input::Whole(&x), &mut ws)
        }));
        assert!(refused.is_err());
        assert_eq!(ws.output().size(), [4, 3], "nothing resized");
    }

    #[test]
    fn a_workspace_is_reused_only_where_it_fits() {
        let (_vs, mlp) = ensemble();
        let pool = WorkspacePool::default();
        let net = mlp.member(0, false);
        let ws = pool.take(5, &net);
        let buffer = ws.output().data_ptr();
        pool.give_back(ws);
        let again = pool.take(5, &net);
        assert_eq!(again.output().data_ptr(), buffer, "the free one, reused");
        let other = pool.take(5, &net);
        assert_ne!(other.output().data_ptr(), buffer, "in use: a new one");
        pool.give_back(again);
        let wider = pool.take(6, &net);
        assert_eq!(
            wider.output().size(),
            [6, 3],
            "another batch size: a new one"
        );
        assert_ne!(wider.output().data_ptr(), buffer);
    }

    #[test]
    fn gradients_over_two_row_parts_add_up_to_the_whole_batch() {
        let (_vs, mlp) = ensemble();
        let net = mlp.member(0, false);
        let x = values(&[6, 9], 1.0, 0.0);
        let weights = values(&[6, 3], 1.0, 0.0);
        let pool = WorkspacePool::default();
        let run = |x: &Tensor, g: &Tensor| {
            let mut ws = pool.take(x.size()[0], &net);
            forward(&net, Input::Whole(x), &mut ws);
            ws.output_and_grad().1.copy_from_slice(floats(g));
            weight_gradients(&net, x, &mut ws);
            ws
        };
        let whole = run(&x, &weights);
        let mut top = run(&x.narrow(0, 0, 4), &weights.narrow(0, 0, 4));
        let bottom = run(&x.narrow(0, 4, 2), &weights.narrow(0, 4, 2));
        top.add_gradients(&bottom);
        for (a, b) in top.gradients().iter().zip(whole.gradients()) {
            assert!(max_diff(a, b) < 1e-5);
        }
    }

    #[test]
    fn the_reductions_add_every_value_including_the_tail() {
        // 150 values: two full blocks of 64 lanes and a tail of 22.
        let xs: Vec<f32> = (0..150).map(|i| i as f32).collect();
        let ones = vec![1.0; 150];
        let total = (0..150).sum::<i32>() as f32;
        assert_eq!(sum_and_dot(&xs, &ones), (total, total));
        let squares = (0..150).map(|i| i * i).sum::<i32>() as f32;
        assert_eq!(sum_and_dot(&xs, &xs).1, squares);
        assert_eq!(sum_and_dot(&[], &[]), (0.0, 0.0));
        let mut lanes = [1.0; LANES];
        lanes[LANES - 1] = 100.0;
        assert_eq!(reduce(lanes), (LANES - 1) as f32 + 100.0);
    }

    #[test]
    fn a_tensor_of_another_kind_is_refused() {
        let t = Tensor::zeros([4], (Kind::Double, Device::Cpu));
        let caught = std::panic::catch_unwind(|| floats(&t).len());
        assert!(caught.is_err());
        let t = Tensor::zeros([4, 4], (Kind::Float, Device::Cpu)).tr();
        assert!(std::panic::catch_unwind(|| floats(&t).len()).is_err());
    }
}
