//! The simulated person at the robot: calibrated against the paper's operators, reacting
//! no faster than a person, and stepping back as the policy improves.

use hil_sim::episode::ExecutionMode;
use hil_sim::host_core::{EpisodeInfo, EpisodePhase, Operator, Reset};
use hil_sim::operator::{InterventionMode, OperatorConfig, SimOperator};
use hil_sim::protocol::{Intervention, Outcome};
use hil_sim::sim_loop::SimLoop;
use hil_sim::tasks::{TaskConfig, TaskKind, episode_seed};

/// Far-bin toss configurations (index `object · 6 + bin`, bins 2 and 5 are the far ones).
fn far_bins() -> Vec<TaskConfig> {
    TaskConfig::eval_set(TaskKind::Toss)
        .into_iter()
        .filter(|c| c.index % 3 == 2)
        .collect()
}

/// Success rate of operator-driven episodes in `mode` on the far bins over `seeds` seeds,
/// and the fraction of episodes in which it took over.
fn operator_driven(mode: InterventionMode, seeds: u64, reset: Reset) -> (f64, f64) {
    let (mut successes, mut helped, mut trials) = (0u32, 0u32, 0u32);
    for seed in 0..seeds {
        for config in far_bins() {
            let config = config.with_reset(reset);
            let s = episode_seed(seed ^ 0xCA11_B8A7E, config);
            let mut op = SimOperator::new(TaskKind::Toss, OperatorConfig::new(mode));
            let record = SimLoop::new(config, s, ExecutionMode::Asynchronous)
                .with_operator(&mut op)
                .run();
            trials += 1;
            successes += u32::from(record.outcome == Outcome::Success);
            helped += u32::from(op.interventions() > 0);
        }
    }
    (
        f64::from(successes) / f64::from(trials),
        f64::from(helped) / f64::from(trials),
    )
}

/// The paper's operators succeed on about 80 % (residual) and 30 % (absolute) of far-bin
/// throws on its real base policy. On the simulated one, whose chunks carry 10-14 Hz
/// jitter and seam mismatch that no hand controller takes out and that spoil a throw
/// (`hil-sim/README.md`, "The simulated base policy"), both stay lower; what holds is the
/// paper's order: residual corrections well ahead of the base and of absolute
/// teleoperation.
#[test]
fn operator_driven_far_toss_keeps_the_papers_order_of_the_two_modes() {
    let (residual, res_help) = operator_driven(InterventionMode::Residual, 20, Reset::Nominal);
    let (absolute, abs_help) = operator_driven(InterventionMode::Absolute, 20, Reset::Nominal);
    let (base, _) = {
        let mut s = 0u32;
        let mut n = 0u32;
        for seed in 0..20u64 {
            for config in far_bins() {
                let r = SimLoop::new(
                    config,
                    episode_seed(seed ^ 0xCA11_B8A7E, config),
                    ExecutionMode::Asynchronous,
                )
                .run();
                s += u32::from(r.outcome == Outcome::Success);
                n += 1;
            }
        }
        (f64::from(s) / f64::from(n), ())
    };
    println!(
        "far toss bins, 120 episodes each: base {base:.3}, residual {residual:.3} (took over in {res_help:.3}), absolute {absolute:.3} (took over in {abs_help:.3})"
    );
    assert!(residual >= base + 0.05, "residual {residual}, base {base}");
    assert!(
        residual >= 1.5 * absolute,
        "residual {residual}, absolute {absolute}"
    );
    assert!(absolute <= 0.40, "absolute {absolute}");
}

#[test]
fn the_correction_starts_no_sooner_than_a_reaction_time_after_the_person_saw_the_stray() {
    let config = TaskConfig::new(TaskKind::Toss, 5);
    let mut checked = 0;
    for seed in 0..10u64 {
        let base = SimLoop::new(config, seed, ExecutionMode::Asynchronous).run();
        let mut op = SimOperator::new(
            TaskKind::Toss,
            OperatorConfig::new(InterventionMode::Residual),
        );
        let watched = SimLoop::new(config, seed, ExecutionMode::Asynchronous)
            .with_operator(&mut op)
            .run();
        let Some((seen, from)) = op.reaction() else {
            continue;
        };
        // 200 ms at 30 frames per second.
        assert!(from - seen >= 6, "seen at {seen}, acting from {from}");
        // Until its correction acts, the robot does what it did without the person.
        let first_changed = base
            .frames
            .iter()
            .zip(watched.frames.iter())
            .position(|(a, b)| a.issued != b.issued)
            .expect("the correction changed something");
        let changed_frame = watched.frames[first_changed].action_frame;
        assert!(
            changed_frame >= from,
            "changed at {changed_frame}, acting from {from}"
        );
        assert!(
            watched
                .decisions
                .iter()
                .any(|d| d.intervention == Intervention::Residual)
        );
        checked += 1;
    }
    assert!(
        checked >= 5,
        "the operator reacted in only {checked} of 10 far-bin episodes"
    );
}

#[test]
fn the_person_misjudges_far_positions_by_centimetres_and_near_ones_by_millimetres() {
    use hil_sim::operator::PersonModel;
    use hil_sim::rng::{SimRng, Stream};
    let person = PersonModel::HUMAN;
    let rms = |distance: f64| {
        let mut rng = SimRng::new(3, Stream::User);
        let p = person.eye + hil_sim::geometry::vec3(distance, 0.0, 0.0);
        let n = 2000;
        let sum: f64 = (0..n)
            .map(|_| (person.perceive(p, &mut rng) - p).norm_squared())
            .sum();
        (sum / f64::from(n)).sqrt()
    };
    let (near, far) = (rms(0.5), rms(2.5));
    assert!(near < 0.004, "at 0.5 m: {near} m");
    assert!(far > 0.02, "at 2.5 m: {far} m");
}

fn info(phase: EpisodePhase, seed: u64) -> EpisodeInfo {
    EpisodeInfo {
        episode: seed as u32,
        configuration: 5,
        seed,
        phase,
        reset: Reset::Nominal,
    }
}

#[test]
fn the_operator_helps_only_while_recent_episodes_fail_more_than_the_target_allows() {
    let config = OperatorConfig::new(InterventionMode::Residual).balanced(0.5, 10);
    let mut op = SimOperator::new(TaskKind::Toss, config);
    assert!(op.wants_to_help(), "with nothing in mind it helps");
    for k in 0..10 {
        op.end(&info(EpisodePhase::Online, k), Outcome::Success);
    }
    assert!(!op.wants_to_help(), "10 of 10 recent successes");
    // Evaluation episodes are not the person's business.
    for k in 0..10 {
        op.end(&info(EpisodePhase::Evaluation, k), Outcome::Failure);
    }
    assert!(!op.wants_to_help());
    for k in 0..6 {
        op.end(&info(EpisodePhase::Online, k), Outcome::Failure);
    }
    assert!(op.wants_to_help(), "4 of 10 recent successes");
    op.begin(&info(EpisodePhase::Online, 1));
    assert_eq!(op.episodes_helped(), 1);
}

#[test]
fn the_default_operator_sits_out_the_seed_episodes_and_steps_back_as_the_policy_improves() {
    use hil_sim::operator::OperatorSettings;
    use hil_sim::oracle::OracleActor;
    let settings = OperatorSettings::default();
    let config = TaskConfig::new(TaskKind::Toss, 5);
    let mut op = settings
        .operator(TaskKind::Toss)
        .expect("toss has an operator");
    SimLoop::new(config, 1, ExecutionMode::Asynchronous)
        .with_phase(EpisodePhase::Seed)
        .with_operator(&mut op)
        .run();
    assert_eq!((op.interventions(), op.episodes_helped()), (0, 0));

    // The same person beside a weak policy and beside a near-perfect one, 30 episodes.
    let helped_beside = |oracle: bool| {
        let mut op = settings.operator(TaskKind::Toss).expect("operator");
        for k in 0..30u64 {
            let config = TaskConfig::new(TaskKind::Toss, (k % 18) as usize);
            let info = EpisodeInfo {
                configuration: config.index as u32,
                ..info(EpisodePhase::Online, k)
            };
            let lp = SimLoop::new(config, k, ExecutionMode::Asynchronous).with_operator(&mut op);
            let record = if oracle {
                lp.with_actor(OracleActor::new(TaskKind::Toss)).run()
            } else {
                lp.run()
            };
            op.end(&info, record.outcome);
        }
        op.episodes_helped()
    };
    let (weak, strong) = (helped_beside(false), helped_beside(true));
    println!("helped in {weak} of 30 beside the base policy, {strong} beside the oracle");
    assert!(
        weak >= 8,
        "beside the base policy it helped in {weak} of 30"
    );
    assert!(
        strong <= weak / 2,
        "beside the oracle it helped in {strong} of 30 (base: {weak})"
    );
}
