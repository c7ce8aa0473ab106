//! The key, button and axis mapping driven by scripted events, through the same
//! `HumanOperator` and `Mapper` the keyboard and gamepad threads feed: outcomes, aborts,
//! interventions (keyboard hold, gamepad residual and absolute), the dead-man button,
//! bound clamping, the dead zone and the reset prompt.

mod common;

use common::{decide, first_absolute_chunk, info, request};
use host_core::Operator;
use host_operator::{
    Axis, Button, Command, GamepadMode, HumanOperator, InputEvent, Mapper, OperatorConfig,
    script_operator,
};
use protocol::s1::{ACTION_DIMS, FRAME_RATE_HZ, REGION_FRAMES, TRAINABLE_DIMS};
use protocol::{Action, Intervention, Outcome};

/// Watches frames `from..to` one by one; the frame the episode was decided at, and how.
fn watch(op: &mut HumanOperator, from: u32, to: u32) -> Option<(u32, Outcome)> {
    let frame = [Action::<ACTION_DIMS>::ZERO];
    (from..to).find_map(|f| op.watch(f, &frame).map(|o| (f, o)))
}

fn script(text: &str) -> HumanOperator {
    script_operator(OperatorConfig::default(), text).expect("script")
}

#[test]
fn keys_mark_the_outcome_at_their_frame_and_the_first_label_counts() {
    let mut op = script(
        "1 reset key enter\n1 30 key s\n1 31 key f\n2 reset key enter\n2 12 key f\n\
         3 reset key enter\n3 7 key a\n",
    );
    assert!(op.ready(&info(1)));
    op.begin(&info(1));
    assert_eq!(watch(&mut op, 0, 100), Some((30, Outcome::Success)));
    // The later `f` of episode 1 changes nothing.
    assert_eq!(watch(&mut op, 31, 40), None);
    assert!(op.ready(&info(2)));
    op.begin(&info(2));
    assert_eq!(watch(&mut op, 0, 100), Some((12, Outcome::Failure)));
    assert!(op.ready(&info(3)));
    op.begin(&info(3));
    assert_eq!(watch(&mut op, 0, 100), Some((7, Outcome::Aborted)));
    assert_eq!(op.counters().labelled, 3);
}

#[test]
fn an_unlabelled_episode_is_not_decided_by_the_operator() {
    let mut op = script("1 reset key enter\n1 5 key x\n");
    assert!(op.ready(&info(1)));
    op.begin(&info(1));
    assert_eq!(watch(&mut op, 0, 300), None);
}

#[test]
fn quit_aborts_the_episode_and_stops_the_session() {
    let mut op = script("1 reset key enter\n1 9 key q\n2 reset key enter\n");
    assert!(op.ready(&info(1)));
    op.begin(&info(1));
    assert_eq!(watch(&mut op, 0, 50), Some((9, Outcome::Aborted)));
    assert!(!op.ready(&info(2)), "after quit no episode starts");
    // Ctrl-C is quit whatever the map says.
    let mut op = script("1 reset key ctrl-c\n");
    assert!(!op.ready(&info(1)));
}

#[test]
fn the_reset_prompt_waits_for_the_ready_key_and_a_script_without_one_stops() {
    // Episode 2 has no `enter`: the scripted session stops rather than hang.
    let mut op = script("1 reset key s\n1 reset key enter\n1 3 key enter\n1 4 key s\n");
    assert!(op.ready(&info(1)));
    op.begin(&info(1));
    // The `s` typed at the prompt did not label episode 1.
    assert_eq!(watch(&mut op, 0, 4), None);
    assert_eq!(watch(&mut op, 4, 10), Some((4, Outcome::Success)));
    // The `enter` typed during episode 1 does not reset the scene for episode 2.
    assert!(!op.ready(&info(2)));
}

#[test]
fn the_intervene_key_holds_the_pose_until_pressed_again() {
    let mut op = script("1 reset key enter\n1 6 key i\n1 18 key i\n");
    assert!(op.ready(&info(1)));
    op.begin(&info(1));
    let (flag, reference, chunk) = decide(&mut op, 1, 0);
    assert_eq!(flag, Intervention::None);
    assert_eq!(chunk, reference);
    for seq in [1, 2] {
        let (flag, reference, chunk) = decide(&mut op, 1, seq);
        assert_eq!(flag, Intervention::Absolute);
        let (request, _) = request(1, seq);
        // Committed frames untouched; from n on, the last committed pose, every dim.
        assert_eq!(
            chunk.frames[..REGION_FRAMES],
            reference.frames[..REGION_FRAMES]
        );
        for f in &chunk.frames[REGION_FRAMES..] {
            assert_eq!(*f, request.committed[REGION_FRAMES - 1]);
        }
    }
    let (flag, reference, chunk) = decide(&mut op, 1, 3);
    assert_eq!(flag, Intervention::None);
    assert_eq!(chunk, reference);
    assert_eq!(op.counters().absolute_chunks, 2);
}

#[test]
fn the_sticks_intervene_only_while_the_dead_man_button_is_held() {
    let mut op = script(
        "1 reset key enter\n1 0 axis LeftStickX 1.0\n1 6 button LeftTrigger down\n\
         1 12 axis LeftStickX 0.55\n1 12 axis RightStickY -1\n1 18 button LeftTrigger up\n",
    );
    assert!(op.ready(&info(1)));
    op.begin(&info(1));
    // Stick deflected, dead-man released: no intervention.
    let (flag, reference, chunk) = decide(&mut op, 1, 0);
    assert_eq!((flag, chunk), (Intervention::None, reference));
    // Held: full deflection on dim 0 at the default gain (= the bound).
    let (flag, reference, chunk) = decide(&mut op, 1, 1);
    assert_eq!(flag, Intervention::Residual);
    let g = OperatorConfig::default().gamepad;
    for (i, (a, b)) in chunk.frames.iter().zip(&reference.frames).enumerate() {
        for d in 0..ACTION_DIMS {
            let expected = if i >= REGION_FRAMES && d == 0 {
                g.gain
            } else {
                0.0
            };
            assert!(
                (a.0[d] - b.0[d] - expected).abs() < 1e-6,
                "frame {i} dim {d}"
            );
        }
    }
    // 0.55 past a 0.1 dead zone is half deflection; right stick Y onto dim 10.
    let (flag, reference, chunk) = decide(&mut op, 1, 2);
    assert_eq!(flag, Intervention::Residual);
    let delta = |d: usize| chunk.frames[REGION_FRAMES].0[d] - reference.frames[REGION_FRAMES].0[d];
    assert!((delta(0) - 0.5 * g.gain).abs() < 1e-6, "{}", delta(0));
    assert!((delta(10) + g.gain).abs() < 1e-6, "{}", delta(10));
    assert_eq!(delta(1), 0.0);
    // Released: no intervention, whatever the sticks say.
    let (flag, reference, chunk) = decide(&mut op, 1, 3);
    assert_eq!((flag, chunk), (Intervention::None, reference));
    assert_eq!(op.counters().residual_chunks, 2);
}

fn mapper(config: OperatorConfig) -> Mapper {
    config.validate().expect("valid");
    Mapper::new(config)
}

fn residual(m: &Mapper) -> [f32; protocol::s1::TRAINABLE] {
    match m.command() {
        Command::Residual(r) => r,
        other => panic!("not a residual: {other:?}"),
    }
}

#[test]
fn the_residual_is_clamped_to_the_bound_and_the_dead_zone_is_zero() {
    let mut config = OperatorConfig::default();
    config.gamepad.gain = 0.2;
    config.gamepad.bound = 0.05;
    config.gamepad.dead_zone = 0.2;
    config.gamepad.axes[1].scale = -1.0; // LeftStickY onto dim 1, inverted
    let mut m = mapper(config);
    m.feed(&InputEvent::Button {
        button: Button::LeftTrigger,
        pressed: true,
    });
    let at = |d: usize| {
        TRAINABLE_DIMS
            .iter()
            .position(|&x| x == d)
            .expect("trainable")
    };
    for (value, expected) in [
        (1.0, 0.05), // 0.2 clamped to the bound
        (-1.0, -0.05),
        (0.2, 0.0),   // at the dead zone
        (-0.15, 0.0), // inside it
        (0.3, 0.025), // (0.3 - 0.2) / 0.8 * 0.2
        (7.0, 0.05),  // beyond [-1, 1]: clamped to 1 first
    ] {
        m.feed(&InputEvent::Axis {
            axis: Axis::LeftStickX,
            value,
        });
        m.feed(&InputEvent::Axis {
            axis: Axis::LeftStickY,
            value,
        });
        let r = residual(&m);
        assert!((r[at(0)] - expected).abs() < 1e-6, "{value}: {}", r[at(0)]);
        assert!(
            (r[at(1)] + expected).abs() < 1e-6,
            "{value}: inverted {}",
            r[at(1)]
        );
        assert!(r.iter().all(|x| x.abs() <= 0.05 + 1e-7));
    }
    // A non-finite value is refused and counted; the axis keeps its last value.
    m.feed(&InputEvent::Axis {
        axis: Axis::LeftStickX,
        value: f32::NAN,
    });
    assert_eq!(m.ignored(), 1);
    assert!((residual(&m)[at(0)] - 0.05).abs() < 1e-6);
}

#[test]
fn a_lost_gamepad_releases_the_dead_man_and_centres_the_sticks() {
    let mut m = mapper(OperatorConfig::default());
    m.feed(&InputEvent::Button {
        button: Button::LeftTrigger,
        pressed: true,
    });
    m.feed(&InputEvent::Axis {
        axis: Axis::RightStickX,
        value: 0.9,
    });
    assert!(matches!(m.command(), Command::Residual(_)));
    m.feed(&InputEvent::GamepadLost);
    assert_eq!(m.command(), Command::None);
    // Pressed again: centred sticks, a zero residual.
    m.feed(&InputEvent::Button {
        button: Button::LeftTrigger,
        pressed: true,
    });
    assert!(residual(&m).iter().all(|x| *x == 0.0));
    // Another button is not the dead-man.
    let mut m = mapper(OperatorConfig::default());
    m.feed(&InputEvent::Button {
        button: Button::South,
        pressed: true,
    });
    assert_eq!(m.command(), Command::None);
}

#[test]
fn absolute_mode_integrates_the_sticks_into_a_target_from_where_the_robot_is() {
    let mut config = OperatorConfig::default();
    config.gamepad.mode = GamepadMode::Absolute;
    config.gamepad.speed = 0.3;
    config.gamepad.dead_zone = 0.0;
    let mut op = script_operator(
        config,
        "1 reset key enter\n1 0 button LeftTrigger down\n1 0 axis LeftStickX 0.5\n\
         1 0 axis DPadY -1\n",
    )
    .expect("script");
    let (start, chunk) = first_absolute_chunk(&mut op);
    let dt = 1.0 / FRAME_RATE_HZ as f32;
    for (i, f) in chunk.frames[REGION_FRAMES..].iter().enumerate() {
        let t = (i + 1) as f32 * dt;
        for d in 0..ACTION_DIMS {
            let v = match d {
                0 => 0.15,
                2 | 11 => -0.3,
                _ => 0.0,
            };
            assert!(
                (f.0[d] - (start.0[d] + v * t)).abs() < 1e-5,
                "frame {i} dim {d}"
            );
        }
    }
}
