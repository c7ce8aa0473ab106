//! The `smoothrl` subcommands, as library functions the thin binary calls.

use crate::device::DeviceChoice;
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use std::time::Instant;
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Kind, Tensor};

/// The simulator's tasks (DESIGN §5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Task {
    /// Toss an object into a bin: release velocity built over a continuous swing.
    Toss,
    /// Bimanual pen capping within 5 mm.
    PenCap,
    /// Open a box: a 1 mm blade into a 2–3 mm seam.
    BoxOpen,
}

/// `smoothrl train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Simulated task.
    #[arg(long, value_enum, default_value = "toss")]
    pub task: Task,
    /// Seed of the whole run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Cumulative episodes, the 50 base-only seed episodes included.
    #[arg(long, default_value_t = 250)]
    pub episodes: u32,
    /// Output folder for the report.
    #[arg(long, default_value = "runs/latest")]
    pub out: PathBuf,
    /// libtorch device: `cpu` or `cuda`.
    #[arg(long, default_value_t = DeviceChoice::Cpu)]
    pub device: DeviceChoice,
}

/// Runs the parts of the training path that exist, each clearly labelled.
pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let device = args.device.resolve()?;
    let task = args
        .task
        .to_possible_value()
        .map(|value| value.get_name().to_owned())
        .unwrap_or_default();
    println!(
        "smoothrl train: task {task}, seed {}, {} episodes, device {}",
        args.seed, args.episodes, args.device
    );
    println!(
        "NOTE: the simulator and the online-RL learner are not built yet, so no policy is \
         trained and no report is written. This run exercises the part of the path that \
         exists:"
    );
    println!("[1/1] learner compute on libtorch: actor-sized MLP, Adam steps");
    tch::manual_seed(args.seed as i64);
    let timing = actor_sized_adam_steps(device, 20)?;
    println!(
        "      {} Adam steps, batch 256, 3 x 512 LayerNorm MLP: {:.2} ms/step, loss {:.4} -> {:.4}",
        timing.steps, timing.ms_per_step, timing.loss_before, timing.loss_after
    );
    Ok(())
}

/// What [`actor_sized_adam_steps`] measured.
#[derive(Debug, Clone, Copy)]
pub struct StepTiming {
    /// Steps taken.
    pub steps: u32,
    /// Mean wall time per step.
    pub ms_per_step: f64,
    /// Loss before the first step.
    pub loss_before: f64,
    /// Loss after the last step.
    pub loss_after: f64,
}

/// Regresses random targets with the actor's shape at S1 sizes (`z` 256, `s` 64,
/// `ā` 12 frames × 20 dims in, 12 × 20 out) to show libtorch trains on `device`.
pub fn actor_sized_adam_steps(device: tch::Device, steps: u32) -> anyhow::Result<StepTiming> {
    const INPUT: i64 = 256 + 64 + 12 * 20;
    const OUTPUT: i64 = 12 * 20;
    const HIDDEN: i64 = 512;
    let vs = nn::VarStore::new(device);
    let root = vs.root();
    let mut net = nn::seq();
    let mut width = INPUT;
    for layer in 0..3 {
        net = net
            .add(nn::linear(
                &root / format!("l{layer}"),
                width,
                HIDDEN,
                Default::default(),
            ))
            .add(nn::layer_norm(
                &root / format!("ln{layer}"),
                vec![HIDDEN],
                Default::default(),
            ))
            .add_fn(|x| x.relu());
        width = HIDDEN;
    }
    let net = net.add(nn::linear(&root / "out", width, OUTPUT, Default::default()));
    let mut adam = nn::Adam::default().build(&vs, 1e-3)?;
    let x = Tensor::randn([256, INPUT], (Kind::Float, device));
    let y = Tensor::randn([256, OUTPUT], (Kind::Float, device)) * 0.05;
    let loss = |net: &nn::Sequential| (net.forward(&x) - &y).square().mean(Kind::Float);

    let loss_before = loss(&net).double_value(&[]);
    let started = Instant::now();
    for _ in 0..steps {
        adam.backward_step(&loss(&net));
    }
    let elapsed = started.elapsed();
    let loss_after = loss(&net).double_value(&[]);
    Ok(StepTiming {
        steps,
        ms_per_step: elapsed.as_secs_f64() * 1e3 / f64::from(steps.max(1)),
        loss_before,
        loss_after,
    })
}
