//! MAVLink 2 signing: the `[security]` section and the key.
//!
//! Owns: `SecurityConfig` (key file, whether unsigned input is dropped, our link id),
//! reading and checking the key file. Must never: log the key or any part of it.
//!
//! # Key file format
//! Either exactly **32 raw bytes**, or **64 hexadecimal characters** (upper or lower case,
//! surrounding whitespace and a trailing newline allowed). MAVProxy and QGroundControl derive
//! the key from a passphrase as SHA-256(passphrase); to share such a key, store its hex form:
//! `printf %s 'passphrase' | sha256sum | cut -c1-64 > key.hex`.
//!
//! # Public API
//! - `SecurityConfig { signing_key_file, require_signed, link_id }` (serde, `Validate`),
//!   `SecurityConfig::load_key() -> Result<Option<[u8; 32]>, SigningKeyError>`
//! - `load_key(path) -> Result<[u8; 32], SigningKeyError>`, `parse_key(&[u8])`

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ConfigErrors, Validate};

/// The `[security]` section.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct SecurityConfig {
    /// MAVLink 2 signing key file (32 raw bytes or 64 hex characters, module doc). With a
    /// key, every frame we send is signed and signed frames we receive must verify. Default
    /// none (no signing).
    pub signing_key_file: Option<PathBuf>,
    /// Drop every unsigned incoming frame (MAVLink 1 included). Needs the key. Default false.
    pub require_signed: bool,
    /// The link id in our signatures. Default 0.
    pub link_id: u8,
}

impl Validate for SecurityConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        if self.require_signed && self.signing_key_file.is_none() {
            errors.push(ConfigError::new(
                ConfigError::key(key, "require_signed"),
                "needs `signing_key_file`: without a key no frame can be verified",
            ));
        }
        if self.signing_key_file.as_ref().is_some_and(|p| p.as_os_str().is_empty()) {
            errors.push(ConfigError::new(ConfigError::key(key, "signing_key_file"), "must not be empty"));
        }
    }
}

impl SecurityConfig {
    /// The key, if a key file is configured (read and checked now).
    pub fn load_key(&self) -> Result<Option<[u8; 32]>, SigningKeyError> {
        self.signing_key_file.as_deref().map(load_key).transpose()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SigningKeyError {
    #[error("signing key file {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("signing key file {path}: expected 32 raw bytes or 64 hex characters, found {len} bytes that are neither")]
    Format { path: String, len: usize },
}

fn hex_nibble(c: u8) -> Option<u8> {
    (c as char).to_digit(16).map(|d| d as u8)
}

/// The key in `bytes` (file contents), if it has one of the two formats.
pub fn parse_key(bytes: &[u8]) -> Option<[u8; 32]> {
    let text = bytes.trim_ascii();
    if text.len() == 64 && text.iter().all(|c| c.is_ascii_hexdigit()) {
        let mut key = [0u8; 32];
        for (k, pair) in key.iter_mut().zip(text.chunks(2)) {
            *k = hex_nibble(pair[0])? << 4 | hex_nibble(pair[1])?;
        }
        return Some(key);
    }
    bytes.try_into().ok()
}

pub fn load_key(path: &Path) -> Result<[u8; 32], SigningKeyError> {
    let shown = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| SigningKeyError::Io { path: shown.clone(), source })?;
    parse_key(&bytes).ok_or(SigningKeyError::Format { path: shown, len: bytes.len() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_and_raw_keys() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF\n";
        let k = parse_key(hex.as_bytes()).unwrap();
        assert_eq!(k[..4], [0x00, 0x11, 0x22, 0x33]);
        assert_eq!(k[31], 0xff);
        let raw: Vec<u8> = (0..32).collect();
        assert_eq!(parse_key(&raw).unwrap()[31], 31);
        assert!(parse_key(&raw[..31]).is_none());
        assert!(parse_key(&hex.as_bytes()[..63]).is_none());
        assert!(parse_key(b"zz112233445566778899aabbccddeeff00112233445566778899aabbccddeeff").is_none());
    }
}
