//! The actor and the REDQ critic ensemble: LayerNorm MLPs whose members are stacked on a
//! leading ensemble dimension (one var store tensor per layer for all `N` critics).
//!
//! Two ways to run them:
//! * [`EnsembleMlp::forward`]: every member at once, one `baddbmm` per layer, the
//!   LayerNorm normalising without an affine and each member's gain and shift applied by
//!   broadcasting;
//! * [`EnsembleMlp::member`] and [`MemberMlp::forward`]: one member through views of the
//!   stacked tensors (no copy), each LayerNorm taking that member's gain and shift inside
//!   libtorch's kernel. The learner's steps run member by member this way: a member's
//!   activations (`B × 512` floats per layer) stay in the core's cache between its forward
//!   and its backward, where the batched form streams `N` times as much through memory on
//!   every elementwise pass. On the CPU they go one step further and run each member's
//!   forward and backward by hand on the same views (`by_hand`).

use super::config::{CommittedInput, CriticActions, LearnerConfig, Shapes};
use super::seeds::{ACTOR_INIT, CRITIC_INIT};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Init};
use tch::{Device, Kind, Tensor};

/// LayerNorm's epsilon (PyTorch's default).
const LAYER_NORM_EPS: f64 = 1e-5;

/// `N` independent affine maps applied at once: weights `[N, in, out]`, biases `[N, 1, out]`.
#[derive(Debug)]
struct EnsembleLinear {
    weight: Tensor,
    bias: Tensor,
}

impl EnsembleLinear {
    /// PyTorch's `nn.Linear` initialisation per member, `U(-1/√in, 1/√in)`, times `scale`,
    /// drawn from `rng` rather than libtorch's process-wide generator: that one is shared
    /// by every thread, so a seed would not fix the weights of a learner built while
    /// anything else draws from it.
    fn new(
        path: &nn::Path,
        members: i64,
        input: i64,
        output: i64,
        scale: f64,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let bound = scale / (input as f64).sqrt();
        let mut uniform = |dims: [i64; 3]| {
            let count = dims.iter().product::<i64>().max(0) as usize;
            let values: Vec<f32> = (0..count)
                .map(|_| rng.gen_range(-bound..=bound) as f32)
                .collect();
            Tensor::from_slice(&values).reshape(dims)
        };
        Self {
            weight: path.var_copy("weight", &uniform([members, input, output])),
            bias: path.var_copy("bias", &uniform([members, 1, output])),
        }
    }

    /// `[N, B, in] -> [N, B, out]`.
    fn forward(&self, x: &Tensor) -> Tensor {
        self.bias.baddbmm(x, &self.weight, 1.0, 1.0)
    }

    /// Member `i`'s `[in, out]` weight and `[1, out]` bias: views sharing storage with the
    /// stacked tensors, detached from their autograd history.
    fn member(&self, i: i64, trainable: bool) -> MemberLinear {
        MemberLinear {
            weight: member_view(&self.weight, i, trainable),
            bias: member_view(&self.bias, i, trainable),
        }
    }
}

/// Row `i` of a stacked tensor as a view with no autograd history; with `trainable`, a
/// leaf that requires grad, so [`Tensor::run_backward`] can return its gradient.
fn member_view(stacked: &Tensor, i: i64, trainable: bool) -> Tensor {
    leaf(tch::no_grad(|| stacked.get(i)), trainable)
}

/// `view` detached from its history; with `trainable`, a leaf that requires grad.
fn leaf(view: Tensor, trainable: bool) -> Tensor {
    let view = view.detach();
    if trainable {
        view.set_requires_grad(true)
    } else {
        view
    }
}

/// LayerNorm over the feature dimension with a gain and shift per member.
#[derive(Debug)]
struct EnsembleLayerNorm {
    gain: Tensor,
    shift: Tensor,
    width: i64,
}

impl EnsembleLayerNorm {
    fn new(path: &nn::Path, members: i64, width: i64) -> Self {
        Self {
            gain: path.var("gain", &[members, 1, width], Init::Const(1.0)),
            shift: path.var("shift", &[members, 1, width], Init::Const(0.0)),
            width,
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        // libtorch's layer_norm takes one affine for all members, so normalise without one
        // and apply each member's own gain and shift by broadcasting.
        x.layer_norm(
            [self.width],
            None::<Tensor>,
            None::<Tensor>,
            LAYER_NORM_EPS,
            true,
        ) * &self.gain
            + &self.shift
    }

    /// Member `i`'s gain and shift as `[W]` views (the shape `layer_norm` takes).
    fn member(&self, i: i64, trainable: bool) -> (Tensor, Tensor) {
        let row = |t: &Tensor| leaf(tch::no_grad(|| t.get(i).reshape([-1])), trainable);
        (row(&self.gain), row(&self.shift))
    }
}

/// An ensemble of `N` MLPs with LayerNorm and ReLU after every hidden linear layer.
#[derive(Debug)]
pub struct EnsembleMlp {
    members: i64,
    hidden: Vec<(EnsembleLinear, EnsembleLayerNorm)>,
    out: EnsembleLinear,
}

impl EnsembleMlp {
    /// `members` MLPs `input -> hidden_width × hidden_layers -> output`. The output layer's
    /// initial range is scaled by `out_scale`; `seed` fixes every initial weight.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        path: &nn::Path,
        members: usize,
        input: usize,
        hidden_width: usize,
        hidden_layers: usize,
        output: usize,
        out_scale: f64,
        seed: u64,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let members = members as i64;
        let width = hidden_width as i64;
        let mut fan_in = input as i64;
        let mut hidden = Vec::with_capacity(hidden_layers);
        for layer in 0..hidden_layers {
            let p = path / format!("h{layer}");
            let linear =
                EnsembleLinear::new(&(&p / "linear"), members, fan_in, width, 1.0, &mut rng);
            let norm = EnsembleLayerNorm::new(&(&p / "norm"), members, width);
            hidden.push((linear, norm));
            fan_in = width;
        }
        let out = EnsembleLinear::new(
            &(path / "out"),
            members,
            fan_in,
            output as i64,
            out_scale,
            &mut rng,
        );
        Self {
            members,
            hidden,
            out,
        }
    }

    /// Members in the ensemble.
    pub fn members(&self) -> i64 {
        self.members
    }

    /// `[B, in] -> [N, B, out]`: every member on the same input.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let x = x.unsqueeze(0).expand([self.members, -1, -1], false);
        Self::run(&self.hidden, &self.out, x)
    }

    /// `[B, in] -> [M, B, out]`: only the members listed in `members` (an int64 vector),
    /// each through views of its rows of the stacked tensors: nothing is gathered or
    /// copied. Panics if `members` is not an int64 vector of indices in `0..N`.
    pub fn forward_members(&self, members: &Tensor, x: &Tensor) -> Tensor {
        let indices = Vec::<i64>::try_from(members.to_device(Device::Cpu).reshape([-1]))
            .unwrap_or_else(|e| panic!("ensemble members must be an int64 vector: {e}"));
        self.forward_indices(&indices, x)
    }

    /// [`EnsembleMlp::forward_members`] with the indices on the host.
    pub fn forward_indices(&self, members: &[i64], x: &Tensor) -> Tensor {
        let outputs: Vec<Tensor> = members
            .iter()
            .map(|&i| self.member(i, false).forward(x))
            .collect();
        Tensor::stack(&outputs, 0)
    }

    /// Member `i` alone, as views of the stacked tensors (no copy, no autograd history).
    /// With `trainable`, every view is a leaf that requires grad, so a backward from the
    /// member's output yields a gradient for each of [`MemberMlp::parameters`], in
    /// [`EnsembleMlp::stacked`]'s order. Panics if `i` is not in `0..N`, as indexing does.
    pub fn member(&self, i: i64, trainable: bool) -> MemberMlp {
        assert!(
            (0..self.members).contains(&i),
            "ensemble member {i} of {}",
            self.members
        );
        MemberMlp {
            hidden: self
                .hidden
                .iter()
                .map(|(linear, norm)| {
                    let (gain, shift) = norm.member(i, trainable);
                    MemberLayer {
                        linear: linear.member(i, trainable),
                        gain,
                        shift,
                        width: norm.width,
                    }
                })
                .collect(),
            out: self.out.member(i, trainable),
        }
    }

    /// The stacked tensors, layer by layer: weight, bias, gain, shift of each hidden layer,
    /// then the output layer's weight and bias.
    pub fn stacked(&self) -> Vec<&Tensor> {
        let mut out = Vec::with_capacity(4 * self.hidden.len() + 2);
        for (linear, norm) in &self.hidden {
            out.extend([&linear.weight, &linear.bias, &norm.gain, &norm.shift]);
        }
        out.extend([&self.out.weight, &self.out.bias]);
        out
    }

    fn run(
        hidden: &[(EnsembleLinear, EnsembleLayerNorm)],
        out: &EnsembleLinear,
        x: Tensor,
    ) -> Tensor {
        let h = hidden.iter().fold(x, |h, (linear, norm)| {
            norm.forward(&linear.forward(&h)).relu()
        });
        out.forward(&h)
    }
}

/// One member's affine map: `[in, out]` weight, `[1, out]` bias.
#[derive(Debug)]
struct MemberLinear {
    weight: Tensor,
    bias: Tensor,
}

impl MemberLinear {
    /// `x · W + b`, as a product and an in-place add: `addmm` with a broadcast bias
    /// first copies the bias into every row of the output and then accumulates the
    /// product onto it, which costs more than the add.
    fn forward(&self, x: &Tensor) -> Tensor {
        let mut y = x.mm(&self.weight);
        let _ = y.g_add_(&self.bias);
        y
    }
}

/// One member's hidden layer; the LayerNorm's gain and shift are `[W]`, the shape
/// libtorch's `layer_norm` takes them in.
#[derive(Debug)]
struct MemberLayer {
    linear: MemberLinear,
    gain: Tensor,
    shift: Tensor,
    width: i64,
}

impl MemberLayer {
    /// `relu(LayerNorm(pre))` with the affine inside the kernel.
    fn activate(&self, pre: &Tensor) -> Tensor {
        pre.layer_norm(
            [self.width],
            Some(&self.gain),
            Some(&self.shift),
            LAYER_NORM_EPS,
            false,
        )
        .relu_()
    }
}

/// One member of an [`EnsembleMlp`] as views of its rows of the stacked tensors
/// ([`EnsembleMlp::member`]).
#[derive(Debug)]
pub struct MemberMlp {
    hidden: Vec<MemberLayer>,
    out: MemberLinear,
}

impl MemberMlp {
    /// `[B, in] -> [B, out]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.hidden.iter().fold(x.shallow_clone(), |h, layer| {
            layer.activate(&layer.linear.forward(&h))
        });
        self.out.forward(&h)
    }

    /// The same map on the input `[fixed, varying]` (columns), with the first layer split
    /// at that boundary: `fixed · W[..k] + varying · W[k..]`. A gradient into the input
    /// then costs `varying`'s columns of the first layer only.
    pub fn forward_split(&self, fixed: &Tensor, varying: &Tensor) -> Tensor {
        let Some((first, rest)) = self.hidden.split_first() else {
            return self.forward(&Tensor::cat(&[fixed, varying], 1));
        };
        let k = fixed.size()[1];
        let w = &first.linear.weight;
        let wk = w.size()[0];
        // The bias added last, in place, as `MemberLinear::forward` does.
        let mut pre = fixed.mm(&w.narrow(0, 0, k));
        let _ = pre.addmm_(varying, &w.narrow(0, k, wk - k));
        let _ = pre.g_add_(&first.linear.bias);
        let h = rest.iter().fold(first.activate(&pre), |h, layer| {
            layer.activate(&layer.linear.forward(&h))
        });
        self.out.forward(&h)
    }

    /// The member's views, in [`EnsembleMlp::stacked`]'s order (LayerNorm gains and shifts
    /// as `[W]` rather than the stacked `[1, W]` rows).
    pub fn parameters(&self) -> Vec<&Tensor> {
        let mut out = Vec::with_capacity(4 * self.hidden.len() + 2);
        for layer in &self.hidden {
            out.extend([
                &layer.linear.weight,
                &layer.linear.bias,
                &layer.gain,
                &layer.shift,
            ]);
        }
        out.extend([&self.out.weight, &self.out.bias]);
        out
    }
}

/// The residual actor `a = ā + bound · tanh(f(z, s, ā))` on the trainable dims of `[0, 2n)`.
#[derive(Debug)]
pub struct Actor {
    mlp: EnsembleMlp,
    span: i64,
    trainable: i64,
    bound: f64,
}

impl Actor {
    /// An actor for `shapes` under `path`. The output layer starts near zero so that a new
    /// actor reproduces the reference chunk and entering the loop does not perturb it.
    pub fn new(path: &nn::Path, shapes: &Shapes, config: &LearnerConfig) -> Self {
        Self {
            mlp: EnsembleMlp::new(
                path,
                1,
                shapes.actor_input(),
                config.hidden_width,
                config.hidden_layers,
                shapes.actor_output(),
                1e-3,
                config.seed ^ ACTOR_INIT,
            ),
            span: shapes.span() as i64,
            trainable: shapes.trainable() as i64,
            bound: config.correction_bound,
        }
    }

    /// The correction bound.
    pub fn bound(&self) -> f64 {
        self.bound
    }

    /// `z [B, Z]`, `s [B, S]`, `reference [B, 2n, A]` -> the chunk `a [B, 2n, A]`.
    pub fn forward(&self, z: &Tensor, s: &Tensor, reference: &Tensor) -> Tensor {
        let residual = self
            .mlp
            .forward(&Self::input(z, s, reference))
            .squeeze_dim(0)
            .tanh();
        self.chunk(reference, &residual)
    }

    /// The actor's network (one member).
    pub fn mlp(&self) -> &EnsembleMlp {
        &self.mlp
    }

    /// [`Actor::forward`] through `net`, the actor's member views from
    /// [`EnsembleMlp::member`] (trainable leaves for a gradient step, plain views to only
    /// evaluate), with each LayerNorm's affine inside the kernel.
    pub fn forward_member(
        &self,
        net: &MemberMlp,
        z: &Tensor,
        s: &Tensor,
        reference: &Tensor,
    ) -> Tensor {
        let residual = net.forward(&Self::input(z, s, reference)).tanh_();
        self.chunk(reference, &residual)
    }

    /// The network's input `[z, s, ā]`, `[B, Z + S + 2n·A]`.
    pub fn input(z: &Tensor, s: &Tensor, reference: &Tensor) -> Tensor {
        let batch = reference.size()[0];
        Tensor::cat(&[z, s, &reference.reshape([batch, -1])], 1)
    }

    /// The chunk `ā + bound · t`, `[B, 2n, A]`, from the network's output through tanh
    /// `t = tanh(f(·))`, `[B, 2n·A]`.
    pub fn chunk(&self, reference: &Tensor, tanh_out: &Tensor) -> Tensor {
        let batch = reference.size()[0];
        reference + (tanh_out * self.bound).reshape([batch, self.span, self.trainable])
    }
}

/// What the critics take, by name (two of the tensors have the same shape).
#[derive(Debug, Clone, Copy)]
pub struct CriticArgs<'a> {
    /// The RL token, `[B, Z]`.
    pub z: &'a Tensor,
    /// The state, `[B, S]`.
    pub state: &'a Tensor,
    /// The committed frames `ã[0,n)`, `[B, n, A]`.
    pub committed: &'a Tensor,
    /// The frames valued, `a[n,2n)`, `[B, n, A]`.
    pub executed: &'a Tensor,
    /// The base policy's reference `ā[0,2n)` the frames are measured from with
    /// [`CriticActions::Offset`], `[B, 2n, A]`.
    pub reference: &'a Tensor,
}

/// The REDQ ensemble of `N` critics `Q_i(z, s, ã[0,n), a[n,2n))` (or, with
/// [`CommittedInput::Omitted`], `Q_i(z, s, a[n,2n))`).
#[derive(Debug)]
pub struct CriticEnsemble {
    mlp: EnsembleMlp,
    committed: CommittedInput,
    actions: CriticActions,
    bound: f64,
}

impl CriticEnsemble {
    /// `config.critics` critics for `shapes` under `path`.
    pub fn new(path: &nn::Path, shapes: &Shapes, config: &LearnerConfig) -> Self {
        Self {
            mlp: EnsembleMlp::new(
                path,
                config.critics,
                config.critic_input(shapes),
                config.hidden_width,
                config.hidden_layers,
                1,
                1.0,
                config.seed ^ CRITIC_INIT,
            ),
            committed: config.committed_input,
            actions: config.critic_actions,
            bound: config.correction_bound,
        }
    }

    /// Critics in the ensemble.
    pub fn members(&self) -> i64 {
        self.mlp.members()
    }

    /// The stacked networks.
    pub fn mlp(&self) -> &EnsembleMlp {
        &self.mlp
    }

    /// What the critics take for the committed frames.
    pub fn committed_input(&self) -> CommittedInput {
        self.committed
    }

    /// Every critic on `x` -> `[N, B, 1]`.
    pub fn forward(&self, x: CriticArgs<'_>) -> Tensor {
        self.mlp.forward(&self.input(x))
    }

    /// Only the critics in `members` (int64 indices) -> `[M, B, 1]`.
    pub fn forward_members(&self, members: &Tensor, x: CriticArgs<'_>) -> Tensor {
        self.mlp.forward_members(members, &self.input(x))
    }

    /// Frames `[B, k, A]` of the chunk starting at frame `first`, as the critics take
    /// them, flattened to `[B, k·A]`: as they are, or their offset from `reference`'s
    /// frames `first..first + k` in units of the bound.
    pub fn actions(&self, frames: &Tensor, reference: &Tensor, first: i64) -> Tensor {
        let batch = frames.size()[0];
        match self.actions {
            CriticActions::Absolute => frames.reshape([batch, -1]),
            CriticActions::Offset => {
                let k = frames.size()[1];
                ((frames - reference.narrow(1, first, k)) / self.bound).reshape([batch, -1])
            }
        }
    }

    /// The critics' input `[z, s, ã[0,n), a[n,2n)]`, `[B, Z + S + 2n·A]` (the frames as
    /// [`Self::actions`] gives them); without the committed frames
    /// ([`CommittedInput::Omitted`]) `[z, s, a[n,2n)]`, and `x.committed` is not read.
    pub fn input(&self, x: CriticArgs<'_>) -> Tensor {
        let n = x.executed.size()[1];
        let executed = self.actions(x.executed, x.reference, n);
        match self.committed {
            CommittedInput::Omitted => Tensor::cat(&[x.z, x.state, &executed], 1),
            CommittedInput::Recorded | CommittedInput::ActorUntruncated => Tensor::cat(
                &[
                    x.z,
                    x.state,
                    &self.actions(x.committed, x.reference, 0),
                    &executed,
                ],
                1,
            ),
        }
    }

    /// The columns of [`Self::input`] before the executed frames: `[z, s, ã]`, or
    /// `[z, s]` without the committed frames.
    pub fn leading_input(
        &self,
        z: &Tensor,
        s: &Tensor,
        committed: &Tensor,
        reference: &Tensor,
    ) -> Tensor {
        match self.committed {
            CommittedInput::Omitted => Tensor::cat(&[z, s], 1),
            CommittedInput::Recorded | CommittedInput::ActorUntruncated => {
                Tensor::cat(&[z, s, &self.actions(committed, reference, 0)], 1)
            }
        }
    }
}

/// `target ← tau · online + (1 − tau) · target`, variable by variable (same names).
pub fn soft_update(target: &nn::VarStore, online: &nn::VarStore, tau: f64) {
    let online = online.variables();
    tch::no_grad(|| {
        for (name, mut t) in target.variables() {
            if let Some(o) = online.get(&name) {
                // t + tau·(o − t), one pass over each variable.
                let _ = t.lerp_(o, tau);
            }
        }
    });
}

/// Every variable of `vs`, sorted by name (a stable order for optimisers and checkpoints).
pub fn sorted_variables(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut vars: Vec<_> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// Sum of |x| over every variable of `vs` (a cheap fingerprint for tests).
pub fn weight_fingerprint(vs: &nn::VarStore) -> f64 {
    sorted_variables(vs)
        .iter()
        .map(|(_, t)| t.abs().sum(Kind::Double).double_value(&[]))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn small() -> (Shapes, LearnerConfig) {
        let shapes = Shapes {
            z_dim: 3,
            state_dim: 2,
            action_dim: 4,
            region_frames: 2,
            trainable_dims: vec![0, 2],
        };
        let config = LearnerConfig {
            critics: 4,
            hidden_width: 8,
            hidden_layers: 2,
            ..LearnerConfig::default()
        };
        (shapes, config)
    }

    #[test]
    fn batched_ensemble_equals_each_member_alone() {
        tch::manual_seed(0);
        let (shapes, config) = small();
        let vs = nn::VarStore::new(Device::Cpu);
        let critics = CriticEnsemble::new(&vs.root(), &shapes, &config);
        let z = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
        let s = Tensor::randn([5, 2], (Kind::Float, Device::Cpu));
        let c = Tensor::randn([5, 2, 2], (Kind::Float, Device::Cpu));
        let e = Tensor::randn([5, 2, 2], (Kind::Float, Device::Cpu));
        let r = Tensor::randn([5, 4, 2], (Kind::Float, Device::Cpu));
        let x = CriticArgs {
            z: &z,
            state: &s,
            committed: &c,
            executed: &e,
            reference: &r,
        };
        let all = critics.forward(x);
        assert_eq!(all.size(), [4, 5, 1]);
        for i in 0..4 {
            let one = critics.forward_members(&Tensor::from_slice(&[i]), x);
            let diff = (one.squeeze_dim(0) - all.get(i))
                .abs()
                .max()
                .double_value(&[]);
            assert!(diff < 1e-6, "member {i}: {diff}");
        }
        // Members differ: independent initialisation.
        let spread = (all.get(0) - all.get(1)).abs().max().double_value(&[]);
        assert!(spread > 1e-4);
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn one_member_through_views_equals_the_batched_ensemble_and_its_gradients() {
        tch::manual_seed(3);
        let (shapes, config) = small();
        let vs = nn::VarStore::new(Device::Cpu);
        let critics = CriticEnsemble::new(&vs.root(), &shapes, &config);
        // Gains and shifts away from 1 and 0, so each member's affine matters.
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                if name.contains("norm") {
                    t.copy_(&(Tensor::randn_like(&t) * 0.5 + 0.5));
                }
            }
        });
        let mlp = critics.mlp();
        let width = config.critic_input(&shapes) as i64;
        let x = Tensor::randn([5, width], (Kind::Float, Device::Cpu));
        let all = mlp.forward(&x);
        // The batched ensemble's gradients of a weighted sum of its outputs, by autograd.
        let w = Tensor::randn([4, 5, 1], (Kind::Float, Device::Cpu));
        let stacked = mlp.stacked();
        let batched_grads =
            Tensor::run_backward(&[(&all * &w).sum(Kind::Float)], &stacked, false, false);
        for i in 0..4 {
            let member = mlp.member(i, true);
            let one = member.forward(&x);
            assert!(max_diff(&one, &all.get(i)) < 1e-5, "member {i}");
            let split = member.forward_split(&x.narrow(1, 0, 3), &x.narrow(1, 3, width - 3));
            assert!(
                max_diff(&split, &all.get(i)) < 1e-5,
                "member {i}, split input"
            );
            let grads = Tensor::run_backward(
                &[(&one * w.get(i)).sum(Kind::Float)],
                &member.parameters(),
                false,
                false,
            );
            assert_eq!(grads.len(), stacked.len());
            for (k, (g, batched)) in grads.iter().zip(&batched_grads).enumerate() {
                let want = batched.get(i).reshape(g.size());
                let scale = want.abs().max().double_value(&[]).max(1e-3);
                assert!(max_diff(g, &want) < 1e-5 * scale, "member {i}, tensor {k}");
            }
        }
        // The views share storage: a member's weights are the stacked rows themselves.
        let member = mlp.member(2, false);
        tch::no_grad(|| {
            let _ = stacked[0].get(2).fill_(0.25);
        });
        assert_eq!(member.parameters()[0].double_value(&[0, 0]), 0.25);
    }

    #[test]
    fn the_actor_through_views_equals_the_batched_actor() {
        tch::manual_seed(4);
        let (shapes, config) = small();
        let vs = nn::VarStore::new(Device::Cpu);
        let actor = Actor::new(&vs.root(), &shapes, &config);
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                if name.contains("norm") {
                    t.copy_(&(Tensor::randn_like(&t) * 0.5 + 0.5));
                } else if name.contains("out") {
                    // A residual well inside tanh's curve rather than near zero.
                    t *= 300.0;
                }
            }
        });
        let z = Tensor::randn([6, 3], (Kind::Float, Device::Cpu));
        let s = Tensor::randn([6, 2], (Kind::Float, Device::Cpu));
        let r = Tensor::randn([6, 4, 2], (Kind::Float, Device::Cpu));
        let net = actor.mlp().member(0, false);
        let batched = actor.forward(&z, &s, &r);
        assert!(
            max_diff(&batched, &r) > 0.01,
            "the residual must be sizeable"
        );
        assert!(max_diff(&actor.forward_member(&net, &z, &s, &r), &batched) < 1e-6);
    }

    #[test]
    fn actor_residual_is_bounded_and_starts_near_the_reference() {
        tch::manual_seed(0);
        let (shapes, config) = small();
        let vs = nn::VarStore::new(Device::Cpu);
        let actor = Actor::new(&vs.root(), &shapes, &config);
        let z = Tensor::randn([6, 3], (Kind::Float, Device::Cpu)) * 100.0;
        let s = Tensor::randn([6, 2], (Kind::Float, Device::Cpu)) * 100.0;
        let r = Tensor::randn([6, 4, 2], (Kind::Float, Device::Cpu));
        let a = actor.forward(&z, &s, &r);
        assert_eq!(a.size(), [6, 4, 2]);
        let dev = (&a - &r).abs().max().double_value(&[]);
        assert!(dev <= 0.05 + 1e-7, "{dev}");
        assert!(dev < 0.01, "a fresh actor should stay near ā: {dev}");
    }

    #[test]
    fn soft_update_moves_targets_by_tau() {
        tch::manual_seed(0);
        let (shapes, config) = small();
        let online = nn::VarStore::new(Device::Cpu);
        let mut target = nn::VarStore::new(Device::Cpu);
        let _a = CriticEnsemble::new(&online.root(), &shapes, &config);
        let _b = CriticEnsemble::new(&target.root(), &shapes, &config);
        let before = sorted_variables(&target);
        let before: Vec<_> = before.iter().map(|(_, t)| t.copy()).collect();
        soft_update(&target, &online, 0.25);
        for ((name, t), old) in sorted_variables(&target).iter().zip(&before) {
            let o = &online.variables()[name];
            let want = o * 0.25 + old * 0.75;
            assert!((t - want).abs().max().double_value(&[]) < 1e-6, "{name}");
        }
        target.copy(&online).expect("same variables");
        assert!((weight_fingerprint(&target) - weight_fingerprint(&online)).abs() < 1e-9);
    }
}
