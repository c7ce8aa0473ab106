//! The simulated task with its base policy behind `hil-policy-server`'s protocol: an
//! episode through the openpi client gives the in-process policy's first chunk and token,
//! and every request is answered.

#![allow(clippy::unwrap_used)]

use hil_sim::base_policy::{LatencyModel, TOKEN_DIMS};
use hil_sim::environment::SimEnvironment;
use hil_sim::host_core::{Environment, NoOperator, ZeroActor};
use hil_sim::policy_server::{ServedEnvironment, ServedSimPolicy};
use hil_sim::tasks::TaskKind;
use openpi::{ClientConfig, OpenpiPolicy};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[test]
fn an_episode_through_the_policy_server_matches_the_in_process_policy_where_it_must() {
    let kind = TaskKind::Toss;
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("ws://{}", listener.local_addr().unwrap());
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    // Replies at once: the test checks the plumbing, not the latency.
    let server = std::thread::spawn(move || {
        openpi::server::serve(
            listener,
            openpi::rmpv::Value::Map(vec![]),
            move || ServedSimPolicy::new(kind, LatencyModel::S1, false),
            s,
        )
    });
    let config = ClientConfig {
        url,
        // Unoptimised test builds on a shared machine: room for the round trip.
        deadline_ms: 2000,
        ..ClientConfig::default()
    };
    let mut served = ServedEnvironment::new(
        SimEnvironment::new(kind),
        OpenpiPolicy::new(config).unwrap(),
    );
    let mut local = SimEnvironment::new(kind);
    let info = local.training_episode(7, 1);
    let remote_log = served
        .run_episode(&info, &mut ZeroActor, &mut NoOperator)
        .unwrap();
    let local_log = local
        .run_episode(&info, &mut ZeroActor, &mut NoOperator)
        .unwrap();
    stop.store(true, Ordering::Relaxed);
    server.join().unwrap();

    let counters = served.policy().counters();
    assert!(!remote_log.decisions.is_empty());
    assert_eq!(
        counters.ok,
        remote_log.decisions.len() as u64,
        "{counters:?}"
    );
    assert_eq!(counters.late, 0);
    // The first request is the same in both (frame 0, same state and scene): so are the
    // policy's chunk and token, computed by the server from what the request carries.
    let (r, l) = (&remote_log.decisions[0], &local_log.decisions[0]);
    assert_eq!(r.request, l.request);
    assert_eq!(r.reference, l.reference);
    assert_eq!(r.token.len(), TOKEN_DIMS);
    assert_eq!(r.token, l.token);
    assert!(remote_log.end_frame > 0);
}
