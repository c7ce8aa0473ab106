//! What the operator tests share: an episode's info, a request with its policy chunk, and
//! one decision of the operator on it.

use host_core::{DecisionInput, EpisodeInfo, EpisodePhase, Operator, Reset};
use host_operator::HumanOperator;
use protocol::s1::{ACTION_DIMS, HORIZON, REGION_FRAMES};
use protocol::{Action, Chunk, Intervention, S1Chunk, S1ChunkRequest, State};

/// Episode `episode`'s info (an online episode on the nominal configuration 0).
pub fn info(episode: u32) -> EpisodeInfo {
    EpisodeInfo {
        episode,
        configuration: 0,
        seed: 0,
        phase: EpisodePhase::Online,
        reset: Reset::Nominal,
    }
}

/// Request `seq` of an episode: committed frames at distinct poses, the policy's chunk at
/// others.
pub fn request(episode: u32, seq: u32) -> (S1ChunkRequest, S1Chunk) {
    let mut committed = [Action::<ACTION_DIMS>::ZERO; REGION_FRAMES];
    for (i, a) in committed.iter_mut().enumerate() {
        for (d, x) in a.0.iter_mut().enumerate() {
            *x = 0.01 * d as f32 + 0.001 * i as f32;
        }
    }
    let request = S1ChunkRequest {
        episode,
        seq,
        frame: seq * REGION_FRAMES as u32,
        state: State([0.0; protocol::s1::STATE_DIMS]),
        committed,
    };
    let mut frames = [Action::<ACTION_DIMS>::ZERO; HORIZON];
    for (i, f) in frames.iter_mut().enumerate() {
        for x in f.0.iter_mut() {
            *x = 0.5 + 0.001 * i as f32;
        }
    }
    let chunk = Chunk {
        episode,
        seq,
        first_frame: request.frame,
        frames,
        intervention: Intervention::None,
    };
    (request, chunk)
}

/// What the operator does to the chunk of request `seq`, once the controller confirmed the
/// request's frame issued: the flag, the policy's chunk and the chunk sent.
pub fn decide(op: &mut HumanOperator, episode: u32, seq: u32) -> (Intervention, S1Chunk, S1Chunk) {
    let (request, reference) = request(episode, seq);
    assert_eq!(op.watch(request.frame, &[Action::ZERO]), None);
    let mut chunk = reference;
    let input = DecisionInput {
        request: &request,
        token: &[],
        reference: &reference,
    };
    let flag = op.intervene(&input, &mut chunk);
    (flag, reference, chunk)
}

/// Episode 1 made ready and begun, and the operator's decision on its first request,
/// which must be an absolute intervention leaving the committed frames alone: the pose it
/// starts from (the request's last committed frame) and the chunk sent.
pub fn first_absolute_chunk(op: &mut HumanOperator) -> (Action<ACTION_DIMS>, S1Chunk) {
    assert!(op.ready(&info(1)));
    op.begin(&info(1));
    let (flag, reference, chunk) = decide(op, 1, 0);
    assert_eq!(flag, Intervention::Absolute);
    let (request, _) = request(1, 0);
    assert_eq!(
        chunk.frames[..REGION_FRAMES],
        reference.frames[..REGION_FRAMES]
    );
    (request.committed[REGION_FRAMES - 1], chunk)
}
