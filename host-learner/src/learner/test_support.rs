//! Small shapes and networks shared by the unit tests.

use super::config::{LearnerConfig, Shapes};
use super::update::Learner;
use tch::{Device, Tensor};

/// z 3, s 2, 4 action dims of which 0 and 2 are trainable, n = 2.
pub(crate) fn tiny_shapes() -> Shapes {
    Shapes {
        z_dim: 3,
        state_dim: 2,
        action_dim: 4,
        region_frames: 2,
        trainable_dims: vec![0, 2],
    }
}

/// Narrow networks, small batches, the paper's schedule.
pub(crate) fn tiny_config() -> LearnerConfig {
    LearnerConfig {
        batch_size: 8,
        hidden_layers: 2,
        hidden_width: 16,
        critics: 5,
        critic_subset: 2,
        gamma: 0.9,
        ..LearnerConfig::default()
    }
}

pub(crate) fn tiny_learner() -> Learner {
    let config = tiny_config().validate().expect("a valid configuration");
    Learner::new(config, tiny_shapes(), Device::Cpu).expect("tiny learner")
}

/// Makes every target critic a constant: member `i` outputs `values[i]` whatever its input.
pub(crate) fn set_constant_target_critics(learner: &Learner, values: &[f32]) {
    let vars = learner.var_stores()[3].variables();
    let mut weight = vars["critic.out.weight"].shallow_clone();
    let mut bias = vars["critic.out.bias"].shallow_clone();
    tch::no_grad(|| {
        let _ = weight.zero_();
        bias.copy_(&Tensor::from_slice(values).reshape([-1, 1, 1]));
    });
}
