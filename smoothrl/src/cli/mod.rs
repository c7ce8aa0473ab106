//! The `smoothrl` subcommands: each takes its parsed arguments, chooses the environment
//! (the simulator's task, or a robot behind an openpi policy server) and calls the library
//! ([`crate::run`], [`crate::serve`], [`crate::export`], [`crate::study`]).

pub mod fleet;
pub mod record;
pub mod study;

use crate::report::Report;
use crate::run::{
    self, EvalPoint, Observer, RunError, RunOptions, TrainingEpisode, load_checkpoint, report_of,
};
use crate::serve::{LearnOptions, ServeOptions};
use anyhow::Context;
use clap::builder::PossibleValue;
use clap::{Args, Subcommand, ValueEnum};
use hil_sim::base_policy::{LatencyModel, TOKEN_DIMS};
use hil_sim::environment::{SimEnvironment, SimulatorSettings, TrainingExecution};
use hil_sim::host_core::{NoOperator, Operator};
use hil_sim::operator::{InterventionChoice, OperatorSettings};
use hil_sim::realtime::world::{PlantPolicy, PlantWatcher, SimWorld, episode_specs};
use hil_sim::tasks::{TaskConfig, TaskKind};
use host_learner::device::DeviceChoice;
use host_learner::learner::diagnostics::CriticDiagnostics;
use host_learner::learner::{Ablation, LearnerConfig, TrainingConditions, ValidConfig};
use host_learner::net_actor::PolicyNet;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// The simulated tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Task {
    /// Toss an object into a bin: release velocity built over a continuous swing.
    Toss,
    /// Bimanual pen capping within 5 mm.
    PenCap,
    /// Open a box: a 1 mm blade into a 2–3 mm seam.
    BoxOpen,
}

impl Task {
    /// The simulator's task.
    pub fn kind(self) -> TaskKind {
        match self {
            Self::Toss => TaskKind::Toss,
            Self::PenCap => TaskKind::PenCap,
            Self::BoxOpen => TaskKind::BoxOpen,
        }
    }
}

/// `smoothrl train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Simulated task.
    #[arg(long, value_enum)]
    pub task: Task,
    /// Seed of the whole run (episodes, evaluation, learner).
    #[arg(long)]
    pub seed: u64,
    /// Cumulative episodes, the base-only seed episodes included.
    #[arg(long, default_value_t = 250)]
    pub episodes: u32,
    /// Evaluation points (cumulative episodes), besides the base policy's at 0.
    #[arg(long, value_delimiter = ',', default_value = "150,200,250")]
    pub eval_at: Vec<u32>,
    /// The run's settings: a TOML file of learner keys and `[operator]` and
    /// `[simulator]` tables (keys left out keep their defaults).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// libtorch device of the trainer: `cpu` or `cuda` (the rollout's actor runs on CPU).
    #[arg(long, default_value_t = DeviceChoice::Cpu)]
    pub device: DeviceChoice,
    /// Continue the run in `--out` from its checkpoint and replay store.
    #[arg(long)]
    pub resume: bool,
    /// Run the updates inline after each episode instead of on the training thread:
    /// slower, but a seed then reproduces the run exactly.
    #[arg(long)]
    pub sync_updates: bool,
    /// CPU threads for the learner: libtorch intra-op threads, and the threads each step
    /// splits the critics over (0: libtorch's default).
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
    /// A named change to the method (each is also a config key).
    #[arg(long, value_enum, default_value = "default")]
    pub ablation: AblationArg,
    /// Output folder [default: runs/<task>-seed<seed>, with `-<ablation>` appended for an
    /// ablation].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Where the base policy comes from.
    #[command(flatten)]
    pub base: BasePolicyArgs,
}

/// The base policy: the simulated one in this process, or a VLA behind an openpi policy
/// server (the same flags in `train`, `eval` and `serve robot`).
#[derive(Debug, Clone, Default, Args)]
#[command(next_help_heading = "Base policy")]
pub struct BasePolicyArgs {
    /// An openpi policy server as the base policy, `ws://HOST:PORT` (such as a pi0.5
    /// server, or `hil-policy-server --task toss`), instead of the simulated one. In
    /// simulation the cameras' picture goes to it as `observation/scene`.
    #[arg(long = "base-policy", value_name = "URL")]
    pub url: Option<String>,
    /// The openpi client's settings with `--base-policy` (a TOML file: the observation
    /// keys and image sizes the server expects, the action mapping, the reply deadline;
    /// its `url` is replaced by `--base-policy`).
    #[arg(long, value_name = "FILE", requires = "url")]
    pub policy_config: Option<PathBuf>,
}

/// `smoothrl eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Simulated task [default with a checkpoint folder: its run's task].
    #[arg(long, value_enum)]
    pub task: Option<Task>,
    /// Seed of the evaluation (the same seed as a training run gives its evaluation set)
    /// [default with a checkpoint folder: its run's seed].
    #[arg(long)]
    pub seed: Option<u64>,
    /// A checkpoint folder (`<run>/checkpoint`) or learner file; without it, the base
    /// policy alone.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Output folder [default: runs/<task>-seed<seed>-eval].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Where the base policy comes from (the checkpoint's actor corrects its chunks).
    #[command(flatten)]
    pub base: BasePolicyArgs,
}

/// `smoothrl replay`.
#[derive(Debug, Subcommand)]
pub enum ReplayCommand {
    /// Check a replay store: SQLite's integrity check, then every episode and transition
    /// (sizes, finite values). Prints `ok` with the counts, or what is wrong.
    Check(ReplayCheckArgs),
}

/// `smoothrl replay check`.
#[derive(Debug, Args)]
pub struct ReplayCheckArgs {
    /// A run folder (its `replay.sqlite`) or a replay store file.
    pub dir: PathBuf,
    /// Run SQLite's full `integrity_check` (indexes too) instead of `quick_check`.
    #[arg(long)]
    pub full: bool,
}

/// Dataset formats of `smoothrl export`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExportFormat {
    /// A LeRobotDataset v3.0 folder (parquet, no videos), one row per control frame.
    Lerobot,
}

/// `smoothrl export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The run folder (its `replay.sqlite` is read, never changed).
    #[arg(long)]
    pub run: PathBuf,
    /// Dataset format.
    #[arg(long, value_enum)]
    pub format: ExportFormat,
    /// The dataset folder to create (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// `robot_type` written into the dataset's `meta/info.json`.
    #[arg(long, default_value = crate::export::lerobot::ROBOT_TYPE)]
    pub robot_type: String,
}

/// `smoothrl serve`: a real-time host session for a controller process.
#[derive(Debug, Subcommand)]
pub enum ServeCommand {
    /// The simulated world: the simulated base policy and plant, for a controller
    /// (`hil-controller`) on vcan or in this process.
    Sim(ServeSimArgs),
    /// A real robot: the base policy behind an openpi server, the state from the
    /// controller's requests, each outcome and reset from the person at the robot.
    Robot(ServeRobotArgs),
}

/// What both kinds of `smoothrl serve` session take.
#[derive(Debug, Clone, Args)]
pub struct SessionArgs {
    /// The task: the simulated world's, or the one the robot does (it labels the replay,
    /// sets the episode length and must be the checkpoint's).
    #[arg(long, value_enum)]
    pub task: Task,
    /// Address to listen on for the controller (`hil-controller --host`).
    #[arg(long, default_value = "127.0.0.1:7878")]
    pub listen: String,
    /// A checkpoint folder (`<run>/checkpoint`) or learner file whose actor is served;
    /// without it, the base policy alone.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Episodes to run [default: one per configuration of the task's evaluation set, 18
    /// for toss; at a robot the person may quit sooner].
    #[arg(long)]
    pub episodes: Option<u32>,
    /// Base seed of the episodes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// End each episode after this many frames at most.
    #[arg(long)]
    pub max_frames: Option<u32>,
    /// Seconds to wait for the controller to connect.
    #[arg(long, default_value_t = 60.0)]
    pub accept_timeout_s: f64,
    /// Learn from the episodes: append their transitions to `--out`'s replay store and
    /// train after each one (base policy alone for the first `seed_episodes`).
    #[arg(long)]
    pub learn: bool,
    /// The run's settings with `--learn`: the same TOML file as `train --config` (keys
    /// left out keep their defaults).
    #[arg(long, value_name = "FILE", requires = "learn")]
    pub config: Option<PathBuf>,
    /// Run folder with `--learn` [default: runs/<task>-serve-seed<seed>].
    #[arg(long, requires = "learn")]
    pub out: Option<PathBuf>,
    /// The link key file (`smoothrl keygen FILE`); without it the link is unauthenticated
    /// and only a loopback address may be used.
    #[arg(long)]
    pub key: Option<PathBuf>,
}

/// `smoothrl serve sim`.
#[derive(Debug, Clone, Args)]
pub struct ServeSimArgs {
    /// What every session takes.
    #[command(flatten)]
    pub session: SessionArgs,
    /// One configuration of the evaluation set (default: all of them in turn).
    #[arg(long)]
    pub configuration: Option<usize>,
    /// Skip the move to each task's start pose before its episode.
    #[arg(long)]
    pub no_reset: bool,
    /// Probability that a base-policy inference overruns the latency budget [default:
    /// 0.02, as measured on S1].
    #[arg(long)]
    pub overrun_probability: Option<f64>,
}

/// `smoothrl serve robot`.
#[derive(Debug, Clone, Args)]
pub struct ServeRobotArgs {
    /// What every session takes.
    #[command(flatten)]
    pub session: SessionArgs,
    /// The base policy (`--base-policy` is required here).
    #[command(flatten)]
    pub base: BasePolicyArgs,
    /// Who labels the episodes and intervenes: `keyboard` (the terminal), `gamepad`
    /// (sticks for interventions, the keyboard for the rest; the keyboard alone without
    /// a gamepad), or `script:FILE` (timed events from a file, for tests and automation).
    #[arg(long, default_value = "keyboard")]
    pub operator: OperatorChoice,
    /// The key and gamepad mapping and the teleoperation source (a TOML file; `smoothrl
    /// serve robot` prints the mapping in use when it starts).
    #[arg(long, value_name = "FILE")]
    pub operator_config: Option<PathBuf>,
}

/// A `serve` session as it runs: a simulated world, or a robot.
#[derive(Debug, Clone)]
pub struct ServeArgs {
    session: SessionArgs,
    world: ServeWorld,
}

#[derive(Debug, Clone)]
enum ServeWorld {
    Sim {
        configuration: Option<usize>,
        no_reset: bool,
        overrun_probability: Option<f64>,
    },
    Robot {
        url: String,
        policy_config: Option<PathBuf>,
        operator: OperatorChoice,
        operator_config: Option<PathBuf>,
    },
}

impl TryFrom<ServeCommand> for ServeArgs {
    type Error = anyhow::Error;

    fn try_from(command: ServeCommand) -> anyhow::Result<Self> {
        Ok(match command {
            ServeCommand::Sim(a) => Self {
                session: a.session,
                world: ServeWorld::Sim {
                    configuration: a.configuration,
                    no_reset: a.no_reset,
                    overrun_probability: a.overrun_probability,
                },
            },
            ServeCommand::Robot(a) => Self {
                session: a.session,
                world: ServeWorld::Robot {
                    url: a.base.url.ok_or_else(|| {
                        anyhow::anyhow!(
                            "serve robot needs --base-policy ws://HOST:PORT: the openpi \
                             server of the robot's base policy"
                        )
                    })?,
                    policy_config: a.base.policy_config,
                    operator: a.operator,
                    operator_config: a.operator_config,
                },
            },
        })
    }
}

/// Who is at the robot in a `serve robot` session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OperatorChoice {
    /// The terminal's keyboard.
    Keyboard,
    /// A gamepad (and the keyboard).
    Gamepad,
    /// A script of timed events (tests and automation).
    Script(PathBuf),
}

impl std::str::FromStr for OperatorChoice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "keyboard" => Ok(Self::Keyboard),
            "gamepad" => Ok(Self::Gamepad),
            _ => match s.strip_prefix("script:") {
                Some(path) if !path.is_empty() => Ok(Self::Script(PathBuf::from(path))),
                _ => Err(format!("`{s}`: one of keyboard, gamepad, script:FILE")),
            },
        }
    }
}

/// `smoothrl policy`.
#[derive(Debug, Subcommand)]
pub enum PolicyCommand {
    /// Connect to an openpi policy server, send requests and print one JSON line:
    /// `{"metadata", "action_shape", "rl_token_dims", "latency_ms": {"p50", "p99"}}`. On a
    /// server error, prints the server's text and exits non-zero.
    Probe(ProbeArgs),
}

/// `smoothrl policy probe`.
#[derive(Debug, Args)]
pub struct ProbeArgs {
    /// The server, `ws://HOST:PORT`.
    #[arg(long)]
    pub url: String,
    /// Requests to send.
    #[arg(long, default_value_t = 5)]
    pub requests: usize,
    /// A request of your own (JSON; numpy arrays as `{"__ndarray__": true, "dtype": "<f4",
    /// "shape": [..], "data": [..]}`) instead of the zero-filled one the client
    /// configuration's mapping builds.
    #[arg(long)]
    pub request: Option<PathBuf>,
    /// The openpi client's settings, as `--policy-config` of `train` (a TOML file; its
    /// `url` is replaced by `--url`).
    #[arg(long, value_name = "FILE")]
    pub policy_config: Option<PathBuf>,
    /// Seconds to wait for each reply (the probe measures, so it waits past the latency
    /// budget).
    #[arg(long, default_value_t = 10.0)]
    pub timeout_s: f64,
}

/// `smoothrl keygen`.
#[derive(Debug, Args)]
pub struct KeygenArgs {
    /// The key file to create (mode 0600; an existing file is never overwritten).
    pub file: PathBuf,
}

/// `smoothrl keygen FILE`: a new random link key for `serve --key` and `hil-controller
/// --key`.
pub fn keygen(args: &KeygenArgs) -> anyhow::Result<()> {
    hil_sim::host_core::session::write_new_key(&args.file)?;
    println!(
        "smoothrl keygen: wrote a new link key to {} (mode 0600); give the same file to \
         the controller",
        args.file.display()
    );
    Ok(())
}

fn task_name(task: Task) -> &'static str {
    task.kind().name()
}

/// Progress on a terminal (a bar), or a plain line every [`RECENT`] episodes or
/// [`LINE_EVERY`] elsewhere (a log, CI).
struct Progress {
    bar: Option<ProgressBar>,
    /// The last [`RECENT`] training episodes.
    recent: std::collections::VecDeque<TrainingEpisode>,
    /// When a plain line last went out (off a terminal).
    last_line: std::time::Instant,
    /// When the trainer's first update was seen, and the episode then: the ETA is taken
    /// from the pace since (seed episodes run far faster than online ones).
    training_since: Option<(std::time::Instant, u32)>,
    total: u32,
}

/// Training episodes the running rates are taken over.
const RECENT: usize = 10;
/// Off a terminal, a progress line goes out every [`RECENT`] episodes and after the last,
/// or once this long has passed since the last line, whatever the run is doing.
const LINE_EVERY: Duration = Duration::from_secs(30);

impl Progress {
    fn new() -> Self {
        let bar = std::io::stdout().is_terminal().then(|| {
            let bar = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stdout());
            if let Ok(style) = ProgressStyle::with_template(
                "{prefix:>10} [{bar:30}] {pos}/{len} {msg} ({elapsed_precise}, eta {eta})",
            ) {
                bar.set_style(style.progress_chars("=> "));
            }
            bar
        });
        Self {
            bar,
            recent: std::collections::VecDeque::with_capacity(RECENT),
            last_line: std::time::Instant::now(),
            training_since: None,
            total: 0,
        }
    }

    /// Success and intervention counts over the recent training episodes.
    fn recent_rates(&self) -> String {
        let n = self.recent.len();
        let wins = self.recent.iter().filter(|e| e.success).count();
        let helped = self.recent.iter().filter(|e| e.intervened).count();
        format!("last {n}: success {wins}/{n}, operator in {helped}/{n}")
    }

    /// The time left at the pace since training began, evaluations included; none while
    /// the seed episodes run.
    fn eta(&self, index: u32) -> String {
        let Some((since, first)) = self.training_since else {
            return "eta after the seed episodes".to_owned();
        };
        let done = index.saturating_sub(first);
        if done == 0 || index >= self.total {
            return "eta -".to_owned();
        }
        let left = since.elapsed().as_secs_f64() / f64::from(done) * f64::from(self.total - index);
        format!(
            "eta {}",
            indicatif::HumanDuration(Duration::from_secs_f64(left))
        )
    }

    fn line(&self, text: &str) {
        match &self.bar {
            Some(bar) => bar.println(text),
            None => println!("{text}"),
        }
    }

    fn done(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

impl Observer for Progress {
    fn start(&mut self, done: u32, total: u32) {
        self.total = total;
        if let Some(bar) = &self.bar {
            bar.set_prefix("episodes");
            bar.set_length(u64::from(total));
            bar.set_position(u64::from(done));
        }
    }

    fn episode(
        &mut self,
        index: u32,
        how: Option<TrainingEpisode>,
        counters: host_learner::learner::Counters,
    ) {
        if self.training_since.is_none() && counters.critic_steps > 0 {
            self.training_since = Some((std::time::Instant::now(), index));
        }
        if let Some(how) = how {
            if self.recent.len() == RECENT {
                self.recent.pop_front();
            }
            self.recent.push_back(how);
        }
        match &self.bar {
            Some(bar) => {
                bar.set_prefix("episodes");
                bar.set_position(u64::from(index));
                bar.set_message(format!(
                    "{}; {}",
                    self.recent_rates(),
                    fmt_counters(counters)
                ));
            }
            None => {
                if (index as usize).is_multiple_of(RECENT)
                    || index == self.total
                    || self.last_line.elapsed() >= LINE_EVERY
                {
                    println!(
                        "episode {index}/{}: {}; {}; {}",
                        self.total,
                        self.recent_rates(),
                        fmt_counters(counters),
                        self.eta(index)
                    );
                    self.last_line = std::time::Instant::now();
                }
            }
        }
    }

    fn waiting(&mut self, after: u32, waited: Duration, counters: host_learner::learner::Counters) {
        let text = format!(
            "waiting {} for the trainer after episode {after} ({} so far)",
            indicatif::HumanDuration(waited),
            fmt_counters(counters)
        );
        match &self.bar {
            Some(bar) => bar.set_message(text),
            None => {
                if self.last_line.elapsed() >= LINE_EVERY {
                    println!("{text}");
                    self.last_line = std::time::Instant::now();
                }
            }
        }
    }

    fn evaluating(&mut self, episodes: u32, done: usize, total: usize) {
        match &self.bar {
            Some(bar) => bar.set_message(format!("evaluating @{episodes}: {done}/{total}")),
            None => {
                if self.last_line.elapsed() >= LINE_EVERY {
                    println!("evaluating after {episodes} episodes: {done}/{total} episodes run");
                    self.last_line = std::time::Instant::now();
                }
            }
        }
    }

    fn evaluated(&mut self, p: &EvalPoint) {
        let label = if p.episodes == 0 {
            "base".to_owned()
        } else {
            format!("{} episodes", p.episodes)
        };
        let interval = crate::study::wilson(p.successes, p.trials);
        self.line(&format!(
            "eval {label}: {}/{} success ({:.1} % [{:.1}, {:.1}] Wilson 95 %)",
            p.successes,
            p.trials,
            100.0 * f64::from(p.successes) / f64::from(p.trials.max(1)),
            100.0 * interval.lo,
            100.0 * interval.hi
        ));
    }

    fn diagnosed(&mut self, episodes: u32, critic: &CriticDiagnostics) {
        self.line(&format!(
            "critic at {episodes} episodes: {}",
            critic.summary()
        ));
    }
}

fn fmt_counters(c: host_learner::learner::Counters) -> String {
    format!("critic {} actor {}", c.critic_steps, c.actor_steps)
}

fn set_threads(threads: i32) {
    if threads > 0 {
        tch::set_num_threads(threads);
    }
}

/// Checks that `dir` can be created and written, with a clear error.
fn writable_out(dir: &Path) -> Result<(), RunError> {
    let io = |source| RunError::OutDir {
        path: dir.to_owned(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    let probe = dir.join(".smoothrl-probe");
    std::fs::write(&probe, b"").map_err(io)?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

/// `smoothrl train`: a full run; the report lands in `--out`.
pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    set_threads(args.threads);
    let device = args.device.resolve()?;
    let (config, episodes) = configured_run(args.config.as_deref(), args.seed, args.ablation)?;
    let SimulatedEpisodes {
        operator,
        simulator,
    } = episodes;
    let out = args.out.clone().unwrap_or_else(|| {
        let suffix = match args.ablation.0 {
            Ablation::Default => String::new(),
            a => format!("-{}", a.name()),
        };
        PathBuf::from(format!(
            "runs/{}-seed{}{suffix}",
            task_name(args.task),
            args.seed
        ))
    });
    let mut eval_at = args.eval_at.clone();
    eval_at.sort_unstable();
    eval_at.dedup();
    let options = RunOptions {
        episodes: args.episodes,
        eval_at,
        config,
        device,
        out: out.clone(),
        resume: args.resume,
        sync_updates: args.sync_updates,
        wait_tick: run::WAIT_TICK,
    };
    run::validate(&options)?;
    writable_out(&out)?;
    println!(
        "smoothrl train: task {}, seed {}, ablation {}, {} episodes, evaluation at 0,{}, \
         device {}, {} -> {}",
        task_name(args.task),
        args.seed,
        args.ablation.name(),
        args.episodes,
        options
            .eval_at
            .iter()
            .map(u32::to_string)
            .collect::<Vec<_>>()
            .join(","),
        args.device,
        if args.sync_updates {
            "inline updates"
        } else {
            "concurrent rollout and training"
        },
        out.display()
    );
    let mut env = RunEnvironment::new(
        simulator.environment(args.task.kind()),
        args.base.url.as_deref(),
        args.base.policy_config.as_deref(),
    )?;
    let mut sim_operator = operator.operator(args.task.kind());
    let operator: &mut dyn Operator = match sim_operator.as_mut() {
        Some(op) => op,
        None => &mut NoOperator,
    };
    let mut progress = Progress::new();
    let summary = run::train(&options, env.get(), operator, &mut progress);
    progress.done();
    env.print_policy_counters();
    let summary = summary?;
    println!("{}", summary.report.table());
    let wall = summary.wall.as_secs_f64();
    let compute = summary.learner_compute.as_secs_f64();
    println!(
        "{} critic iterations, {} actor steps; wall time {wall:.1} s, of which learner \
         updates {compute:.1} s (wall / updates {:.2}); report in {}",
        summary.counters.critic_steps,
        summary.counters.actor_steps,
        if compute > 0.0 {
            wall / compute
        } else {
            f64::NAN
        },
        out.join("report.json").display()
    );
    Ok(())
}

/// `smoothrl serve sim|robot`: the actor (or the base policy) for a real-time controller
/// over TCP, in the simulated world or at a real robot.
pub fn serve(command: ServeCommand) -> anyhow::Result<()> {
    let args = ServeArgs::try_from(command)?;
    let session = &args.session;
    set_threads(1);
    let kind = session.task.kind();
    let accept_timeout = Duration::try_from_secs_f64(session.accept_timeout_s).map_err(|_| {
        anyhow::anyhow!(
            "--accept-timeout-s {}: not a duration",
            session.accept_timeout_s
        )
    })?;
    let run_config = match &session.config {
        Some(path) => load_run_config(path)?,
        None => RunConfig::default(),
    };
    let learn = if session.learn {
        let mut config = run_config.learner.clone();
        config.seed = session.seed;
        let config = config
            .validate()
            .with_context(|| config_source(&session.config))?;
        let out = session.out.clone().unwrap_or_else(|| {
            PathBuf::from(format!("runs/{}-serve-seed{}", kind.name(), session.seed))
        });
        Some(LearnOptions { out, config })
    } else {
        None
    };
    let key = hil_sim::host_core::session::key_or_public(session.key.as_deref())
        .map_err(|e| anyhow::anyhow!("--key: {e}"))?;
    let (episodes, specs) = match &args.world {
        ServeWorld::Sim {
            configuration,
            no_reset,
            ..
        } => {
            let tasks = TaskConfig::selection(kind, *configuration).map_err(|size| {
                anyhow::anyhow!(
                    "--configuration {}: {} has configurations 0..{size}",
                    configuration.unwrap_or_default(),
                    kind.name()
                )
            })?;
            let episodes = session.episodes.unwrap_or(match configuration {
                Some(_) => 1,
                None => kind.eval_size() as u32,
            });
            let specs = episode_specs(
                &tasks,
                episodes,
                session.seed,
                session.max_frames,
                !no_reset,
            );
            (episodes, specs)
        }
        ServeWorld::Robot { .. } => {
            let episodes = session.episodes.unwrap_or(kind.eval_size() as u32);
            let specs = robot_episode_specs(
                kind,
                episodes,
                session.seed,
                session.max_frames,
                session.learn,
            );
            (episodes, specs)
        }
    };
    let options = ServeOptions {
        learn,
        listen: session.listen.clone(),
        loop_config: hil_sim::protocol::s1::LOOP,
        task: kind.name().to_owned(),
        token_dims: TOKEN_DIMS,
        episodes: specs,
        accept_timeout,
        key,
        checkpoint: session.checkpoint.clone(),
    };
    let banner = format!(
        "smoothrl serve: task {}, {} episodes, {}{}",
        kind.name(),
        episodes,
        match &session.checkpoint {
            Some(p) => format!("actor of {}", p.display()),
            None => "base policy alone".to_owned(),
        },
        match &options.learn {
            Some(l) => format!(", learning into {}", l.out.display()),
            None => String::new(),
        }
    );
    match &args.world {
        ServeWorld::Robot {
            url,
            policy_config,
            operator,
            operator_config,
        } => serve_robot(
            (operator, operator_config.as_deref()),
            (url, policy_config.as_deref()),
            &options,
            &banner,
        ),
        ServeWorld::Sim {
            overrun_probability,
            ..
        } => {
            let mut latency = LatencyModel::S1;
            if let Some(p) = *overrun_probability {
                if !(0.0..=1.0).contains(&p) {
                    anyhow::bail!("--overrun-probability {p}: must be in [0, 1]");
                }
                latency.overrun_probability = p;
            }
            println!("{banner}");
            // The simulated world: its plant behind the policy's cameras and the watcher's
            // eyes.
            let world = SimWorld::new(kind);
            let mut policy = PlantPolicy::new(world.clone())
                .with_latency(latency)
                .with_faults(run_config.episodes.simulator.base_policy.faults(kind));
            let mut watcher = PlantWatcher::new(world);
            let report =
                crate::serve::serve(&options, &mut policy, &mut watcher, &AtomicBool::new(false))?;
            print!("{report}");
            Ok(())
        }
    }
}

/// A real robot's episodes: numbered from 1, seeds `seed + e`, the task's episode length
/// (or `max_frames`), no reset move (the person resets the scene).
fn robot_episode_specs(
    kind: TaskKind,
    episodes: u32,
    seed: u64,
    max_frames: Option<u32>,
    learn: bool,
) -> Vec<hil_sim::host_core::session::EpisodeSpec> {
    use hil_sim::host_core::{EpisodeInfo, EpisodePhase, Reset};
    let length = kind.episode_frames();
    (0..episodes)
        .map(|e| hil_sim::host_core::session::EpisodeSpec {
            info: EpisodeInfo {
                episode: e + 1,
                configuration: 0,
                seed: seed.wrapping_add(u64::from(e)),
                phase: if learn {
                    EpisodePhase::Online
                } else {
                    EpisodePhase::Evaluation
                },
                reset: Reset::Varied,
            },
            max_frames: max_frames.map_or(length, |m| m.min(length)),
            start_pose: None,
        })
        .collect()
}

/// The person at the robot that `--operator` names, with `--operator-config`'s mapping.
fn human_operator(
    (choice, mapping): (&OperatorChoice, Option<&Path>),
) -> anyhow::Result<host_operator::HumanOperator> {
    let config = match mapping {
        Some(path) => {
            let text = hil_sim::host_core::config_file::read_config(path)
                .with_context(|| format!("reading {}", path.display()))?;
            host_operator::OperatorConfig::from_toml_str(&text)
                .with_context(|| format!("{}", path.display()))?
        }
        None => host_operator::OperatorConfig::default(),
    };
    let keys = config.key_help();
    let pad = config.gamepad_help();
    let teleop = config.teleop_help();
    let operator = match choice {
        OperatorChoice::Keyboard => {
            let op = host_operator::keyboard_operator(config).context("--operator keyboard")?;
            println!("{keys}");
            op
        }
        OperatorChoice::Gamepad => {
            let (op, found) =
                host_operator::gamepad_operator(config).context("--operator gamepad")?;
            println!("{keys}");
            match found {
                Ok(name) => println!("operator: gamepad {name}\n{pad}"),
                Err(e) => println!("operator: no gamepad ({e}); the keyboard alone"),
            }
            op
        }
        OperatorChoice::Script(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let op = host_operator::script_operator(config, &text)
                .with_context(|| format!("--operator script:{}", path.display()))?;
            println!(
                "operator: script {} (keys as at a terminal)\n{keys}",
                path.display()
            );
            op
        }
    };
    println!("{teleop}");
    Ok(operator)
}

/// `smoothrl serve robot`: a real robot's session. The base policy is the openpi server,
/// the state comes from the controller's requests, the outcomes and resets from the person
/// at the robot.
fn serve_robot(
    operator: (&OperatorChoice, Option<&Path>),
    (url, policy_config): (&str, Option<&Path>),
    options: &ServeOptions,
    banner: &str,
) -> anyhow::Result<()> {
    // The person first: without a terminal the session fails here, before anything
    // connects.
    let mut operator = human_operator(operator)?;
    println!("{banner}; a real robot, outcomes from the operator");
    let mut policy = openpi_policy(url, policy_config)?;
    let report = crate::serve::serve(options, &mut policy, &mut operator, &AtomicBool::new(false));
    if let Some(line) = operator.teleop_report() {
        println!("{line}");
    }
    drop(operator);
    print_policy_counters(&policy);
    let report = report?;
    print!("{report}");
    Ok(())
}

/// The one line of what the base policy server did.
fn print_policy_counters(policy: &openpi::OpenpiPolicy) {
    let c = policy.counters();
    println!(
        "base policy server: {} requests, {} used, {} late, {} server errors, {} unusable \
         replies, {} connection losses",
        c.requests,
        c.ok,
        c.late,
        c.server_errors,
        c.missing_actions
            + c.not_arrays
            + c.wrong_dtype
            + c.wrong_shape
            + c.non_finite
            + c.malformed
            + c.too_large,
        c.connection_losses
    );
}

/// `smoothrl replay check`: what is wrong with a replay store, or `ok` with its counts.
pub fn replay(command: &ReplayCommand) -> anyhow::Result<()> {
    let ReplayCommand::Check(args) = command;
    let file = if args.dir.is_dir() {
        run::replay_path(&args.dir)
    } else {
        args.dir.clone()
    };
    let check = host_learner::learner::check_store(&file, args.full)?;
    let counts = format!(
        "{} complete episodes ({} incomplete, discarded by the next writer), {} transitions \
         ({} trainable)",
        check.complete_episodes, check.incomplete_episodes, check.transitions, check.trainable
    );
    if check.problems.is_empty() {
        println!("{}: ok: {counts}", file.display());
        return Ok(());
    }
    for problem in &check.problems {
        println!("{}: {problem}", file.display());
    }
    anyhow::bail!(
        "replay store {}: {} problem(s); {counts}",
        file.display(),
        check.problems.len()
    )
}

/// `smoothrl export --format lerobot`: the run's replay store as a LeRobotDataset v3.0
/// folder. Prints progress on stderr (every 10 % of the episodes), then the episodes left
/// out with their reasons and a summary line.
pub fn export(args: &ExportArgs) -> anyhow::Result<()> {
    use crate::export::lerobot;
    let ExportFormat::Lerobot = args.format;
    let options = lerobot::ExportOptions {
        robot_type: args.robot_type.clone(),
        ..lerobot::ExportOptions::default()
    };
    let mut shown = 0u64;
    let summary = lerobot::export(&args.run, &args.out, &options, &mut |p| {
        let tenth = p.done.saturating_mul(10) / p.total.max(1);
        if tenth > shown || p.done == p.total {
            shown = tenth;
            eprintln!(
                "export: {}/{} episodes, {} frames",
                p.done, p.total, p.frames
            );
        }
    })?;
    println!("{summary}");
    Ok(())
}

/// Refuses to write an evaluation's report into a folder holding a training run (its
/// replay store or checkpoint), whose `report.json` it would overwrite.
fn not_a_run_folder(out: &Path) -> anyhow::Result<()> {
    if run::replay_path(out).exists() || run::checkpoint_dir(out).exists() {
        anyhow::bail!(
            "--out {} holds a training run; eval does not write over its report: choose \
             another --out",
            out.display()
        );
    }
    Ok(())
}

/// `smoothrl eval`: the evaluation set once, base policy alone or a checkpoint's actor.
///
/// The report's point is the checkpoint's cumulative episodes: from the run's manifest,
/// or for a bare learner file from its counters (training starts at the
/// `seed_episodes`-th episode), and at least 1, since 0 labels the base policy alone.
pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    set_threads(1);
    let loaded = match &args.checkpoint {
        Some(path) => Some(load_checkpoint(path, tch::Device::Cpu)?),
        None => None,
    };
    // What a checkpoint folder's manifest records fills in what is not given.
    let recorded = |what: &str| match &args.checkpoint {
        Some(path) => anyhow::anyhow!(
            "--{what} is needed: {} is a bare learner file, which does not record its run's {what}",
            path.display()
        ),
        None => anyhow::anyhow!("--{what} is needed to evaluate the base policy"),
    };
    let task = match (args.task, loaded.as_ref().and_then(|l| l.task.as_deref())) {
        (Some(task), Some(recorded)) if recorded != task_name(task) => anyhow::bail!(
            "{} is a checkpoint of task {recorded}, not of --task {}",
            args.checkpoint
                .as_deref()
                .unwrap_or(Path::new(""))
                .display(),
            task_name(task)
        ),
        (Some(task), _) => task,
        (None, Some(recorded)) => Task::from_str(recorded, false)
            .map_err(|_| anyhow::anyhow!("the checkpoint's run is of unknown task {recorded:?}"))?,
        (None, None) => return Err(recorded("task")),
    };
    let seed = args
        .seed
        .or_else(|| loaded.as_ref().and_then(|l| l.seed))
        .ok_or_else(|| recorded("seed"))?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}-seed{seed}-eval", task_name(task))));
    not_a_run_folder(&out)?;
    let (net, episodes) = match loaded {
        Some(loaded) => {
            let episodes = loaded.trained_through.unwrap_or_else(|| {
                let c = loaded.learner.counters();
                let seed = u64::from(loaded.learner.config().seed_episodes);
                let cumulative = (c.episodes + seed).saturating_sub(1).max(1);
                u32::try_from(cumulative).unwrap_or(u32::MAX)
            });
            (
                Some(Rc::new(PolicyNet::of_learner(&loaded.learner)?)),
                episodes,
            )
        }
        None => (None, 0),
    };
    writable_out(&out)?;
    let mut env = RunEnvironment::new(
        SimEnvironment::new(task.kind()),
        args.base.url.as_deref(),
        args.base.policy_config.as_deref(),
    )?;
    let mut progress = Progress::new();
    progress.start(0, 0);
    let point = run::evaluate(env.get(), seed, episodes, net.as_ref(), &mut progress);
    progress.done();
    env.print_policy_counters();
    let point = point?;
    progress.evaluated(&point);
    let report: Report = report_of(task.kind().name(), seed, &[point], &[]);
    report
        .write(&out)
        .with_context(|| format!("writing the report into {}", out.display()))?;
    println!("{}", report.table());
    Ok(())
}

/// `smoothrl report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// A run folder (its `report.json`).
    pub run: PathBuf,
}

/// `smoothrl report`: a finished run's table, and its `report.csv` and
/// `learning_curve.png` drawn again from its `report.json` (by this version's code; the
/// JSON itself is not rewritten).
pub fn report(args: &ReportArgs) -> anyhow::Result<()> {
    let report = crate::report::Report::read(&args.run.join("report.json"))?;
    let files = report.write_views(&args.run)?;
    println!("{}", report.table());
    println!("drew {} and {}", files.csv.display(), files.plot.display());
    Ok(())
}

/// `smoothrl diagnose`.
#[derive(Debug, Args)]
pub struct DiagnoseArgs {
    /// A run folder (its `checkpoint/` and `replay.sqlite`).
    pub run: PathBuf,
    /// The run's configuration file, for its simulator settings (the simulated base
    /// policy's faults); without it the calibrated simulator, as `smoothrl eval` uses.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the measurements as JSON instead of the summary.
    #[arg(long)]
    pub json: bool,
}

/// A run folder's checkpoint folder, its manifest, and its run's simulated task.
pub fn run_checkpoint(run: &Path) -> anyhow::Result<(PathBuf, run::RunState, TaskKind)> {
    let ckpt = run::checkpoint_dir(run);
    let state = run::read_run_state(&ckpt)?;
    let kind = TaskKind::ALL
        .into_iter()
        .find(|k| k.name() == state.task)
        .with_context(|| format!("{}: unknown task {:?}", ckpt.display(), state.task))?;
    Ok((ckpt, state, kind))
}

/// `smoothrl diagnose`: what a run's checkpoint's critic knows, measured as the run does
/// at its evaluation points (`run::diagnostics`): the checkpoint's actor is evaluated on
/// the run seed's evaluation sets, and the replay's recent episodes are read.
pub fn diagnose(args: &DiagnoseArgs) -> anyhow::Result<()> {
    set_threads(2);
    let (ckpt, state, kind) = run_checkpoint(&args.run)?;
    let simulator = match &args.config {
        Some(path) => load_run_config(path)?.episodes.simulator,
        None => SimulatorSettings::default(),
    };
    let learner = load_checkpoint(&ckpt, tch::Device::Cpu)?.learner;
    let net = Rc::new(PolicyNet::of_learner(&learner)?);
    let mut env = simulator.environment(kind);
    let mut progress = Progress::new();
    progress.start(0, 0);
    let evaluated = run::evaluate_logged(
        &mut env,
        state.seed,
        state.trained_through,
        Some(&net),
        &mut progress,
    );
    progress.done();
    let (point, logs) = evaluated?;
    if !args.json {
        progress.evaluated(&point);
    }
    // Read-only, as the exports read: a measurement writes nothing, and a store of an
    // earlier format (no checksums) is still read.
    let replay = host_learner::learner::ReplayStore::open_read_only(&run::replay_path(&args.run))?;
    let critic = crate::report::CheckpointDiagnostics {
        episodes: state.trained_through,
        critic: run::diagnostics::diagnose(&learner, &logs, &replay)?,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&critic)?);
    } else {
        println!(
            "critic at {} episodes: {}",
            critic.episodes,
            critic.critic.summary()
        );
    }
    Ok(())
}

/// A run's configuration as written: the learner's keys and the simulated episodes'.
/// Nothing in it is checked yet: ablations and the run's seed change it first.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunConfig {
    /// Learner hyper-parameters (top-level keys).
    pub learner: LearnerConfig,
    /// How the simulated training episodes run.
    pub episodes: SimulatedEpisodes,
}

/// How the simulator runs the training episodes: who intervenes and whether the robot
/// pauses at chunk boundaries. The ablations that change them reach them as
/// [`TrainingConditions`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimulatedEpisodes {
    /// The simulated operator (`[operator]`).
    pub operator: OperatorSettings,
    /// The simulator (`[simulator]`).
    pub simulator: SimulatorSettings,
}

impl TrainingConditions for SimulatedEpisodes {
    fn synchronous_training(&mut self) {
        self.simulator.training_execution = TrainingExecution::Synchronous;
    }

    fn no_operator(&mut self) {
        self.operator.intervention = InterventionChoice::None;
    }
}

/// An [`Ablation`] on the command line (`--ablation NAME`): its names and one-line
/// summaries are [`Ablation::name`] and [`Ablation::summary`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AblationArg(pub Ablation);

impl AblationArg {
    /// Its name on the command line.
    pub fn name(self) -> &'static str {
        self.0.name()
    }
}

impl ValueEnum for AblationArg {
    fn value_variants<'a>() -> &'a [Self] {
        const ALL: [AblationArg; Ablation::ALL.len()] = {
            let mut all = [AblationArg(Ablation::Default); Ablation::ALL.len()];
            let mut i = 0;
            while i < all.len() {
                all[i] = AblationArg(Ablation::ALL[i]);
                i += 1;
            }
            all
        };
        &ALL
    }

    fn to_possible_value(&self) -> Option<PossibleValue> {
        Some(PossibleValue::new(self.0.name()).help(self.0.summary()))
    }
}

/// A run's checked configuration and simulated episodes: the file's keys (or the
/// defaults), then the run's seed and the ablation, which change the keys as written; then
/// they are checked, once.
fn configured_run(
    file: Option<&Path>,
    seed: u64,
    ablation: AblationArg,
) -> anyhow::Result<(ValidConfig, SimulatedEpisodes)> {
    let RunConfig {
        learner: mut config,
        mut episodes,
    } = match file {
        Some(path) => load_run_config(path)?,
        None => RunConfig::default(),
    };
    config.seed = seed;
    ablation.0.apply(&mut config, &mut episodes);
    let config = config
        .validate()
        .with_context(|| config_source(&file.map(Path::to_owned)))?;
    episodes.operator.validate()?;
    Ok((config, episodes))
}

/// Where a run's configuration came from, for its errors.
fn config_source(path: &Option<PathBuf>) -> String {
    match path {
        Some(path) => format!("{}", path.display()),
        None => "the default configuration".to_owned(),
    }
}

/// Reads a run's TOML file: learner keys at the top level, the simulated operator's in an
/// `[operator]` table and the simulator's in a `[simulator]` table (all optional; unknown
/// keys are an error). The values are checked once the run's ablation and seed are in
/// ([`LearnerConfig::validate`], `OperatorSettings::validate`).
pub fn load_run_config(path: &Path) -> anyhow::Result<RunConfig> {
    let text = hil_sim::host_core::config_file::read_config(path)
        .with_context(|| format!("reading {}", path.display()))?;
    let mut table: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let simulator: SimulatorSettings = match table.remove("simulator") {
        Some(value) => value
            .try_into()
            .with_context(|| format!("{}: [simulator]", path.display()))?,
        None => SimulatorSettings::default(),
    };
    simulator
        .validate()
        .with_context(|| format!("{}: [simulator]", path.display()))?;
    let operator = match table.remove("operator") {
        Some(value) => value
            .try_into()
            .with_context(|| format!("{}: [operator]", path.display()))?,
        None => OperatorSettings::default(),
    };
    let learner = LearnerConfig::from_toml_str(&toml::to_string(&table)?)
        .with_context(|| format!("{}", path.display()))?;
    Ok(RunConfig {
        learner,
        episodes: SimulatedEpisodes {
            operator,
            simulator,
        },
    })
}

/// The simulated task with its base policy behind the openpi server at `url`
/// ([`openpi_policy`]).
/// The simulator a `train` or `eval` runs on: its own simulated base policy in process,
/// or, with `--base-policy`, an openpi policy server's.
enum RunEnvironment {
    InProcess(SimEnvironment),
    Served(Box<hil_sim::policy_server::ServedEnvironment>),
}

impl RunEnvironment {
    /// `env` with the base policy at `base_policy` (and `config`'s mapping) if given.
    fn new(
        env: SimEnvironment,
        base_policy: Option<&str>,
        config: Option<&Path>,
    ) -> anyhow::Result<Self> {
        Ok(match base_policy {
            Some(url) => {
                let policy = openpi_policy(url, config)?;
                Self::Served(Box::new(hil_sim::policy_server::ServedEnvironment::new(
                    env, policy,
                )))
            }
            None => Self::InProcess(env),
        })
    }

    fn get(&mut self) -> &mut dyn hil_sim::host_core::Environment {
        match self {
            Self::InProcess(env) => env,
            Self::Served(env) => env.as_mut(),
        }
    }

    /// The policy server's counters, if there is one.
    fn print_policy_counters(&self) {
        if let Self::Served(env) = self {
            print_policy_counters(env.policy());
        }
    }
}

/// The openpi client of the server at `url` with `config`'s mapping: probes the server
/// once and says what it serves, the RL token's width included. Every inference's token
/// is fitted to the learner's `TOKEN_DIMS` (zeros where the server sends fewer values,
/// the first `TOKEN_DIMS` where it sends more; all zeros without a token).
fn openpi_policy(url: &str, config: Option<&Path>) -> anyhow::Result<openpi::OpenpiPolicy> {
    let mut config = client_config(config)?;
    config.url = url.to_owned();
    config.validate()?;
    let report = openpi::probe::probe(&config, 1, None, Duration::from_secs(10))
        .with_context(|| format!("--base-policy {url}"))?;
    let token = match report.rl_token_dims {
        0 => format!(
            "no RL token (`{}`): token dims 0, the actor and critic get zeros in its place",
            config.reply.token_key
        ),
        k if k == TOKEN_DIMS => format!("an RL token of {k} dims"),
        k if k < TOKEN_DIMS => {
            format!("an RL token of {k} dims (the learner's {TOKEN_DIMS}: these, then zeros)")
        }
        k => {
            format!("an RL token of {k} dims (the learner's {TOKEN_DIMS}: the first {TOKEN_DIMS})")
        }
    };
    println!(
        "base policy: openpi server {url}, metadata {}, actions {:?}, {token}; deadline {} ms",
        report.metadata, report.action_shape, config.deadline_ms
    );
    // The learner's networks take TOKEN_DIMS values; what the server sends is fitted to
    // them at this boundary.
    Ok(openpi::OpenpiPolicy::new(config)?.with_token_width(TOKEN_DIMS))
}

/// The openpi client configuration: `path`'s TOML, or the S1 default.
fn client_config(path: Option<&Path>) -> anyhow::Result<openpi::ClientConfig> {
    match path {
        Some(path) => {
            let text = hil_sim::host_core::config_file::read_config(path)
                .with_context(|| format!("reading {}", path.display()))?;
            openpi::ClientConfig::from_toml_str(&text)
                .with_context(|| format!("{}", path.display()))
        }
        None => Ok(openpi::ClientConfig::default()),
    }
}

/// `smoothrl policy ...`.
pub fn policy(command: &PolicyCommand) -> anyhow::Result<()> {
    let PolicyCommand::Probe(args) = command;
    let mut config = client_config(args.policy_config.as_deref())?;
    config.url = args.url.clone();
    config.validate()?;
    let timeout = Duration::try_from_secs_f64(args.timeout_s)
        .map_err(|_| anyhow::anyhow!("--timeout-s {}: not a duration", args.timeout_s))?;
    let request = match &args.request {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            let json: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("parsing {}", path.display()))?;
            let value = openpi::probe::from_json(&json)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            Some(value)
        }
        None => None,
    };
    match openpi::probe::probe(&config, args.requests, request.as_ref(), timeout) {
        Ok(report) => {
            println!("{}", report.to_json_line());
            Ok(())
        }
        Err(openpi::OpenpiError::Server { text }) => {
            println!("{text}");
            anyhow::bail!("the policy server at {} failed (its text above)", args.url)
        }
        Err(e) => Err(anyhow::anyhow!("probing {}: {e}", args.url)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_eta_waits_for_training_and_then_counts_from_its_pace() {
        let mut progress = Progress::new();
        progress.start(0, 100);
        let idle = host_learner::learner::Counters::default();
        let how = Some(TrainingEpisode {
            success: true,
            intervened: false,
        });
        progress.episode(10, how, idle);
        // Seed episodes run far faster than online ones: no estimate from their pace.
        assert_eq!(progress.eta(10), "eta after the seed episodes");
        let training = host_learner::learner::Counters {
            critic_steps: 5,
            ..idle
        };
        progress.episode(51, how, training);
        assert_eq!(progress.training_since.map(|t| t.1), Some(51));
        std::thread::sleep(Duration::from_millis(20));
        let eta = progress.eta(52);
        assert!(eta.starts_with("eta ") && eta != "eta -", "{eta}");
        assert_eq!(progress.eta(100), "eta -");
        assert_eq!(
            progress.recent_rates(),
            "last 2: success 2/2, operator in 0/2"
        );
    }

    #[test]
    fn each_ablation_is_its_name_and_the_episode_ones_change_only_their_key() {
        let base = SimulatedEpisodes::default();
        for ablation in AblationArg::value_variants() {
            let parsed = AblationArg::from_str(ablation.name(), false).expect("its own name");
            assert_eq!(parsed, *ablation);
            let (mut config, mut episodes) = (LearnerConfig::default(), base.clone());
            ablation.0.apply(&mut config, &mut episodes);
            let mut expected = base.clone();
            match ablation.0 {
                Ablation::Sync => {
                    expected.simulator.training_execution = TrainingExecution::Synchronous
                }
                Ablation::NoOperator => expected.operator.intervention = InterventionChoice::None,
                _ => {}
            }
            assert_eq!(episodes, expected, "{}", ablation.name());
            let unchanged = episodes == base && config == LearnerConfig::default();
            assert_eq!(
                unchanged,
                ablation.0 == Ablation::Default,
                "{}",
                ablation.name()
            );
        }
        assert_eq!(AblationArg::value_variants().len(), Ablation::ALL.len());
    }
}
