//! The Debian packages the test suite needs, installed in one step the user agrees to.
//!
//! Setup first lists what is missing and why, asks apt what installing it would do
//! (`apt-get install -s`: new packages, and any installed package it would upgrade), prints
//! that, and installs only after a yes: `--yes` on the command line (CI passes it) or an
//! answer on the terminal. Nothing is ever removed (`--no-remove`), and `libudev-dev` is
//! pinned to the installed `libudev1`'s version, so it does not pull a systemd upgrade.

use crate::process::{checked, quiet_stdout, say, which};
use anyhow::{Context, Result, bail};
use std::io::{BufRead, IsTerminal, Write};
use std::process::Command;

/// Whether the user agreed ahead to system-wide installs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Consent {
    /// `--yes`: install what is listed without asking.
    Given,
    /// Ask on the terminal; with no terminal, refuse and say how to agree.
    Ask,
}

impl Consent {
    /// `--yes` taken out of `args`: the rest is returned in order.
    pub fn take_from(args: &[String]) -> (Self, Vec<String>) {
        let consent = if args.iter().any(|a| a == "--yes") {
            Self::Given
        } else {
            Self::Ask
        };
        let rest = args.iter().filter(|a| *a != "--yes").cloned().collect();
        (consent, rest)
    }
}

/// A missing package and what needs it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Need {
    /// The package as apt takes it (`name` or `name=version`).
    pub package: String,
    /// What in the project needs it.
    pub why: &'static str,
}

/// What `apt-get install -s` says installing the needs would do.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Simulation {
    /// Packages new to the system, with the version apt would install.
    pub new: Vec<(String, String)>,
    /// Installed packages apt would upgrade: name, installed version, new version.
    pub upgraded: Vec<(String, String, String)>,
}

impl Simulation {
    /// Reads `apt-get install -s` output: `Inst name (version …)` for a new package,
    /// `Inst name [installed] (version …)` for an upgrade.
    pub fn parse(output: &str) -> Self {
        let mut sim = Self::default();
        for line in output.lines() {
            let Some(rest) = line.strip_prefix("Inst ") else {
                continue;
            };
            let mut words = rest.split_whitespace();
            let Some(name) = words.next() else { continue };
            let rest: Vec<&str> = words.collect();
            let installed = rest
                .first()
                .and_then(|w| w.strip_prefix('['))
                .and_then(|w| w.strip_suffix(']'));
            let version_at = usize::from(installed.is_some());
            let version = rest
                .get(version_at)
                .and_then(|w| w.strip_prefix('('))
                .unwrap_or("?")
                .to_owned();
            match installed {
                Some(old) => sim
                    .upgraded
                    .push((name.to_owned(), old.to_owned(), version)),
                None => sim.new.push((name.to_owned(), version)),
            }
        }
        sim
    }
}

/// The version of an installed package, if it is installed.
pub fn installed_version(package: &str) -> Option<String> {
    let out =
        quiet_stdout(Command::new("dpkg-query").args(["-W", "-f=${Status} ${Version}", package]))?;
    let version = out.strip_prefix("install ok installed ")?.trim();
    (!version.is_empty()).then(|| version.to_owned())
}

/// `libudev-dev` at the installed `libudev1`'s version where apt has that version, so
/// installing it upgrades nothing; plain `libudev-dev` otherwise (the plan then shows the
/// upgrade before anything is installed).
pub fn libudev_dev() -> String {
    let Some(version) = installed_version("libudev1") else {
        return "libudev-dev".to_owned();
    };
    let listed = quiet_stdout(Command::new("apt-cache").args(["madison", "libudev-dev"]))
        .unwrap_or_default();
    let available = listed
        .lines()
        .any(|line| line.split('|').nth(1).map(str::trim) == Some(version.as_str()));
    if available {
        format!("libudev-dev={version}")
    } else {
        "libudev-dev".to_owned()
    }
}

/// Says what is missing and what installing it does, asks (or takes `--yes`), installs.
pub fn install(needs: &[Need], consent: Consent) -> Result<()> {
    if needs.is_empty() {
        say("system packages: nothing to install");
        return Ok(());
    }
    if which("apt-get").is_none() || which("dpkg").is_none() {
        bail!(
            "setup needs Debian's apt-get to install {}; install them by hand",
            names(needs)
        );
    }
    say("apt: refreshing package lists");
    checked(Command::new("apt-get").args(["update", "-q"]))
        .context("apt-get update (needs root and Debian's package mirrors)")?;
    let simulated = Command::new("apt-get")
        .args(["install", "-s", "--no-install-recommends", "--no-remove"])
        .args(needs.iter().map(|n| n.package.as_str()))
        .env("DEBIAN_FRONTEND", "noninteractive")
        .output()
        .context("apt-get install -s")?;
    if !simulated.status.success() {
        bail!(
            "apt cannot install {} without removing packages or at all:\n{}",
            names(needs),
            String::from_utf8_lossy(&simulated.stderr).trim()
        );
    }
    let sim = Simulation::parse(&String::from_utf8_lossy(&simulated.stdout));
    say("setup will install these Debian packages with apt (system-wide, as root):");
    for need in needs {
        say(format!("  {:<28} {}", need.package, need.why));
    }
    let dependencies = sim
        .new
        .iter()
        .filter(|(name, _)| !needs.iter().any(|n| package_name(&n.package) == name))
        .count();
    say(format!(
        "  and {dependencies} packages they depend on ({} new in all); nothing is removed",
        sim.new.len()
    ));
    if !sim.upgraded.is_empty() {
        say("  it would also upgrade these installed packages:");
        for (name, old, new) in &sim.upgraded {
            say(format!("    {name} {old} -> {new}"));
        }
    }
    if !agreed(consent)? {
        bail!(
            "nothing installed. Agree with `--yes`, or install them yourself: \
             apt-get install --no-install-recommends {}",
            needs
                .iter()
                .map(|n| n.package.as_str())
                .collect::<Vec<_>>()
                .join(" ")
        );
    }
    checked(
        Command::new("apt-get")
            .args([
                "install",
                "-y",
                "-q",
                "--no-install-recommends",
                "--no-remove",
            ])
            .args(needs.iter().map(|n| n.package.as_str()))
            .env("DEBIAN_FRONTEND", "noninteractive"),
    )
    .context("apt-get install (needs root)")
}

fn agreed(consent: Consent) -> Result<bool> {
    if consent == Consent::Given {
        say("installing (--yes)");
        return Ok(true);
    }
    if !std::io::stdin().is_terminal() {
        say("no terminal to ask on");
        return Ok(false);
    }
    print!("xtask: install them? [y/N] ");
    std::io::stdout().flush()?;
    let mut answer = String::new();
    std::io::stdin().lock().read_line(&mut answer)?;
    Ok(matches!(answer.trim(), "y" | "Y" | "yes" | "Yes"))
}

fn package_name(package: &str) -> &str {
    package.split('=').next().unwrap_or(package)
}

fn names(needs: &[Need]) -> String {
    needs
        .iter()
        .map(|n| package_name(&n.package))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simulation_tells_new_packages_from_upgrades() {
        let out = "NOTE: This is only a simulation!\n\
                   Inst libudev1 [252.38-1~deb12u1] (252.39-1~deb12u2 Debian:12.12/stable [amd64])\n\
                   Inst libudev-dev (252.39-1~deb12u2 Debian:12.12/stable [amd64])\n\
                   Conf libudev1 (252.39-1~deb12u2 Debian:12.12/stable [amd64])\n";
        let sim = Simulation::parse(out);
        assert_eq!(
            sim.new,
            vec![("libudev-dev".to_owned(), "252.39-1~deb12u2".to_owned())]
        );
        assert_eq!(
            sim.upgraded,
            vec![(
                "libudev1".to_owned(),
                "252.38-1~deb12u1".to_owned(),
                "252.39-1~deb12u2".to_owned()
            )]
        );
    }

    #[test]
    fn yes_is_taken_out_of_the_arguments() {
        let args: Vec<String> = ["--under-load", "--yes"].map(String::from).to_vec();
        let (consent, rest) = Consent::take_from(&args);
        assert_eq!(consent, Consent::Given);
        assert_eq!(rest, vec!["--under-load".to_owned()]);
        let (consent, rest) = Consent::take_from(&rest);
        assert_eq!(consent, Consent::Ask);
        assert_eq!(rest.len(), 1);
    }

    #[test]
    fn a_pinned_package_is_named_without_its_version() {
        assert_eq!(package_name("libudev-dev=252.39-1"), "libudev-dev");
        assert_eq!(package_name("can-utils"), "can-utils");
    }
}
