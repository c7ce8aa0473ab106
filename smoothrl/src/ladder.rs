//! The ladder of checks a learner must pass before a study is worth its compute, from the
//! smallest problem up: first the one-decision contextual task
//! (`hil_sim::contextual`), where the best correction is known and only the reward says
//! where it is (`tests/ladder.rs` trains on it).

use hil_sim::contextual::{self, EVALUATION_CONTEXTS};
use hil_sim::host_core::Action;
use host_learner::learner::{LearnerConfig, LearnerError};
use host_learner::net_actor::PolicyNet;
use protocol::s1::{REGION_FRAMES, STATE_DIMS};

/// The learner of check 1: the method's networks and update, narrower and with no
/// operator to imitate (`w_bc = 0`) and nothing but the value term to follow
/// (`w_smooth = 0`: the best correction is a step from the held prefix, which the
/// smoothness term would fight). It explores with smooth noise of 0.3 of the bound and
/// takes the critic's actions as offsets from the base.
pub fn contextual_config() -> LearnerConfig {
    LearnerConfig {
        hidden_layers: 2,
        hidden_width: 64,
        critics: 4,
        critic_subset: 2,
        batch_size: 64,
        seed_episodes: 20,
        critic_iterations_per_episode: 10,
        actor_delay: 2,
        w_bc: 0.0,
        w_smooth: 0.0,
        exploration_noise: 0.3,
        exploration_correlation_frames: 6.0,
        critic_actions: host_learner::learner::CriticActions::Offset,
        ..LearnerConfig::default()
    }
}

/// The actor's correction of the contextual task's dim 0 for context `c`: its mean over
/// the execution region `[n, 2n)`.
pub fn correction(net: &PolicyNet, c: f32) -> Result<f32, LearnerError> {
    let reference = [Action::ZERO; 2 * REGION_FRAMES];
    let residual = net.residual(&contextual::token(c), &[0.0; STATE_DIMS], &reference)?;
    let region = &residual.0[REGION_FRAMES..2 * REGION_FRAMES];
    Ok(region.iter().map(|frame| frame[0]).sum::<f32>() / REGION_FRAMES as f32)
}

/// The actor's mean chance of success over the evaluation contexts.
pub fn mean_success(net: &PolicyNet) -> Result<f64, LearnerError> {
    let mut sum = 0.0;
    for c in EVALUATION_CONTEXTS {
        sum += contextual::success_probability(c, correction(net, c)?);
    }
    Ok(sum / EVALUATION_CONTEXTS.len() as f64)
}
