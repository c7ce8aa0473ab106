//! The simulated base policy behind openpi's websocket protocol (`hil-policy-server`).
//!
//! What a request carries, and why it is fair to the learner: the learner sees the
//! controller's request (proprioception) and the policy's RL token only. The policy server,
//! like a real openpi server that gets camera images, also gets what its cameras show:
//!
//! * `observation/state`: `float32 [64]`, the controller's state (poses and velocities;
//!   the rest zero);
//! * `observation/scene`: `float32 [12]`, the task observation dims
//!   (`OBS_BASE..OBS_BASE + OBS_DIMS`) of the plant: the simulated cameras' picture. The
//!   policy perceives the scene from it with its perception noise, as in process. Without
//!   it (a probe's zero request) it perceives the state's zeros;
//! * `s1/episode`, `s1/seq`, `s1/frame`, `s1/seed` (ints) and `s1/committed`
//!   (`float32 [6, 31]`): which request of which episode this is, the episode's seed (the
//!   simulated policy's noise, latency and token noise streams are drawn from it, as
//!   [`SimBasePolicy`] is reseeded per episode in process), and the committed region the
//!   chunk joins.
//!
//! The chunks carry the same faults as in process ([`VlaFaults`], the task's calibrated
//! model unless [`ServedSimPolicy::with_faults`] gives another: `hil-policy-server
//! --simulator-settings FILE` reads a run's `[simulator.base_policy]` tables).
//!
//! The reply: `actions` `float32 [32, 31]` (frame 0 is the request's frame), `rl_token`
//! `float32 [256]`, `policy_timing` (`infer_ms`: the drawn latency) and the server's
//! `server_timing`. The drawn latency is realised as a real wait before the reply.

use crate::base_policy::{LatencyModel, SimBasePolicy, VlaFaults};
use crate::environment::SimEnvironment;
use crate::layout::{OBS_BASE, OBS_DIMS, State};
use crate::sim_loop::CameraPolicy;
use crate::tasks::TaskKind;
use host_core::{
    Actor, BasePolicy, EnvError, Environment, EpisodeInfo, EpisodeLog, Inference, Operator,
    PolicyError,
};
use openpi::OpenpiPolicy;
use openpi::msgpack::{NdArray, get};
use openpi::rmpv::Value;
use openpi::server::ServedPolicy;
use protocol::s1::{ACTION_DIMS, BUDGET, HORIZON, STATE_DIMS};
use protocol::{Action, S1ChunkRequest};
use std::time::{Duration, Instant};

/// Request key of the simulated cameras' picture.
pub const SCENE_KEY: &str = "observation/scene";

/// The scene part of `observed` (a task observation), as the `observation/scene` value.
pub fn scene_value(observed: &State) -> Value {
    let scene = &observed.0[OBS_BASE..OBS_BASE + OBS_DIMS];
    match NdArray::from_f32(vec![OBS_DIMS], scene) {
        Ok(a) => a.to_value(),
        // OBS_DIMS floats always make a [OBS_DIMS] array.
        Err(_) => Value::Nil,
    }
}

/// One connection's simulated policy.
pub struct ServedSimPolicy {
    kind: TaskKind,
    latency: LatencyModel,
    faults: VlaFaults,
    wait: bool,
    policy: SimBasePolicy,
    episode: Option<(u32, u64)>,
}

impl ServedSimPolicy {
    /// The policy of `kind` with latency model `latency` and the task's calibrated faults;
    /// `wait`: realise each drawn latency as a real wait before replying.
    pub fn new(kind: TaskKind, latency: LatencyModel, wait: bool) -> Self {
        Self {
            kind,
            latency,
            faults: VlaFaults::calibrated(kind),
            wait,
            policy: SimBasePolicy::new(kind, 0).with_latency(latency),
            episode: None,
        }
    }
}

impl ServedSimPolicy {
    /// Uses `faults` for the chunks' faults (the same model the in-process policy takes
    /// from the simulator's settings).
    pub fn with_faults(mut self, faults: VlaFaults) -> Self {
        self.faults = faults;
        self.policy = self.policy.with_faults(faults);
        self
    }
}

fn float_array(map: &[(Value, Value)], key: &str, shape: &[usize]) -> Result<Vec<f32>, String> {
    let value = get(map, key).ok_or_else(|| format!("request has no `{key}`"))?;
    let array = NdArray::from_value(value)
        .map_err(|e| format!("request `{key}`: {e}"))?
        .ok_or_else(|| format!("request `{key}` is not a numpy array"))?;
    if array.shape() != shape {
        return Err(format!(
            "request `{key}` has shape {:?}; expected {shape:?}",
            array.shape()
        ));
    }
    let values = array
        .to_f32()
        .ok_or_else(|| format!("request `{key}` is not a float array"))?;
    if values.iter().any(|x| !x.is_finite()) {
        return Err(format!("request `{key}` has a non-finite value"));
    }
    Ok(values)
}

fn int(map: &[(Value, Value)], key: &str) -> Result<u64, String> {
    get(map, key)
        .and_then(Value::as_u64)
        .ok_or_else(|| format!("request has no integer `{key}`"))
}

fn u32_field(map: &[(Value, Value)], key: &str) -> Result<u32, String> {
    u32::try_from(int(map, key)?).map_err(|_| format!("request `{key}` is out of range"))
}

/// The S1 request and the camera picture a request map carries.
pub fn parse_request(observation: &Value) -> Result<(S1ChunkRequest, u64, Option<State>), String> {
    let Value::Map(map) = observation else {
        return Err("the request is not a map".to_owned());
    };
    let state = float_array(map, "observation/state", &[STATE_DIMS])?;
    let committed = float_array(map, "s1/committed", &[BUDGET, ACTION_DIMS])?;
    let mut request = S1ChunkRequest {
        episode: u32_field(map, "s1/episode")?,
        seq: u32_field(map, "s1/seq")?,
        frame: u32_field(map, "s1/frame")?,
        state: protocol::State([0.0; STATE_DIMS]),
        committed: [Action::ZERO; BUDGET],
    };
    request.state.0.copy_from_slice(&state);
    for (a, row) in request
        .committed
        .iter_mut()
        .zip(committed.chunks_exact(ACTION_DIMS))
    {
        a.0.copy_from_slice(row);
    }
    let seed = int(map, "s1/seed")?;
    let camera = match get(map, SCENE_KEY) {
        Some(_) => {
            let scene = float_array(map, SCENE_KEY, &[OBS_DIMS])?;
            let mut observed = request.state;
            observed.0[OBS_BASE..OBS_BASE + OBS_DIMS].copy_from_slice(&scene);
            Some(observed)
        }
        None => None,
    };
    Ok((request, seed, camera))
}

impl ServedPolicy for ServedSimPolicy {
    fn infer(&mut self, observation: &Value) -> Result<Vec<(Value, Value)>, String> {
        let started = Instant::now();
        let (request, seed, camera) = parse_request(observation)?;
        if self.episode != Some((request.episode, seed)) {
            self.policy = SimBasePolicy::new(self.kind, seed)
                .with_latency(self.latency)
                .with_faults(self.faults);
            self.episode = Some((request.episode, seed));
        }
        if let Some(observed) = camera {
            self.policy.see(&observed);
        }
        let inference = self.policy.infer(&request);
        let actions: Vec<f32> = inference.chunk.frames.iter().flat_map(|f| f.0).collect();
        let actions =
            NdArray::from_f32(vec![HORIZON, ACTION_DIMS], &actions).map_err(|e| e.to_string())?;
        let token = NdArray::from_f32(vec![inference.token.0.len()], &inference.token.0)
            .map_err(|e| e.to_string())?;
        let drawn = Duration::from_micros(inference.latency.micros);
        if self.wait {
            std::thread::sleep(drawn.saturating_sub(started.elapsed()));
        }
        Ok(vec![
            (Value::from("actions"), actions.to_value()),
            (Value::from("rl_token"), token.to_value()),
            (
                Value::from("policy_timing"),
                Value::Map(vec![(
                    Value::from("infer_ms"),
                    Value::F64(drawn.as_secs_f64() * 1000.0),
                )]),
            ),
        ])
    }
}

/// An openpi client as the simulator's base policy: the simulated cameras' picture goes
/// with each request as `observation/scene` (to the server only).
pub struct ServerPolicy<'p>(pub &'p mut OpenpiPolicy);

impl BasePolicy for ServerPolicy<'_> {
    fn begin(&mut self, episode: &EpisodeInfo) {
        self.0.begin(episode);
    }

    fn infer(&mut self, request: &S1ChunkRequest) -> Result<Inference, PolicyError> {
        self.0.infer(request)
    }
}

impl CameraPolicy for ServerPolicy<'_> {
    fn see(&mut self, observed: &State) {
        self.0.see(SCENE_KEY, scene_value(observed));
    }
}

/// A simulated task whose base policy is behind a policy server (`hil-policy-server`, or
/// any server of the protocol that reads `observation/scene`): the same episodes as
/// [`SimEnvironment`], each request answered by the server within the client's deadline.
pub struct ServedEnvironment {
    env: SimEnvironment,
    policy: OpenpiPolicy,
}

impl ServedEnvironment {
    /// `env`'s episodes with `policy` as the base policy.
    pub fn new(env: SimEnvironment, policy: OpenpiPolicy) -> Self {
        Self { env, policy }
    }

    /// The client (its counters, last error and metadata).
    pub fn policy(&self) -> &OpenpiPolicy {
        &self.policy
    }
}

impl Environment for ServedEnvironment {
    fn task(&self) -> &str {
        self.env.task()
    }

    fn token_dims(&self) -> usize {
        self.env.token_dims()
    }

    fn training_episode(&self, run_seed: u64, index: u32) -> EpisodeInfo {
        self.env.training_episode(run_seed, index)
    }

    fn evaluation_set(&self, run_seed: u64) -> Vec<EpisodeInfo> {
        self.env.evaluation_set(run_seed)
    }

    fn held_out_set(&self, run_seed: u64) -> Vec<EpisodeInfo> {
        self.env.held_out_set(run_seed)
    }

    fn run_episode(
        &mut self,
        episode: &EpisodeInfo,
        actor: &mut dyn Actor,
        operator: &mut dyn Operator,
    ) -> Result<EpisodeLog, EnvError> {
        let mut policy = ServerPolicy(&mut self.policy);
        self.env
            .run_with_policy(episode, actor, operator, Some(&mut policy))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use openpi::ClientConfig;
    use openpi::client::build_request;

    #[test]
    fn the_client_request_parses_and_matches_the_in_process_policy() {
        let kind = TaskKind::Toss;
        let mut r = openpi::client::zero_request();
        (r.episode, r.seq, r.frame) = (5, 0, 0);
        let mut observed = protocol::State([0.0; STATE_DIMS]);
        for (i, x) in observed.0[OBS_BASE..OBS_BASE + OBS_DIMS]
            .iter_mut()
            .enumerate()
        {
            *x = 0.01 * i as f32;
        }
        let info = host_core::EpisodeInfo {
            episode: 5,
            configuration: 0,
            seed: 1234,
            phase: host_core::EpisodePhase::Online,
            reset: host_core::Reset::Nominal,
        };
        let value = build_request(
            &ClientConfig::default(),
            &r,
            Some(&info),
            &[(SCENE_KEY.to_owned(), scene_value(&observed))],
        );
        // The default (calibrated) model and another one given to the server: the same
        // chunks as the policy in process with that model, and different ones from each.
        let mut chunks = Vec::new();
        for faults in [None, Some(VlaFaults::tidy(kind))] {
            let mut served = ServedSimPolicy::new(kind, LatencyModel::S1, false);
            if let Some(f) = faults {
                served = served.with_faults(f);
            }
            let reply = served.infer(&value).unwrap();
            let actions = NdArray::from_value(get(&reply, "actions").unwrap())
                .unwrap()
                .unwrap();
            // The same policy in process, reseeded and shown the same picture.
            let mut local = SimBasePolicy::new(kind, 1234)
                .with_faults(faults.unwrap_or(VlaFaults::calibrated(kind)));
            let mut camera = r.state;
            camera.0[OBS_BASE..OBS_BASE + OBS_DIMS]
                .copy_from_slice(&observed.0[OBS_BASE..OBS_BASE + OBS_DIMS]);
            local.see(&camera);
            let want = local.infer(&r);
            let got = actions.to_f32().unwrap();
            let want: Vec<f32> = want.chunk.frames.iter().flat_map(|f| f.0).collect();
            assert_eq!(got, want);
            let token = NdArray::from_value(get(&reply, "rl_token").unwrap())
                .unwrap()
                .unwrap();
            assert_eq!(token.shape(), &[crate::base_policy::TOKEN_DIMS]);
            chunks.push(got);
        }
        assert_ne!(
            chunks[0], chunks[1],
            "the server uses the model it was given"
        );
    }

    #[test]
    fn requests_without_the_s1_fields_get_an_error_text() {
        let mut served = ServedSimPolicy::new(TaskKind::Toss, LatencyModel::S1, false);
        let mut config = ClientConfig::default();
        config.request.s1_fields = false;
        let value = build_request(&config, &openpi::client::zero_request(), None, &[]);
        let e = served.infer(&value).unwrap_err();
        assert!(e.contains("s1/committed"), "{e}");
        assert!(served.infer(&Value::from(3)).is_err());
    }
}
