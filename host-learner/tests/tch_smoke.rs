//! libtorch is installed and linked correctly: a real Adam step on a small network lowers
//! its loss. A broken libtorch install fails here, not halfway through a training run.

use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

#[test]
fn adam_steps_lower_the_loss_of_a_small_mlp() {
    tch::manual_seed(7);
    let vs = nn::VarStore::new(Device::Cpu);
    let root = vs.root();
    let net = nn::seq()
        .add(nn::linear(&root / "l1", 8, 32, Default::default()))
        .add(nn::layer_norm(&root / "ln1", vec![32], Default::default()))
        .add_fn(|x| x.relu())
        .add(nn::linear(&root / "l2", 32, 1, Default::default()));
    let mut adam = nn::Adam::default()
        .build(&vs, 1e-2)
        .expect("Adam optimizer");

    // A fixed regression target: y = sum of the inputs.
    let x = Tensor::randn([64, 8], (Kind::Float, Device::Cpu));
    let y = x.sum_dim_intlist([1i64].as_slice(), true, Kind::Float);
    let loss_of = |net: &dyn Module| (net.forward(&x) - &y).square().mean(Kind::Float);

    let before = loss_of(&net).double_value(&[]);
    for _ in 0..50 {
        let loss = loss_of(&net);
        adam.backward_step(&loss);
    }
    let after = loss_of(&net).double_value(&[]);

    assert!(
        before.is_finite() && after.is_finite(),
        "loss {before} -> {after}"
    );
    assert!(
        after < 0.5 * before,
        "50 Adam steps should at least halve the loss: {before} -> {after}"
    );
}
