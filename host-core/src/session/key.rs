//! The link's pre-shared key on disk, fresh nonces, and the loopback rule of a link
//! without a key.
//!
//! A key file holds 32 bytes, as 64 hex digits (what [`write_new_key`] writes; surrounding
//! whitespace is ignored) or raw. It must not be readable or writable by group or others:
//! such a file is refused, as is the all-zero key (anyone's key, [`Key::PUBLIC`]).

use core::fmt;
use protocol::auth::{KEY_LEN, NONCE_LEN};
use protocol::{Key, Nonce};
use std::io::{Read, Write};
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::{Path, PathBuf};

/// Why a key could not be read or written, or a link not opened without one.
#[derive(Debug)]
pub enum KeyError {
    /// The file could not be read, created or written.
    Io {
        /// The key file.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
    /// The key file exists already (a key is never overwritten).
    Exists(PathBuf),
    /// Group or others may read or write the key file.
    Permissions {
        /// The key file.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// Neither 64 hex digits nor 32 raw bytes, or the all-zero key.
    Format(PathBuf),
    /// The operating system gave no random bytes.
    Random(String),
    /// Without a key the link is limited to loopback, and this address is not.
    NotLoopback(String),
}

impl fmt::Display for KeyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, source } => write!(f, "key file {}: {source}", path.display()),
            Self::Exists(path) => write!(
                f,
                "key file {} exists already; a key is never overwritten",
                path.display()
            ),
            Self::Permissions { path, mode } => write!(
                f,
                "key file {} has mode {mode:o}: group or others may access it \
                 (chmod 600 it)",
                path.display()
            ),
            Self::Format(path) => write!(
                f,
                "key file {}: not 64 hex digits or 32 raw bytes of a non-zero key",
                path.display()
            ),
            Self::Random(e) => write!(f, "no random bytes from the operating system: {e}"),
            Self::NotLoopback(addr) => write!(
                f,
                "{addr} is not a loopback address: an unauthenticated link (no --key) is \
                 only allowed on loopback"
            ),
        }
    }
}

impl std::error::Error for KeyError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

fn random<const N: usize>() -> Result<[u8; N], KeyError> {
    let mut bytes = [0u8; N];
    getrandom::getrandom(&mut bytes).map_err(|e| KeyError::Random(e.to_string()))?;
    Ok(bytes)
}

/// A fresh handshake nonce.
pub fn random_nonce() -> Result<Nonce, KeyError> {
    random::<NONCE_LEN>().map(Nonce)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn parse_hex(text: &[u8]) -> Option<[u8; KEY_LEN]> {
    let text = text.trim_ascii();
    if text.len() != 2 * KEY_LEN {
        return None;
    }
    let mut key = [0u8; KEY_LEN];
    for (k, pair) in key.iter_mut().zip(text.chunks_exact(2)) {
        let s = std::str::from_utf8(pair).ok()?;
        *k = u8::from_str_radix(s, 16).ok()?;
    }
    Some(key)
}

/// Writes a new random key to `path` as 64 hex digits, creating the file with mode 0600;
/// refuses an existing file.
pub fn write_new_key(path: &Path) -> Result<(), KeyError> {
    let key = random::<KEY_LEN>()?;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(0o600);
    }
    let io = |source| KeyError::Io {
        path: path.to_owned(),
        source,
    };
    let mut file = options.open(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::AlreadyExists {
            KeyError::Exists(path.to_owned())
        } else {
            io(e)
        }
    })?;
    writeln!(file, "{}", hex(&key)).map_err(io)?;
    file.sync_all().map_err(io)
}

/// Reads the key at `path` (see the module's rules).
pub fn read_key(path: &Path) -> Result<Key, KeyError> {
    let io = |source| KeyError::Io {
        path: path.to_owned(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = file.metadata().map_err(io)?.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(KeyError::Permissions {
                path: path.to_owned(),
                mode,
            });
        }
    }
    let mut bytes = Vec::new();
    file.take(4096).read_to_end(&mut bytes).map_err(io)?;
    let key = parse_hex(&bytes)
        .or_else(|| <[u8; KEY_LEN]>::try_from(bytes.as_slice()).ok())
        .map(Key::from_bytes)
        .filter(|k| !k.is_public())
        .ok_or_else(|| KeyError::Format(path.to_owned()))?;
    Ok(key)
}

/// The key to use: the file's, or [`Key::PUBLIC`] without one.
pub fn key_or_public(path: Option<&Path>) -> Result<Key, KeyError> {
    path.map_or(Ok(Key::PUBLIC), read_key)
}

/// Without a key (`key` is [`Key::PUBLIC`]) every address `addr` names must be loopback;
/// prints on stderr that the link is unauthenticated. With a key, nothing to check.
pub fn check_unauthenticated(who: &str, addr: &str, key: &Key) -> Result<(), KeyError> {
    if !key.is_public() {
        return Ok(());
    }
    let addrs: Vec<SocketAddr> = addr
        .to_socket_addrs()
        .map_err(|_| KeyError::NotLoopback(addr.to_owned()))?
        .collect();
    if addrs.is_empty() || !addrs.iter().all(|a| a.ip().is_loopback()) {
        return Err(KeyError::NotLoopback(addr.to_owned()));
    }
    eprintln!(
        "{who}: no --key: the link to {addr} is UNAUTHENTICATED (loopback only); \
         create a key with `smoothrl keygen FILE`"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_new_key_is_private_unique_and_never_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("link.key");
        write_new_key(&path).unwrap();
        let key = read_key(&path).unwrap();
        assert!(!key.is_public());
        assert!(matches!(write_new_key(&path), Err(KeyError::Exists(_))));
        assert_eq!(read_key(&path).unwrap(), key);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600);
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o640)).unwrap();
            assert!(matches!(
                read_key(&path),
                Err(KeyError::Permissions { mode: 0o640, .. })
            ));
        }
        let other = dir.path().join("other.key");
        write_new_key(&other).unwrap();
        assert_ne!(read_key(&other).unwrap(), key);
    }

    #[test]
    fn raw_and_hex_keys_read_and_bad_ones_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, bytes: &[u8]| {
            let path = dir.path().join(name);
            std::fs::write(&path, bytes).unwrap();
            #[cfg(unix)]
            {
                use std::os::unix::fs::PermissionsExt;
                std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
            }
            path
        };
        let raw = write("raw", &[7u8; 32]);
        let hexed = write("hex", format!("  {}\n", "07".repeat(32)).as_bytes());
        assert_eq!(read_key(&raw).unwrap(), Key::from_bytes([7; 32]));
        assert_eq!(read_key(&hexed).unwrap(), Key::from_bytes([7; 32]));
        for (name, bytes) in [
            ("short", &b"abcd"[..]),
            ("zero", &[0u8; 32][..]),
            ("badhex", "zz".repeat(32).as_bytes()),
        ] {
            let path = write(name, bytes);
            assert!(
                matches!(read_key(&path), Err(KeyError::Format(_))),
                "{name}"
            );
        }
    }

    #[test]
    fn without_a_key_only_loopback() {
        let public = Key::PUBLIC;
        assert!(check_unauthenticated("t", "127.0.0.1:0", &public).is_ok());
        assert!(check_unauthenticated("t", "[::1]:0", &public).is_ok());
        assert!(matches!(
            check_unauthenticated("t", "0.0.0.0:7878", &public),
            Err(KeyError::NotLoopback(_))
        ));
        assert!(matches!(
            check_unauthenticated("t", "192.0.2.1:7878", &public),
            Err(KeyError::NotLoopback(_))
        ));
        let key = Key::from_bytes([1; 32]);
        assert!(check_unauthenticated("t", "0.0.0.0:7878", &key).is_ok());
    }
}
