//! The fleet's Zenoh session: peers over TCP, the learner listening and the hosts
//! connecting to it, scouting off (a fleet is the endpoints it is given, never whatever
//! answers on the LAN). A host keeps retrying its learner in the background, so it starts,
//! runs and keeps its outbox while the learner is away.
//!
//! With a fleet key, two layers: Zenoh's user-and-password authentication of every
//! session (a challenge–response; the password is derived from the key, so a peer
//! without the key cannot open a session with the learner, neither to publish nor to
//! subscribe), and the key's tag on every message ([`super::wire`]). Without a key
//! ([`Key::PUBLIC`]) every endpoint must be loopback.

use protocol::auth::Key;
use std::net::{SocketAddr, ToSocketAddrs};
use zenoh::Wait;

/// A Zenoh failure.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// An endpoint that is not `tcp/HOST:PORT`.
    #[error("endpoint {0:?}: give tcp/HOST:PORT")]
    Endpoint(String),
    /// Without a key, an endpoint beyond this machine.
    #[error(
        "endpoint {0} is not loopback: without --key anyone could publish episodes or read \
         snapshots there; make a key with `smoothrl keygen` and give it to every member"
    )]
    NotLoopback(String),
    /// Zenoh refused the configuration or could not open.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// The socket addresses of a `tcp/HOST:PORT` endpoint.
fn addresses(endpoint: &str) -> Result<Vec<SocketAddr>, BusError> {
    let bad = || BusError::Endpoint(endpoint.to_owned());
    let rest = endpoint.strip_prefix("tcp/").ok_or_else(bad)?;
    // Zenoh endpoints may carry `#config` or `?metadata` after the address.
    let addr = rest.split(['#', '?']).next().ok_or_else(bad)?;
    let addrs: Vec<SocketAddr> = addr.to_socket_addrs().map_err(|_| bad())?.collect();
    if addrs.is_empty() {
        return Err(bad());
    }
    Ok(addrs)
}

/// Checks every endpoint's form, and without a key that it is loopback.
pub fn check_endpoints(endpoints: &[String], key: &Key) -> Result<(), BusError> {
    for e in endpoints {
        let addrs = addresses(e)?;
        if key.is_public() && !addrs.iter().all(|a| a.ip().is_loopback()) {
            return Err(BusError::NotLoopback(e.clone()));
        }
    }
    Ok(())
}

/// A JSON list of strings.
fn list(items: &[String]) -> String {
    serde_json::to_string(items).unwrap_or_else(|_| "[]".into())
}

/// Opens a peer session listening on `listen` and connecting to `connect`.
pub fn open(listen: &[String], connect: &[String], key: &Key) -> Result<zenoh::Session, BusError> {
    check_endpoints(listen, key)?;
    check_endpoints(connect, key)?;
    let z = |e: zenoh::Error| BusError::Zenoh(e.to_string());
    let mut config = zenoh::Config::default();
    for (path, value) in [
        ("mode", "\"peer\"".to_owned()),
        ("listen/endpoints", list(listen)),
        ("connect/endpoints", list(connect)),
        // Open at once, connected or not, and keep trying in the background (Zenoh's
        // peer connector; also after a link is lost): a host runs (into its outbox) while
        // its learner is down.
        ("connect/timeout_ms", "-1".to_owned()),
        ("connect/exit_on_failure", "false".to_owned()),
        (
            "connect/retry",
            "{ period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2 }".to_owned(),
        ),
        ("scouting/multicast/enabled", "false".to_owned()),
        ("scouting/gossip/enabled", "false".to_owned()),
        // A link is declared lost after 3 s of silence (the default is 10 s): a partition
        // is noticed, and reconnection begins, sooner.
        ("transport/link/tx/lease", "3000".to_owned()),
    ] {
        config.insert_json5(path, &value).map_err(z)?;
    }
    // Kept until the session has read it.
    let _dictionary = if key.is_public() {
        None
    } else {
        let password = session_password(key);
        let mut file = tempfile::NamedTempFile::new()
            .map_err(|e| BusError::Zenoh(format!("the session's password file: {e}")))?;
        std::io::Write::write_all(&mut file, format!("{SESSION_USER}:{password}\n").as_bytes())
            .map_err(|e| BusError::Zenoh(format!("the session's password file: {e}")))?;
        let path = file.path().to_string_lossy().into_owned();
        for (entry, value) in [
            ("transport/auth/usrpwd/user", SESSION_USER.to_owned()),
            ("transport/auth/usrpwd/password", password),
            ("transport/auth/usrpwd/dictionary_file", path),
        ] {
            config
                .insert_json5(entry, &serde_json::to_string(&value).unwrap_or_default())
                .map_err(z)?;
        }
        Some(file)
    };
    zenoh::open(config).wait().map_err(z)
}

/// The Zenoh user of every fleet member.
const SESSION_USER: &str = "smoothrl-fleet";

/// The Zenoh session password of a fleet key: a tag of the key under its own label, not
/// the key itself.
fn session_password(key: &Key) -> String {
    super::wire::hex(&protocol::auth::fleet_tag(key, b"zenoh-session", b"").0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_a_key_only_loopback_endpoints_are_taken() {
        let public = Key::PUBLIC;
        let key = Key::from_bytes([1; 32]);
        let local = vec!["tcp/127.0.0.1:7447".to_owned(), "tcp/[::1]:7447".to_owned()];
        check_endpoints(&local, &public).expect("loopback");
        let remote = vec!["tcp/10.1.2.3:7447".to_owned()];
        assert!(matches!(
            check_endpoints(&remote, &public),
            Err(BusError::NotLoopback(_))
        ));
        check_endpoints(&remote, &key).expect("with a key");
        for bad in ["udp/127.0.0.1:1", "tcp/nowhere", "127.0.0.1:7447"] {
            assert!(matches!(
                check_endpoints(&[bad.to_owned()], &key),
                Err(BusError::Endpoint(_))
            ));
        }
    }
}
