//! The handshake with arbitrary `Hello` and `HelloReply` fields, both through the wire:
//! the host accepts exactly when the versions match, the controller's configuration is valid,
//! has the executor's action dims and sane limits, and equals the host's; a refusal names
//! the first check that failed; the controller's reading of the reply agrees with it.
#![no_main]

use libfuzzer_sys::arbitrary::{Result, Unstructured};
use libfuzzer_sys::fuzz_target;
use protocol::Nonce;
use protocol::{
    Action, ControllerMessage, HandshakeError, Hello, HelloReply, HostMessage, Limits, LoopConfig,
    PROTOCOL_VERSION, answer_hello, check_reply,
};
use smoothrl_fuzz::{any_f32, near_u16, through_wire};

fuzz_target!(|data: &[u8]| {
    let mut u = Unstructured::new(data);
    // Two dims (short inputs reach everything) and the S1 platform's 31.
    let _ = if u.arbitrary::<bool>().unwrap_or(false) {
        handshake::<31>(&mut u)
    } else {
        handshake::<2>(&mut u)
    };
});

fn loop_config(u: &mut Unstructured<'_>, near: LoopConfig) -> Result<LoopConfig> {
    Ok(LoopConfig {
        action_dims: near_u16(u, near.action_dims)?,
        frame_rate_hz: near_u16(u, near.frame_rate_hz)?,
        budget_frames: near_u16(u, near.budget_frames)?,
        horizon_frames: near_u16(u, near.horizon_frames)?,
    })
}

fn action<const D: usize>(u: &mut Unstructured<'_>, sign: f32) -> Result<Action<D>> {
    let mut a = Action([0.0; D]);
    // Mostly plausible limits, so a valid Hello is common.
    let plausible = u.ratio(3u8, 4)?;
    for x in &mut a.0 {
        *x = if plausible {
            sign * f32::from(u.int_in_range(0u16..=400)?) * 0.05
        } else {
            any_f32(u)?
        };
    }
    Ok(a)
}

fn limits<const D: usize>(u: &mut Unstructured<'_>) -> Result<Limits<D>> {
    Ok(Limits {
        position_min: action(u, -1.0)?,
        position_max: action(u, 1.0)?,
        velocity_max: action(u, 1.0)?,
        acceleration_max: action(u, 1.0)?,
        jerk_max: action(u, 1.0)?,
    })
}

/// What the handshake promises about limits, stated independently of its code.
fn sane<const D: usize>(l: &Limits<D>) -> bool {
    (0..D).all(|d| {
        let (lo, hi) = (l.position_min.0[d], l.position_max.0[d]);
        let rates = [
            l.velocity_max.0[d],
            l.acceleration_max.0[d],
            l.jerk_max.0[d],
        ];
        lo.is_finite()
            && hi.is_finite()
            && lo <= hi
            && rates.iter().all(|r| r.is_finite() && *r >= 0.0)
    })
}

fn handshake<const D: usize>(u: &mut Unstructured<'_>) -> Result<()> {
    let platform = LoopConfig {
        action_dims: D as u16,
        ..LoopConfig::S1
    };
    let host = loop_config(u, platform)?;
    let config = if u.ratio(1u8, 2)? {
        host
    } else {
        loop_config(u, platform)?
    };
    let sent = Hello {
        version: near_u16(u, PROTOCOL_VERSION)?,
        config,
        limits: limits::<D>(u)?,
        nonce: Nonce(u.arbitrary()?),
    };
    // The host reads what the controller sent.
    let ControllerMessage::Hello(hello) =
        through_wire::<ControllerMessage<D, 1, 1>>(&ControllerMessage::Hello(sent))
    else {
        panic!("a Hello decodes as a Hello");
    };
    let host_nonce = Nonce(u.arbitrary()?);
    let reply = answer_hello(&hello, &host, host_nonce);

    let expected = if hello.version != PROTOCOL_VERSION {
        Err(HandshakeError::VersionMismatch {
            host: PROTOCOL_VERSION,
            controller: hello.version,
        })
    } else if hello.config.validate().is_err()
        || usize::from(hello.config.action_dims) != D
        || !sane(&hello.limits)
    {
        Err(HandshakeError::InvalidConfig)
    } else if hello.config != host {
        Err(HandshakeError::ConfigMismatch { host })
    } else {
        Ok(PROTOCOL_VERSION)
    };
    match expected {
        Ok(version) => assert_eq!(
            reply,
            HelloReply::Accepted {
                version,
                nonce: host_nonce
            }
        ),
        Err(e) => assert_eq!(reply, HelloReply::Rejected(e)),
    }
    if let HelloReply::Accepted { .. } = reply {
        assert_eq!(hello.version, PROTOCOL_VERSION);
        assert_eq!(hello.config, host);
        assert!(host.validate().is_ok());
    }

    // The controller reads the host's reply.
    let HostMessage::HelloReply(read) =
        through_wire::<HostMessage<D, 1>>(&HostMessage::HelloReply(reply))
    else {
        panic!("a HelloReply decodes as a HelloReply");
    };
    assert_eq!(read, reply);
    assert_eq!(check_reply(&read), expected.map(|v| (v, host_nonce)));

    // Any reply at all, as a controller may receive from a foreign host.
    let other = match u.int_in_range(0u8..=3)? {
        0 | 1 => HelloReply::Accepted {
            version: near_u16(u, PROTOCOL_VERSION)?,
            nonce: Nonce(u.arbitrary()?),
        },
        2 => HelloReply::Rejected(HandshakeError::VersionMismatch {
            host: u.arbitrary()?,
            controller: u.arbitrary()?,
        }),
        _ => HelloReply::Rejected(if u.arbitrary()? {
            HandshakeError::InvalidConfig
        } else {
            HandshakeError::ConfigMismatch {
                host: loop_config(u, platform)?,
            }
        }),
    };
    let read = check_reply(&other);
    match other {
        HelloReply::Accepted { version, nonce } if version == PROTOCOL_VERSION => {
            assert_eq!(read, Ok((version, nonce)))
        }
        HelloReply::Accepted { version, .. } => assert_eq!(
            read,
            Err(HandshakeError::VersionMismatch {
                host: version,
                controller: PROTOCOL_VERSION,
            })
        ),
        HelloReply::Rejected(e) => assert_eq!(read, Err(e)),
    }
    Ok(())
}
