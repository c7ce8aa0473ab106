//! Running commands: echo what runs, stream its output, return what the caller needs.

use anyhow::{Context, Result, bail};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// Prints one progress line in the xtask's voice.
pub fn say(message: impl AsRef<str>) {
    println!("xtask: {}", message.as_ref());
}

/// Renders a command as the user would type it.
pub fn display(command: &Command) -> String {
    let mut line = command.get_program().to_string_lossy().into_owned();
    for arg in command.get_args() {
        line.push(' ');
        line.push_str(&arg.to_string_lossy());
    }
    line
}

/// Runs `command` with inherited stdio; returns whether it exited 0.
pub fn status(command: &mut Command) -> Result<bool> {
    say(format!("$ {}", display(command)));
    let status = command
        .status()
        .with_context(|| format!("cannot start `{}`", display(command)))?;
    Ok(status.success())
}

/// Runs `command` and fails with its rendering when it does not exit 0.
pub fn checked(command: &mut Command) -> Result<()> {
    if status(command)? {
        Ok(())
    } else {
        bail!("`{}` failed", display(command))
    }
}

/// Runs `command` quietly and returns its stdout when it exits 0, `None` otherwise
/// (including when the program does not exist).
pub fn quiet_stdout(command: &mut Command) -> Option<String> {
    let output = command.stderr(Stdio::null()).output().ok()?;
    output
        .status
        .success()
        .then(|| String::from_utf8_lossy(&output.stdout).into_owned())
}

/// Runs `command`, echoing every stdout line as it comes, and returns the lines and
/// whether it exited 0. Stderr is inherited.
pub fn streamed(command: &mut Command) -> Result<(bool, Vec<String>)> {
    say(format!("$ {}", display(command)));
    let mut child = command
        .stdout(Stdio::piped())
        .spawn()
        .with_context(|| format!("cannot start `{}`", display(command)))?;
    let mut lines = Vec::new();
    if let Some(stdout) = child.stdout.take() {
        for line in BufReader::new(stdout).lines() {
            let line = line.context("reading command output")?;
            println!("{line}");
            lines.push(line);
        }
    }
    let status = child.wait().context("waiting for command")?;
    Ok((status.success(), lines))
}

/// The first folder on `PATH` (or the usual system folders) holding an executable `name`.
pub fn which(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/sbin", "/usr/bin", "/bin"].map(PathBuf::from))
        .map(|dir| dir.join(name))
        .find(|candidate| is_executable(candidate))
}

fn is_executable(path: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    path.metadata()
        .map(|meta| meta.is_file() && meta.permissions().mode() & 0o111 != 0)
        .unwrap_or(false)
}

/// The `cargo` that runs this xtask, so nested builds use the same toolchain.
pub fn cargo() -> Command {
    Command::new(std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into()))
}
