//! The one decision pipeline: base policy, then actor, then operator.
//!
//! Every loop runs it for every chunk request: the in-process simulator, the real-time
//! host session and the idealised reference loop. The base policy infers `ā` and `z` (what
//! it perceives of the scene reaches the rest only through `z`), the actor's clamped
//! residual is added to `ā`'s execution region, and the operator may then take over. The
//! result is the chunk to send and its [`DecisionEntry`] for the log.

use crate::actor::{Actor, DecisionInput};
use crate::episode_log::DecisionEntry;
use crate::operator::Operator;
use crate::policy::{BasePolicy, Inference, PolicyError};
use protocol::S1ChunkRequest;

/// What a decision produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Decided {
    /// The log entry; `entry.chunk` is what to send. Its `late` flag is the loop's to set.
    pub entry: DecisionEntry,
}

/// Runs the pipeline for `request`. A policy error means there is no chunk for it (the
/// controller goes on with what it has); an actor error leaves the chunk uncorrected and
/// is kept in the entry.
pub fn decide(
    policy: &mut dyn BasePolicy,
    actor: &mut dyn Actor,
    operator: &mut dyn Operator,
    request: &S1ChunkRequest,
) -> Result<Decided, PolicyError> {
    decide_with(policy.infer(request), actor, operator, request)
}

/// The pipeline after the base policy: `inference` (the policy's answer to `request`,
/// obtained by [`BasePolicy::infer`] or by submitting and polling) corrected by the actor,
/// then offered to the operator. [`decide`] is this after `policy.infer`.
pub fn decide_with(
    inference: Result<Inference, PolicyError>,
    actor: &mut dyn Actor,
    operator: &mut dyn Operator,
    request: &S1ChunkRequest,
) -> Result<Decided, PolicyError> {
    let request = *request;
    let inference = inference?;
    let mut chunk = inference.reference;
    let input = DecisionInput {
        request: &request,
        token: &inference.token,
        reference: &inference.reference,
    };
    let (residual, actor_error) = match actor.residual(&input) {
        Ok(r) => {
            let r = r.clamped();
            r.apply_to(&mut chunk);
            (Some(r), None)
        }
        Err(e) => (None, Some(e)),
    };
    let intervention = operator.intervene(&input, &mut chunk);
    chunk.intervention = intervention;
    Ok(Decided {
        entry: DecisionEntry {
            request,
            token: inference.token,
            reference: inference.reference,
            residual,
            actor_error,
            chunk,
            intervention,
            latency: inference.latency,
            late: false,
        },
    })
}
