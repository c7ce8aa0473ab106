//! Reading a settings file with a size cap. A TOML file of settings is a few kilobytes;
//! one beyond [`MAX_CONFIG_BYTES`] is refused after reading at most one byte more, never
//! read whole (a 300 MB file, or `/dev/zero`, costs no more than the cap).

use std::io::Read;
use std::path::Path;

/// The largest settings file read: 1 MiB.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// The text of the settings file at `path`, refused (`InvalidData`) past
/// [`MAX_CONFIG_BYTES`] or when it is not UTF-8.
pub fn read_config(path: &Path) -> std::io::Result<String> {
    let file = std::fs::File::open(path)?;
    let mut text = String::new();
    file.take(MAX_CONFIG_BYTES + 1).read_to_string(&mut text)?;
    if text.len() as u64 > MAX_CONFIG_BYTES {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("larger than {MAX_CONFIG_BYTES} bytes, the limit of a settings file"),
        ));
    }
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_past_the_cap_is_refused_and_one_within_it_read() {
        let dir = tempfile::tempdir().expect("temp dir");
        let small = dir.path().join("small.toml");
        std::fs::write(&small, "critics = 4\n").expect("write");
        assert_eq!(read_config(&small).expect("read"), "critics = 4\n");
        let exact = dir.path().join("exact.toml");
        std::fs::write(&exact, vec![b'#'; MAX_CONFIG_BYTES as usize]).expect("write");
        assert_eq!(
            read_config(&exact).expect("at the cap").len() as u64,
            MAX_CONFIG_BYTES
        );
        let big = dir.path().join("big.toml");
        std::fs::write(&big, vec![b'#'; MAX_CONFIG_BYTES as usize + 1]).expect("write");
        let err = read_config(&big).expect_err("past the cap");
        assert!(
            err.to_string().contains("limit of a settings file"),
            "{err}"
        );
        // A device that never ends is cut at the cap.
        let zero = Path::new("/dev/zero");
        if zero.exists() {
            assert!(read_config(zero).is_err());
        }
    }
}
