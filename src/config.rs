//! Configuration errors and validation shared by every configurable part.
//!
//! Owns: `ConfigError` (a key path and a reason) and the `Validate` trait. Each part
//! (estimator, controller, link, scenario…) defines and validates its own section; this
//! module only gives them one way to say what is wrong. Must never: hold defaults of other
//! modules or read files for them.

use std::fmt;

/// A bad configuration value: the full key (e.g. `estimator.window_n`) and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct ConfigError {
    pub key: String,
    pub reason: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "`{}`: {}", self.key, self.reason)
    }
}

impl ConfigError {
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self { key: key.into(), reason: reason.into() }
    }

    fn join(prefix: &str, field: &str) -> String {
        if prefix.is_empty() {
            field.to_owned()
        } else {
            format!("{prefix}.{field}")
        }
    }

    /// `value` must be finite.
    pub fn finite(prefix: &str, field: &str, value: f64) -> Result<(), ConfigError> {
        if value.is_finite() {
            Ok(())
        } else {
            Err(Self::new(Self::join(prefix, field), format!("must be a finite number, got {value}")))
        }
    }

    /// `value` must be finite and > 0.
    pub fn positive(prefix: &str, field: &str, value: f64) -> Result<(), ConfigError> {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(Self::new(Self::join(prefix, field), format!("must be a finite number > 0, got {value}")))
        }
    }

    /// `value` must be finite and ≥ 0.
    pub fn non_negative(prefix: &str, field: &str, value: f64) -> Result<(), ConfigError> {
        if value.is_finite() && value >= 0.0 {
            Ok(())
        } else {
            Err(Self::new(Self::join(prefix, field), format!("must be a finite number ≥ 0, got {value}")))
        }
    }

    /// `value` must lie in `[lo, hi]`.
    pub fn in_range(prefix: &str, field: &str, value: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
        if value.is_finite() && (lo..=hi).contains(&value) {
            Ok(())
        } else {
            Err(Self::new(Self::join(prefix, field), format!("must be in [{lo}, {hi}], got {value}")))
        }
    }

    /// The key of `field` under `prefix`, for checks the helpers above do not cover.
    pub fn key(prefix: &str, field: &str) -> String {
        Self::join(prefix, field)
    }
}

/// A configuration section that can check itself. `key` is the section's own path
/// (e.g. `"estimator"`), so errors name the full key.
pub trait Validate {
    fn validate(&self, key: &str) -> Result<(), ConfigError>;
}

/// Parses a TOML document into `T` and validates it, turning serde's error into a
/// `ConfigError` that names the key where possible.
pub fn parse_toml<T>(text: &str, what: &str) -> Result<T, ConfigError>
where
    T: serde::de::DeserializeOwned + Validate,
{
    let value: T = toml::from_str(text).map_err(|e| {
        let msg = e.message().to_owned();
        let at = e.span().map(|s| line_col(text, s.start));
        let key = offending_key(text, e.span().map(|s| s.start));
        let reason = match at {
            Some((l, c)) => format!("{msg} (at {what} line {l}, column {c})"),
            None => msg,
        };
        ConfigError::new(key.unwrap_or_else(|| what.to_owned()), reason)
    })?;
    value.validate("")?;
    Ok(value)
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// Best effort: the dotted key on the line of `offset` (`[section]` + `key = …`).
fn offending_key(text: &str, offset: Option<usize>) -> Option<String> {
    let offset = offset?.min(text.len());
    let mut section = String::new();
    let mut pos = 0;
    for line in text.split_inclusive('\n') {
        let trimmed = line.trim();
        if trimmed.starts_with('[') {
            // `[name]  # a comment` and `[[name]]`: the name only.
            let header = trimmed.split('#').next().unwrap_or("").trim();
            section = header.trim_start_matches('[').trim_end_matches(']').trim().to_owned();
        }
        if offset < pos + line.len() {
            if let Some((k, _)) = trimmed.split_once('=') {
                let k = k.trim();
                return Some(if section.is_empty() { k.to_owned() } else { format!("{section}.{k}") });
            }
            return (!section.is_empty()).then_some(section);
        }
        pos += line.len();
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        gain: f64,
    }
    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        ctl: Inner,
    }
    impl Validate for Outer {
        fn validate(&self, _key: &str) -> Result<(), ConfigError> {
            ConfigError::positive("ctl", "gain", self.ctl.gain)
        }
    }

    #[test]
    fn a_mistyped_header_with_a_comment_is_named_alone() {
        let e = parse_toml::<Outer>("[ctrl]   # the controller\ngain = 1.0\n", "test").unwrap_err();
        assert_eq!(e.key, "ctrl", "{e}");
    }

    #[test]
    fn bad_values_name_their_key() {
        let e = parse_toml::<Outer>("[ctl]\ngain = -1.0\n", "test").unwrap_err();
        assert_eq!(e.key, "ctl.gain");
        let e = parse_toml::<Outer>("[ctl]\ngain = \"x\"\n", "test").unwrap_err();
        assert_eq!(e.key, "ctl.gain");
        let e = parse_toml::<Outer>("[ctl]\ngain = 1.0\ngian = 2.0\n", "test").unwrap_err();
        assert_eq!(e.key, "ctl.gian", "{e}");
    }
}
