//! `smoothrl study`: every (task, seed, condition) as its own training run, `--jobs` at a
//! time, then the pooled table and plots ([`crate::study`]).
//!
//! Each run is a child `smoothrl train` process writing `<out>/<task>/<condition>/seed<N>`
//! and its log `train.log` there. A run whose report holds every evaluation point is done;
//! one with a replay or a checkpoint is resumed (`--resume`); others start afresh. So a
//! study stopped at any point (Ctrl-C, a crash, a reboot) goes on where it was when the
//! same command is run again. The plan (episodes, evaluation points, configuration) is
//! kept in `plan.json`, and a rerun with another plan is refused rather than mixed in.

use crate::cli::{AblationArg, Task};
use crate::report::Report;
use crate::study::{StudyRun, summarise};
use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// `smoothrl study`.
#[derive(Debug, Args)]
pub struct StudyArgs {
    /// Tasks, comma-separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "toss,pen-cap,box-open"
    )]
    pub tasks: Vec<Task>,
    /// Run seeds: a range `A..B` (B excluded) or a comma-separated list.
    #[arg(long, default_value = "0..5")]
    pub seeds: String,
    /// Conditions, comma-separated: `default` and ablation names.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "default")]
    pub ablations: Vec<AblationArg>,
    /// Runs at a time (each uses one libtorch thread and the rollout's).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Cumulative episodes per run.
    #[arg(long, default_value_t = 250)]
    pub episodes: u32,
    /// Evaluation points (cumulative episodes), besides the base policy's at 0.
    #[arg(long, value_delimiter = ',', default_value = "150,200,250")]
    pub eval_at: Vec<u32>,
    /// Run configuration for every run (TOML, as for `train`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Only pool the runs already finished; start none.
    #[arg(long)]
    pub report_only: bool,
    /// Study folder.
    #[arg(long)]
    pub out: PathBuf,
}

/// Parses `A..B` or `a,b,c`.
pub fn parse_seeds(text: &str) -> anyhow::Result<Vec<u64>> {
    let seeds: Vec<u64> = if let Some((a, b)) = text.split_once("..") {
        let (a, b): (u64, u64) = (
            a.trim()
                .parse()
                .with_context(|| format!("seed range start {a:?}"))?,
            b.trim()
                .parse()
                .with_context(|| format!("seed range end {b:?}"))?,
        );
        if b <= a || b - a > 1000 {
            bail!("seed range {text:?} must hold 1 to 1000 seeds (A..B, B excluded)");
        }
        (a..b).collect()
    } else {
        text.split(',')
            .map(|s| s.trim().parse().with_context(|| format!("seed {s:?}")))
            .collect::<anyhow::Result<_>>()?
    };
    if seeds.is_empty() {
        bail!("no seeds in {text:?}");
    }
    Ok(seeds)
}

/// What every run of a study shares (`plan.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Plan {
    episodes: u32,
    eval_at: Vec<u32>,
    config: Option<String>,
}

/// One run of the study.
#[derive(Debug, Clone)]
struct Job {
    task: Task,
    condition: AblationArg,
    seed: u64,
    dir: PathBuf,
}

impl Job {
    fn label(&self) -> String {
        format!(
            "{}/{}/seed{}",
            self.task.kind().name(),
            self.condition.name(),
            self.seed
        )
    }
}

fn run_dir(out: &Path, task: Task, condition: AblationArg, seed: u64) -> PathBuf {
    out.join(task.kind().name())
        .join(condition.name())
        .join(format!("seed{seed}"))
}

/// The run's report if it holds every evaluation point of `plan`.
fn finished(dir: &Path, plan: &Plan) -> Option<Report> {
    let report = Report::read(&dir.join("report.json")).ok()?;
    let have = |e: u32| report.checkpoints.iter().any(|c| c.episodes == e);
    let wanted = std::iter::once(0).chain(plan.eval_at.iter().copied());
    wanted
        .filter(|e| *e <= plan.episodes)
        .all(have)
        .then_some(report)
}

/// Runs `job` as a child `smoothrl train`; its output goes to `train.log` in its folder.
fn run_job(job: &Job, plan: &Plan, args: &StudyArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&job.dir).with_context(|| format!("creating {}", job.dir.display()))?;
    let log_path = job.dir.join("train.log");
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let resume = job.dir.join("replay.sqlite").exists()
        || job.dir.join("checkpoint").join("run.json").exists();
    let exe = std::env::current_exe().context("locating the smoothrl binary")?;
    let mut command = Command::new(exe);
    command
        .arg("train")
        .args(["--task", job.task.kind().name()])
        .args(["--seed", &job.seed.to_string()])
        .args(["--ablation", job.condition.name()])
        .args(["--episodes", &plan.episodes.to_string()])
        .arg("--eval-at")
        .arg(
            plan.eval_at
                .iter()
                .map(u32::to_string)
                .collect::<Vec<_>>()
                .join(","),
        )
        .args(["--threads", "1"])
        .arg("--out")
        .arg(&job.dir);
    if let Some(config) = &args.config {
        command.arg("--config").arg(config);
    }
    if resume {
        command.arg("--resume");
    }
    let status = command
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .status()
        .context("starting smoothrl train")?;
    if !status.success() {
        bail!(
            "{} failed ({status}); see {}",
            job.label(),
            log_path.display()
        );
    }
    Ok(())
}

/// `smoothrl study`.
pub fn study(args: &StudyArgs) -> anyhow::Result<()> {
    let seeds = parse_seeds(&args.seeds)?;
    if args.jobs == 0 || args.jobs > 64 {
        bail!("--jobs {} must be in 1..=64", args.jobs);
    }
    let mut eval_at = args.eval_at.clone();
    eval_at.sort_unstable();
    eval_at.dedup();
    let plan = Plan {
        episodes: args.episodes,
        eval_at,
        config: args
            .config
            .as_ref()
            .map(std::fs::read_to_string)
            .transpose()
            .context("reading --config")?,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let plan_path = args.out.join("plan.json");
    match std::fs::read_to_string(&plan_path) {
        Ok(text) => {
            let stored: Plan = serde_json::from_str(&text)
                .with_context(|| format!("parsing {}", plan_path.display()))?;
            if stored != plan {
                bail!(
                    "{} was planned with other episodes, evaluation points or configuration \
                     ({}); use another --out, or the same options",
                    args.out.display(),
                    plan_path.display()
                );
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::write(&plan_path, serde_json::to_string_pretty(&plan)?)
                .with_context(|| format!("writing {}", plan_path.display()))?;
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", plan_path.display())),
    }

    let mut jobs = Vec::new();
    for &task in &args.tasks {
        for &condition in &args.ablations {
            for &seed in &seeds {
                jobs.push(Job {
                    task,
                    condition,
                    seed,
                    dir: run_dir(&args.out, task, condition, seed),
                });
            }
        }
    }
    let total = jobs.len();
    let pending: VecDeque<Job> = jobs
        .iter()
        .filter(|j| finished(&j.dir, &plan).is_none())
        .cloned()
        .collect();
    println!(
        "smoothrl study: {} runs ({} tasks × {} conditions × {} seeds), {} done, {} to run, \
         {} at a time -> {}",
        total,
        args.tasks.len(),
        args.ablations.len(),
        seeds.len(),
        total - pending.len(),
        pending.len(),
        args.jobs,
        args.out.display()
    );
    let mut failures = Vec::new();
    if !args.report_only && !pending.is_empty() {
        failures = run_all(pending, &plan, args)?;
    }

    let runs: Vec<StudyRun> = jobs
        .iter()
        .filter_map(|j| {
            finished(&j.dir, &plan).map(|report| StudyRun {
                task: j.task.kind().name().to_owned(),
                condition: j.condition.name().to_owned(),
                seed: j.seed,
                report,
            })
        })
        .collect();
    if runs.is_empty() {
        bail!("no finished runs in {} yet", args.out.display());
    }
    let summary = summarise(&runs);
    let files = summary.write(&args.out)?;
    println!("{}", summary.table());
    println!(
        "{} of {total} runs pooled; wrote {}",
        runs.len(),
        files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    if !failures.is_empty() {
        bail!(
            "{} runs failed (rerun the same command to retry them):\n  {}",
            failures.len(),
            failures.join("\n  ")
        );
    }
    Ok(())
}

/// Runs `pending` on `args.jobs` workers; returns the failures' messages.
fn run_all(pending: VecDeque<Job>, plan: &Plan, args: &StudyArgs) -> anyhow::Result<Vec<String>> {
    let total = pending.len();
    let bar = ProgressBar::new(total as u64);
    // On a terminal, a bar with the runs in flight; elsewhere (a log file) a hidden bar
    // prints nothing, so each finished run gets a plain numbered line instead.
    let terminal = std::io::stderr().is_terminal();
    if terminal {
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} runs {msg}")
                .context("progress template")?
                .progress_chars("=> "),
        );
    } else {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    let queue = Arc::new(Mutex::new(pending));
    let failures = Arc::new(Mutex::new(Vec::new()));
    let running = Arc::new(Mutex::new(Vec::<String>::new()));
    let finished = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        for _ in 0..args.jobs {
            let (queue, failures, running, bar, finished) =
                (&queue, &failures, &running, &bar, &finished);
            scope.spawn(move || {
                loop {
                    let job = match queue.lock() {
                        Ok(mut q) => q.pop_front(),
                        Err(_) => None,
                    };
                    let Some(job) = job else { break };
                    let label = job.label();
                    if let Ok(mut r) = running.lock() {
                        r.push(label.clone());
                        bar.set_message(r.join(", "));
                    }
                    let result = run_job(&job, plan, args);
                    if let Ok(mut r) = running.lock() {
                        r.retain(|l| *l != label);
                        bar.set_message(r.join(", "));
                    }
                    bar.inc(1);
                    let finished = finished.fetch_add(1, Ordering::Relaxed) + 1;
                    let line = match &result {
                        Ok(()) => format!("done: {label}"),
                        Err(e) => format!("failed: {e:#}"),
                    };
                    if terminal {
                        bar.println(line);
                    } else {
                        eprintln!("[{finished}/{total}] {line}");
                    }
                    if let Err(e) = result
                        && let Ok(mut f) = failures.lock()
                    {
                        f.push(format!("{e:#}"));
                    }
                }
            });
        }
    });
    bar.finish_and_clear();
    let failures = failures.lock().map(|f| f.clone()).unwrap_or_default();
    Ok(failures)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_parse_as_a_range_or_a_list_and_nothing_else() {
        assert_eq!(parse_seeds("0..3").expect("range"), [0, 1, 2]);
        assert_eq!(parse_seeds("4, 7,9").expect("list"), [4, 7, 9]);
        assert!(parse_seeds("3..3").is_err());
        assert!(parse_seeds("0..100000").is_err());
        assert!(parse_seeds("a..2").is_err());
        assert!(parse_seeds("1,,2").is_err());
    }
}
