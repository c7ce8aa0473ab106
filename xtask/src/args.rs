//! Flags of the xtask commands that take counts (`--passes 3 --ticks 1000`).

use anyhow::{Context, Result, bail};

/// Reads `--name N` pairs from `args` into the slot of each name in `slots`, every `N` a
/// positive integer; `command` prefixes the errors.
pub fn counts(command: &str, args: &[String], slots: &mut [(&str, &mut u64)]) -> Result<()> {
    let mut rest = args.iter();
    while let Some(flag) = rest.next() {
        let Some((_, slot)) = slots.iter_mut().find(|(name, _)| name == flag) else {
            let names: Vec<&str> = slots.iter().map(|(name, _)| *name).collect();
            let expected = match names.split_last() {
                Some((last, [])) => last.to_string(),
                Some((last, others)) => format!("{} or {last}", others.join(", ")),
                None => "no arguments".to_owned(),
            };
            bail!("{command}: unknown argument `{flag}` (expected {expected} N)");
        };
        let value = rest
            .next()
            .with_context(|| format!("{command}: {flag} needs a number"))?;
        **slot = value
            .parse()
            .with_context(|| format!("{command}: {flag} {value}"))?;
        if **slot == 0 {
            bail!("{command}: {flag} must be at least 1");
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_fill_their_slots_and_errors_name_the_flag() {
        let args = |list: &[&str]| list.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let (mut a, mut b) = (1, 2);
        counts(
            "cmd",
            &args(&["--b", "7"]),
            &mut [("--a", &mut a), ("--b", &mut b)],
        )
        .expect("parse");
        assert_eq!((a, b), (1, 7));
        let err = counts(
            "cmd",
            &args(&["--c", "1"]),
            &mut [("--a", &mut a), ("--b", &mut b)],
        )
        .expect_err("unknown");
        assert_eq!(
            err.to_string(),
            "cmd: unknown argument `--c` (expected --a or --b N)"
        );
        let err = counts("cmd", &args(&["--a", "0"]), &mut [("--a", &mut a)]).expect_err("zero");
        assert_eq!(err.to_string(), "cmd: --a must be at least 1");
    }
}
