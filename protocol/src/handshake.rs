//! The versioned handshake: the controller's [`Hello`], the host's [`HelloReply`].
//!
//! The controller sends `Hello` first on every connection and sends nothing else until the
//! reply. The host answers with [`answer_hello`]; anything but `Accepted` ends the connection.
//! `Accepted` carries the host's nonce; the two `Auth` messages that follow
//! ([`crate::auth::hello_tag`]) prove to each side that the other holds the key
//! (`WIRE.md` §3).

use crate::auth::Nonce;
use crate::config::LoopConfig;
use crate::messages::{HandshakeError, Hello, HelloReply, Limits, PROTOCOL_VERSION};

/// The host's answer to `hello`, given the loop configuration the host was started with.
///
/// Checks, in order: the protocol version; the controller's configuration on its own
/// (including that its action dims are `D` and its limits are sane); equality with the
/// host's configuration. `nonce` is the host's fresh challenge of this connection.
pub fn answer_hello<const D: usize>(
    hello: &Hello<D>,
    host: &LoopConfig,
    nonce: Nonce,
) -> HelloReply {
    match check_hello(hello, host) {
        Ok(()) => HelloReply::Accepted {
            version: PROTOCOL_VERSION,
            nonce,
        },
        Err(e) => HelloReply::Rejected(e),
    }
}

fn check_hello<const D: usize>(hello: &Hello<D>, host: &LoopConfig) -> Result<(), HandshakeError> {
    if hello.version != PROTOCOL_VERSION {
        return Err(HandshakeError::VersionMismatch {
            host: PROTOCOL_VERSION,
            controller: hello.version,
        });
    }
    let config = &hello.config;
    if config.validate().is_err()
        || usize::from(config.action_dims) != D
        || !limits_are_sane(&hello.limits)
    {
        return Err(HandshakeError::InvalidConfig);
    }
    if config != host {
        return Err(HandshakeError::ConfigMismatch { host: *host });
    }
    Ok(())
}

/// Finite everywhere, `min <= max` per dimension, and non-negative rate limits.
fn limits_are_sane<const D: usize>(limits: &Limits<D>) -> bool {
    let ranges_ok = limits
        .position_min
        .0
        .iter()
        .zip(&limits.position_max.0)
        .all(|(lo, hi)| lo.is_finite() && hi.is_finite() && lo <= hi);
    let rates_ok = [
        &limits.velocity_max,
        &limits.acceleration_max,
        &limits.jerk_max,
    ]
    .iter()
    .all(|rate| rate.0.iter().all(|x| x.is_finite() && *x >= 0.0));
    ranges_ok && rates_ok
}

/// The controller's reading of the host's reply: the host's version and nonce, or why it
/// refused.
pub fn check_reply(reply: &HelloReply) -> Result<(u16, Nonce), HandshakeError> {
    match *reply {
        HelloReply::Accepted { version, nonce } if version == PROTOCOL_VERSION => {
            Ok((version, nonce))
        }
        HelloReply::Accepted { version, .. } => Err(HandshakeError::VersionMismatch {
            host: version,
            controller: PROTOCOL_VERSION,
        }),
        HelloReply::Rejected(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::Action;

    fn limits() -> Limits<2> {
        Limits {
            position_min: Action([-1.0, -2.0]),
            position_max: Action([1.0, 2.0]),
            velocity_max: Action([3.0, 3.0]),
            acceleration_max: Action([10.0, 10.0]),
            jerk_max: Action([100.0, 100.0]),
        }
    }

    fn config() -> LoopConfig {
        LoopConfig {
            action_dims: 2,
            ..LoopConfig::S1
        }
    }

    fn hello() -> Hello<2> {
        Hello {
            version: PROTOCOL_VERSION,
            config: config(),
            limits: limits(),
            nonce: Nonce([3; 16]),
        }
    }

    const N: Nonce = Nonce([9; 16]);

    #[test]
    fn accepts_a_matching_controller() {
        let reply = answer_hello(&hello(), &config(), N);
        assert_eq!(
            reply,
            HelloReply::Accepted {
                version: PROTOCOL_VERSION,
                nonce: N
            }
        );
        assert_eq!(check_reply(&reply), Ok((PROTOCOL_VERSION, N)));
    }

    #[test]
    fn version_is_checked_first() {
        let h = Hello {
            version: PROTOCOL_VERSION + 1,
            config: LoopConfig {
                budget_frames: 0,
                ..config()
            },
            ..hello()
        };
        let expected = HandshakeError::VersionMismatch {
            host: PROTOCOL_VERSION,
            controller: PROTOCOL_VERSION + 1,
        };
        let reply = answer_hello(&h, &config(), N);
        assert_eq!(reply, HelloReply::Rejected(expected));
        assert_eq!(check_reply(&reply), Err(expected));
    }

    #[test]
    fn rejects_invalid_configs_and_limits() {
        let bad_config = Hello {
            config: LoopConfig {
                horizon_frames: 5,
                ..config()
            },
            ..hello()
        };
        let wrong_dims = Hello {
            config: LoopConfig::S1,
            ..hello()
        };
        let mut inverted = hello();
        inverted.limits.position_min.0[1] = 3.0;
        let mut nan = hello();
        nan.limits.jerk_max.0[0] = f32::NAN;
        let mut negative = hello();
        negative.limits.velocity_max.0[0] = -1.0;
        for h in [bad_config, wrong_dims, inverted, nan, negative] {
            assert_eq!(
                answer_hello(&h, &config(), N),
                HelloReply::Rejected(HandshakeError::InvalidConfig),
                "{h:?}"
            );
        }
    }

    #[test]
    fn rejects_a_different_loop() {
        let host = LoopConfig {
            budget_frames: 5,
            ..config()
        };
        assert_eq!(
            answer_hello(&hello(), &host, N),
            HelloReply::Rejected(HandshakeError::ConfigMismatch { host })
        );
    }

    #[test]
    fn controller_refuses_a_host_of_another_version() {
        assert_eq!(
            check_reply(&HelloReply::Accepted {
                version: 7,
                nonce: N
            }),
            Err(HandshakeError::VersionMismatch {
                host: 7,
                controller: PROTOCOL_VERSION
            })
        );
    }
}
