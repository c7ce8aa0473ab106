//! The actor and the REDQ critic ensemble: LayerNorm MLPs whose members are batched on a
//! leading ensemble dimension, so `N` critics cost one `baddbmm` per layer rather than a
//! loop over `N` modules.

use super::config::{LearnerConfig, Shapes};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Init};
use tch::{Kind, Tensor};

/// Seed offsets of the actor's and the critics' initial weights (mixed with the run seed).
const ACTOR_INIT: u64 = 0xAC70_0000_0000_0001;
const CRITIC_INIT: u64 = 0xC417_0000_0000_0002;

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

    fn select(&self, members: &Tensor) -> Self {
        Self {
            weight: self.weight.index_select(0, members),
            bias: self.bias.index_select(0, members),
        }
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

    fn select(&self, members: &Tensor) -> Self {
        Self {
            gain: self.gain.index_select(0, members),
            shift: self.shift.index_select(0, members),
            width: self.width,
        }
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

    /// `[B, in] -> [M, B, out]`: only the members listed in `members` (int64 indices).
    pub fn forward_members(&self, members: &Tensor, x: &Tensor) -> Tensor {
        let hidden: Vec<_> = self
            .hidden
            .iter()
            .map(|(l, n)| (l.select(members), n.select(members)))
            .collect();
        let out = self.out.select(members);
        let count = members.size()[0];
        let x = x.unsqueeze(0).expand([count, -1, -1], false);
        Self::run(&hidden, &out, x)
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
        let batch = reference.size()[0];
        let input = Tensor::cat(&[z, s, &reference.reshape([batch, -1])], 1);
        let residual = self.mlp.forward(&input).squeeze_dim(0).tanh() * self.bound;
        reference + residual.reshape([batch, self.span, self.trainable])
    }
}

/// The REDQ ensemble of `N` critics `Q_i(z, s, ã[0,n), a[n,2n))`.
#[derive(Debug)]
pub struct CriticEnsemble {
    mlp: EnsembleMlp,
}

impl CriticEnsemble {
    /// `config.critics` critics for `shapes` under `path`.
    pub fn new(path: &nn::Path, shapes: &Shapes, config: &LearnerConfig) -> Self {
        Self {
            mlp: EnsembleMlp::new(
                path,
                config.critics,
                shapes.critic_input(),
                config.hidden_width,
                config.hidden_layers,
                1,
                1.0,
                config.seed ^ CRITIC_INIT,
            ),
        }
    }

    /// Critics in the ensemble.
    pub fn members(&self) -> i64 {
        self.mlp.members()
    }

    /// Every critic: `[B, Z]`, `[B, S]`, `[B, n, A]`, `[B, n, A]` -> `[N, B, 1]`.
    pub fn forward(&self, z: &Tensor, s: &Tensor, committed: &Tensor, executed: &Tensor) -> Tensor {
        self.mlp.forward(&Self::input(z, s, committed, executed))
    }

    /// Only the critics in `members` (int64 indices) -> `[M, B, 1]`.
    pub fn forward_members(
        &self,
        members: &Tensor,
        z: &Tensor,
        s: &Tensor,
        committed: &Tensor,
        executed: &Tensor,
    ) -> Tensor {
        self.mlp
            .forward_members(members, &Self::input(z, s, committed, executed))
    }

    fn input(z: &Tensor, s: &Tensor, committed: &Tensor, executed: &Tensor) -> Tensor {
        let batch = z.size()[0];
        Tensor::cat(
            &[
                z,
                s,
                &committed.reshape([batch, -1]),
                &executed.reshape([batch, -1]),
            ],
            1,
        )
    }
}

/// `target ← tau · online + (1 − tau) · target`, variable by variable (same names).
pub fn soft_update(target: &nn::VarStore, online: &nn::VarStore, tau: f64) {
    let online = online.variables();
    tch::no_grad(|| {
        for (name, mut t) in target.variables() {
            if let Some(o) = online.get(&name) {
                t *= 1.0 - tau;
                t += o * tau;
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
            budget: 2,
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
        let all = critics.forward(&z, &s, &c, &e);
        assert_eq!(all.size(), [4, 5, 1]);
        for i in 0..4 {
            let one = critics.forward_members(&Tensor::from_slice(&[i]), &z, &s, &c, &e);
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
