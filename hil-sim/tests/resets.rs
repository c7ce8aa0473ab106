//! Resets as a person leaves them: training episodes vary around the nominal poses, the
//! evaluation set is nominal, and the held-out set varies from seeds training never uses.

use hil_sim::environment::SimEnvironment;
use hil_sim::host_core::{Environment, Reset};
use hil_sim::rng::{SimRng, Stream};
use hil_sim::tasks::{Scene, Task, TaskConfig, TaskKind};
use std::collections::HashSet;

fn scene_of(kind: TaskKind, info: &hil_sim::host_core::EpisodeInfo) -> Scene {
    let config = TaskConfig::new(kind, info.configuration as usize).with_reset(info.reset);
    Task::new(config, &mut SimRng::new(info.seed, Stream::Task)).scene()
}

#[test]
fn training_episodes_vary_around_the_nominal_scene_and_evaluation_stays_nominal() {
    for kind in TaskKind::ALL {
        let env = SimEnvironment::new(kind);
        let nominal = |index: u32| Scene::of(TaskConfig::new(kind, index as usize));
        for info in env.evaluation_set(0) {
            assert_eq!(info.reset, Reset::Nominal);
            assert_eq!(scene_of(kind, &info), nominal(info.configuration));
        }
        let mut moved = 0;
        for index in 1..=40 {
            let info = env.training_episode(0, index);
            assert_eq!(info.reset, Reset::Varied);
            let (varied, home) = (scene_of(kind, &info), nominal(info.configuration));
            assert_ne!(varied, home, "{kind:?} episode {index}");
            // The jitter is of reset size: within 10 cm of every nominal point.
            let mut points = Vec::new();
            varied.map_points(|p| {
                points.push(p);
                p
            });
            let mut k = 0;
            home.map_points(|p| {
                let d = (points[k] - p).norm();
                assert!(d < 0.10, "{kind:?}: a point moved {d} m");
                moved += usize::from(d > 0.0);
                k += 1;
                p
            });
        }
        assert!(moved > 0);
    }
}

#[test]
fn the_held_out_set_varies_from_seeds_no_training_episode_uses() {
    for kind in TaskKind::ALL {
        let env = SimEnvironment::new(kind);
        let training: HashSet<u64> = (1..=2000)
            .map(|i| env.training_episode(7, i).seed)
            .collect();
        let nominal: HashSet<u64> = env.evaluation_set(7).iter().map(|e| e.seed).collect();
        let held_out = env.held_out_set(7);
        assert_eq!(held_out.len(), kind.eval_size());
        for info in &held_out {
            assert_eq!(info.reset, Reset::Varied);
            assert!(!training.contains(&info.seed) && !nominal.contains(&info.seed));
        }
        // Same run seed, same set; another run seed, another set.
        assert_eq!(held_out, env.held_out_set(7));
        assert_ne!(held_out, env.held_out_set(8));
    }
}
