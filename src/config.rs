//! Configuration errors and validation shared by every configurable part.
//!
//! Owns: `ConfigError` (a key path, where it is in the file, and a reason), `ConfigErrors`
//! (every problem of one file), the `Validate` trait, and `parse_toml`, which reads a TOML
//! document into a section type and reports *all* its problems in one pass. Each part
//! (estimator, controller, link, scenario…) defines and validates its own section; this
//! module only gives them one way to say what is wrong. Must never: hold defaults of other
//! modules or read files for them.
//!
//! How all problems are found in one pass (`parse_toml`):
//! 1. The text is parsed as a TOML document (`toml_edit::ImDocument`, which keeps the byte
//!    span of every key and value). A syntax error stops here: there is no document to go on
//!    with, so it is the only error reported.
//! 2. serde reads the document into the section type. serde stops at its first problem
//!    (an unknown key, a wrong type, a missing field), so each one found is recorded with its
//!    key and position, the item it is in (the `key = value` lines, or the whole `[table]`) is
//!    blanked out with spaces (byte offsets unchanged, so later positions still point into the
//!    file as written), and serde reads again, up to `MAX_PASSES` times.
//! 3. The value serde finally builds (defaults where items were blanked) is validated; every
//!    range and cross-field check records its problem (`Validate::check`) instead of stopping.
//!    Checks on a key serde already rejected are dropped (they would judge a default). Each
//!    is then located in the file by its dotted key; a key the file does not set (a
//!    cross-field check against a default) is placed at the nearest table it is under.

use std::fmt;
use std::ops::Range;

use toml_edit::{ImDocument, Item, TableLike};

/// Where a problem is in the file: 1-based line and column (in characters).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct TextPos {
    pub line: usize,
    pub column: usize,
}

/// A bad configuration value: the full key (e.g. `estimator.window_n`), where it is in the
/// file when it came from one (`at`), and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct ConfigError {
    pub key: String,
    pub reason: String,
    pub at: Option<TextPos>,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.at {
            Some(p) => write!(f, "line {}, column {}: `{}`: {}", p.line, p.column, self.key, self.reason),
            None => write!(f, "`{}`: {}", self.key, self.reason),
        }
    }
}

impl ConfigError {
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self { key: key.into(), reason: reason.into(), at: None }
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

/// Every problem found in a configuration; `parse_toml` returns them in file order.
#[derive(Debug, Clone, PartialEq, Default, thiserror::Error)]
pub struct ConfigErrors(Vec<ConfigError>);

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

impl From<ConfigError> for ConfigErrors {
    fn from(e: ConfigError) -> Self {
        Self(vec![e])
    }
}

impl ConfigErrors {
    pub fn push(&mut self, e: ConfigError) {
        self.0.push(e);
    }

    /// Records the problem of `check`, if any; true when there was none (for checks that
    /// depend on this value being sane).
    pub fn check(&mut self, check: Result<(), ConfigError>) -> bool {
        match check {
            Ok(()) => true,
            Err(e) => {
                self.push(e);
                false
            }
        }
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn iter(&self) -> std::slice::Iter<'_, ConfigError> {
        self.0.iter()
    }

    /// The keys, in order (for tests and summaries).
    pub fn keys(&self) -> Vec<&str> {
        self.0.iter().map(|e| e.key.as_str()).collect()
    }

    /// The first problem. A `ConfigErrors` is never built empty by this module's functions,
    /// but a default one is, so this is an `Option`.
    pub fn first(&self) -> Option<&ConfigError> {
        self.0.first()
    }

    /// Ok when nothing was recorded.
    pub fn into_result(self) -> Result<(), ConfigErrors> {
        if self.is_empty() {
            Ok(())
        } else {
            Err(self)
        }
    }

    /// One line per problem, `FILE: line L, column C: `key`: reason` (without the place
    /// when it has none in the file).
    pub fn listing(&self, file: &str) -> String {
        self.0.iter().map(|e| format!("{file}: {e}")).collect::<Vec<_>>().join("\n")
    }

    /// `N problem(s)`, for verdicts.
    pub fn count(&self) -> String {
        match self.len() {
            1 => "1 problem".to_owned(),
            n => format!("{n} problems"),
        }
    }

    /// The count, then the listing: what a command prints when it refuses a file.
    pub fn report(&self, file: &str) -> String {
        format!("{} in {file}:\n{}", self.count(), self.listing(file))
    }
}

/// A configuration section that can check itself. `key` is the section's own path
/// (e.g. `"estimator"`), so errors name the full key.
pub trait Validate {
    /// Records every problem of this section in `errors`, not only the first.
    fn check(&self, key: &str, errors: &mut ConfigErrors);

    /// The first problem: for constructors, which refuse on one (files go through
    /// `parse_toml`, which reports them all).
    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        let mut errors = ConfigErrors::default();
        self.check(key, &mut errors);
        errors.0.into_iter().next().map_or(Ok(()), Err)
    }
}

/// serde passes over one file before giving up (each pass finds one problem).
const MAX_PASSES: usize = 64;

/// Parses a TOML document into `T` and validates it, reporting every problem found (module
/// doc, "How all problems are found"), each with its dotted key and its line and column.
/// `what` names the document when a problem has no key.
pub fn parse_toml<T>(text: &str, what: &str) -> Result<T, ConfigErrors>
where
    T: serde::de::DeserializeOwned + Validate,
{
    let doc = ImDocument::parse(text).map_err(|e| ConfigErrors::from(syntax_error(text, &e)))?;
    let mut errors = ConfigErrors::default();
    let value = deserialize_reporting_all::<T>(text, &doc, what, &mut errors);
    if let Some(v) = &value {
        let mut checks = ConfigErrors::default();
        v.check("", &mut checks);
        for mut e in checks.0 {
            if !errors.iter().any(|seen| is_under(&e.key, &seen.key)) {
                e.at = locate(text, &doc, &e.key);
                errors.push(e);
            }
        }
    }
    match value {
        Some(v) if errors.is_empty() => Ok(v),
        _ => {
            // File order; problems with no place last (a stable sort keeps them in order).
            errors.0.sort_by_key(|e| e.at.map_or((usize::MAX, 0), |p| (p.line, p.column)));
            Err(errors)
        }
    }
}

/// Step 2 of the module doc: serde's problems one by one, blanking each item out and reading
/// again. The value once serde accepts what is left; None when it never does.
fn deserialize_reporting_all<T>(text: &str, doc: &ImDocument<&str>, what: &str, errors: &mut ConfigErrors) -> Option<T>
where
    T: serde::de::DeserializeOwned,
{
    let mut remaining = text.to_owned();
    for _ in 0..MAX_PASSES {
        let e = match toml::from_str::<T>(&remaining) {
            Ok(v) => return Some(v),
            Err(e) => e,
        };
        let offset = e.span().map(|s| s.start);
        let hit = offset.and_then(|o| item_at(doc.as_table(), "", o));
        let key = hit.as_ref().map_or_else(|| what.to_owned(), |h| h.key.clone());
        // `[t.sub]` after a rejected `[t]` is the same problem again.
        if !errors.iter().any(|seen| is_under(&key, &seen.key)) {
            errors.push(ConfigError { key, reason: e.message().to_owned(), at: offset.map(|o| text_pos(text, o)) });
        }
        let hit = hit?;
        // `|`, not `||`: every span is blanked.
        let blanked = hit.spans.into_iter().fold(false, |any, span| blank_out(&mut remaining, whole_lines(text, span)) | any);
        if !blanked {
            return None;
        }
    }
    None
}

/// A TOML syntax error: no document, so the key is the best guess from the line.
fn syntax_error(text: &str, e: &toml_edit::TomlError) -> ConfigError {
    let offset = e.span().map(|s| s.start);
    let key = offending_key(text, offset).unwrap_or_default();
    // toml_edit's message repeats the line with a caret; the first line is the reason.
    let reason = e.message().lines().next().unwrap_or("invalid TOML").trim().to_owned();
    ConfigError { key, reason, at: offset.map(|o| text_pos(text, o)) }
}

/// `key` is `parent` or under it (`parent.x`, `parent[2]`).
fn is_under(key: &str, parent: &str) -> bool {
    key.strip_prefix(parent).is_some_and(|rest| rest.is_empty() || rest.starts_with(['.', '[']))
}

fn text_pos(text: &str, offset: usize) -> TextPos {
    let mut offset = offset.min(text.len());
    while !text.is_char_boundary(offset) {
        offset -= 1;
    }
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    TextPos { line, column }
}

/// The item a serde problem is in: its dotted key and the bytes to blank to remove it.
struct Hit {
    key: String,
    spans: Vec<Range<usize>>,
}

/// The innermost `key = value` or table of `table` (under `prefix`) that holds byte
/// `offset`. A value inside an inline table or an array is named by its own key when it has
/// one, but blanked with the whole `key = …` it is written in.
fn item_at(table: &dyn TableLike, prefix: &str, offset: usize) -> Option<Hit> {
    table.iter().find_map(|(name, item)| {
        let key = ConfigError::key(prefix, name);
        let name_span = table.key(name).and_then(|k| k.span());
        match item {
            Item::None => None,
            Item::Value(v) => {
                let span = written_span(v, name_span)?;
                span.contains(&offset).then(|| {
                    let inner = v.as_inline_table().and_then(|t| item_at(t, &key, offset));
                    Hit { key: inner.map_or(key, |h| h.key), spans: vec![span] }
                })
            }
            Item::Table(t) => table_at(t, key, name_span, offset),
            Item::ArrayOfTables(a) => a.iter().enumerate().find_map(|(i, t)| table_at(t, format!("{key}[{i}]"), None, offset)),
        }
    })
}

/// `key = value` as written: from the key (when it has a place) to the end of the value.
fn written_span(v: &toml_edit::Value, name_span: Option<Range<usize>>) -> Option<Range<usize>> {
    let value = v.span()?;
    Some(name_span.map_or(value.start, |k| k.start)..value.end)
}

/// In a table (a `[header]` one, or made by dotted keys or by a sub-table's header): the item
/// holding `offset`; or, when `offset` is on the table's name or header, the table itself,
/// blanked whole (sub-tables included, so `[t.sub]` after a rejected `[t]` is not a second
/// problem).
fn table_at(t: &toml_edit::Table, key: String, name_span: Option<Range<usize>>, offset: usize) -> Option<Hit> {
    let on_name = name_span.is_some_and(|s| s.contains(&offset));
    let on_header = t.span().filter(|_| !t.is_dotted()).is_some_and(|s| s.contains(&offset));
    if !on_name {
        if let Some(h) = item_at(t, &key, offset) {
            return Some(h);
        }
    }
    (on_name || on_header).then(|| Hit { key, spans: table_spans(t) })
}

/// Everything written for a table: its header and values, and its sub-tables'.
fn table_spans(t: &toml_edit::Table) -> Vec<Range<usize>> {
    let mut spans: Vec<Range<usize>> = t.span().filter(|_| !t.is_dotted()).into_iter().collect();
    for (name, item) in t.iter() {
        match item {
            Item::None => {}
            Item::Value(v) => spans.extend(written_span(v, t.key(name).and_then(|k| k.span()))),
            Item::Table(sub) => spans.extend(table_spans(sub)),
            Item::ArrayOfTables(a) => spans.extend(a.iter().flat_map(table_spans)),
        }
    }
    spans
}

/// `span` widened to whole lines (a TOML item owns its lines: two cannot share one outside
/// an inline table, and those are blanked whole).
fn whole_lines(text: &str, span: Range<usize>) -> Range<usize> {
    let start = text[..span.start.min(text.len())].rfind('\n').map_or(0, |i| i + 1);
    let end = span.end.min(text.len());
    let end = text[end..].find('\n').map_or(text.len(), |i| end + i);
    start..end
}

/// Replaces `span` of `text` by spaces (newlines kept, one space per byte, so every other
/// offset is unchanged). False when there was nothing left to blank there.
fn blank_out(text: &mut String, span: Range<usize>) -> bool {
    let old = &text[span.clone()];
    if old.trim().is_empty() {
        return false;
    }
    let blank: String = old.chars().map(|c| if c == '\n' { "\n".to_owned() } else { " ".repeat(c.len_utf8()) }).collect();
    text.replace_range(span, &blank);
    true
}

/// One step of a dotted key: `name` or `[index]`.
enum KeyStep<'a> {
    Name(&'a str),
    Index(usize),
}

/// `a.b[2][0]` → `a`, `b`, `[2]`, `[0]`.
fn key_steps(key: &str) -> Vec<KeyStep<'_>> {
    let mut steps = Vec::new();
    for part in key.split('.') {
        let mut pieces = part.split('[');
        if let Some(name) = pieces.next().filter(|n| !n.is_empty()) {
            steps.push(KeyStep::Name(name));
        }
        steps.extend(pieces.filter_map(|p| p.trim_end_matches(']').parse().ok()).map(KeyStep::Index));
    }
    steps
}

/// A node of the parsed document while following a dotted key.
#[derive(Clone, Copy)]
enum Node<'a> {
    Item(&'a Item),
    Value(&'a toml_edit::Value),
    Table(&'a toml_edit::Table),
}

impl<'a> Node<'a> {
    fn child(self, step: &KeyStep<'_>) -> Option<Node<'a>> {
        match (step, self) {
            (KeyStep::Name(n), Node::Item(i)) => i.as_table_like()?.get(n).map(Node::Item),
            (KeyStep::Name(n), Node::Value(v)) => v.as_inline_table()?.get(n).map(Node::Value),
            (KeyStep::Name(n), Node::Table(t)) => t.get(n).map(Node::Item),
            (KeyStep::Index(i), Node::Item(Item::ArrayOfTables(a))) => a.get(*i).map(Node::Table),
            (KeyStep::Index(i), Node::Item(Item::Value(v)) | Node::Value(v)) => v.as_array()?.get(*i).map(Node::Value),
            (KeyStep::Index(_), _) => None,
        }
    }

    /// Where it starts in the file: a value's first character, a table's header.
    fn start(self) -> Option<usize> {
        match self {
            Node::Item(i) => i.span(),
            Node::Value(v) => v.span(),
            Node::Table(t) => t.span(),
        }
        .map(|s| s.start)
    }
}

/// Where the dotted `key` is set in the TOML `text` (or the nearest table above it that is),
/// for a problem found after loading (a file the value names cannot be read, say).
pub fn locate_key(text: &str, key: &str) -> Option<TextPos> {
    locate(text, &ImDocument::parse(text).ok()?, key)
}

/// Where `key` is set in the file, or the nearest table above it that is.
fn locate(text: &str, doc: &ImDocument<&str>, key: &str) -> Option<TextPos> {
    let mut node = Node::Item(doc.as_item());
    let mut found = None;
    for step in key_steps(key) {
        let Some(next) = node.child(&step) else { break };
        node = next;
        found = node.start().or(found);
    }
    found.map(|o| text_pos(text, o))
}

/// Best effort for a syntax error: the dotted key on the line of `offset` (`[section]` +
/// `key = …`).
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
    #[serde(deny_unknown_fields, default)]
    struct Inner {
        gain: f64,
        lo: f64,
        hi: f64,
    }
    impl Default for Inner {
        fn default() -> Self {
            Self { gain: 1.0, lo: 0.0, hi: 10.0 }
        }
    }
    #[derive(Debug, Default, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    struct Outer {
        ctl: Inner,
    }
    impl Validate for Outer {
        fn check(&self, _key: &str, errors: &mut ConfigErrors) {
            errors.check(ConfigError::positive("ctl", "gain", self.ctl.gain));
            if self.ctl.hi <= self.ctl.lo {
                errors.push(ConfigError::new("ctl.hi", format!("must be above lo ({})", self.ctl.lo)));
            }
        }
    }

    fn errors_of(text: &str) -> ConfigErrors {
        parse_toml::<Outer>(text, "test").unwrap_err()
    }

    /// (key, line, column) of each problem, in the order reported.
    fn places(e: &ConfigErrors) -> Vec<(&str, usize, usize)> {
        e.iter().map(|e| (e.key.as_str(), e.at.map_or(0, |p| p.line), e.at.map_or(0, |p| p.column))).collect()
    }

    #[test]
    fn every_kind_of_problem_in_one_file_is_reported_with_its_place() {
        // GIVEN a range error, an unknown key, a type error and a cross-field error, one a line.
        let text = "[ctl]\ngain = -1.0\ngian = 2.0\nlo = \"low\"\nhi = -5\n";
        let e = errors_of(text);
        // THEN all four, in file order, each at its value (or its key, when the key is unknown).
        assert_eq!(places(&e), [("ctl.gain", 2, 8), ("ctl.gian", 3, 1), ("ctl.lo", 4, 6), ("ctl.hi", 5, 6)], "{e}");
        assert!(e.iter().nth(1).unwrap().reason.contains("unknown field `gian`"), "{e}");
        assert!(e.iter().nth(2).unwrap().reason.contains("invalid type"), "{e}");
        // The cross-field check judged `lo` at its default (0): `lo` itself was rejected.
        assert!(e.iter().nth(3).unwrap().reason.contains("above lo (0)"), "{e}");
        assert_eq!(
            e.listing("f.toml").lines().next().unwrap(),
            "f.toml: line 2, column 8: `ctl.gain`: must be a finite number > 0, got -1"
        );
    }

    #[test]
    fn a_mistyped_header_with_a_comment_is_named_alone() {
        // At the name in the header, column 2.
        let e = errors_of("[ctrl]   # the controller\ngain = 1.0\n");
        assert_eq!(places(&e), [("ctrl", 1, 2)], "{e}");
        // Its sub-table is the same mistake, not a second one.
        let e = errors_of("[ctrl]\ngain = 1.0\n[ctrl.sub]\nx = 1\n[ctl]\ngain = 0\n");
        assert_eq!(places(&e), [("ctrl", 1, 2), ("ctl.gain", 6, 8)], "{e}");
    }

    #[test]
    fn a_mistyped_table_made_by_dotted_keys_or_a_sub_table_is_named_alone() {
        // Dotted keys: `ctrl` is a table no header names.
        let e = errors_of("ctl.gain = -1\nctrl.x = 1\nctrl.y = 2\n");
        assert_eq!(places(&e), [("ctl.gain", 1, 12), ("ctrl", 2, 1)], "{e}");
        // Only a sub-table's header names `ctrl`.
        let e = errors_of("[ctrl.sub]\nx = 1\n[ctl]\ngain = 0\n");
        assert_eq!(places(&e), [("ctrl", 1, 2), ("ctl.gain", 4, 8)], "{e}");
    }

    #[test]
    fn a_cross_field_check_on_a_key_not_in_the_file_points_at_its_table() {
        let e = errors_of("# header\n[ctl]\nlo = 20\n");
        assert_eq!(places(&e), [("ctl.hi", 2, 1)], "{e}");
    }

    #[test]
    fn a_key_is_located_after_loading_too() {
        let text = "# x\n[ctl]\nhi = [1, 2]\n";
        assert_eq!(locate_key(text, "ctl.hi[1]"), Some(TextPos { line: 3, column: 10 }));
        assert_eq!(locate_key(text, "ctl.lo"), Some(TextPos { line: 2, column: 1 }), "not set: its table");
        assert_eq!(locate_key(text, "other.x"), None);
    }

    #[test]
    fn a_syntax_error_is_the_only_one_and_has_its_place() {
        let e = errors_of("[ctl]\ngain = -1\nlo = = 2\ngian = 1\n");
        assert_eq!(e.len(), 1, "{e}");
        assert_eq!(e.first().unwrap().key, "ctl.lo");
        assert_eq!(e.first().unwrap().at.map(|p| p.line), Some(3), "{e}");
    }

    #[test]
    fn an_inline_table_names_the_inner_key() {
        let e = errors_of("ctl = { gain = 1, gian = 2 }\n");
        assert_eq!(places(&e), [("ctl.gian", 1, 19)], "{e}");
    }

    #[test]
    fn a_valid_file_parses() {
        let o = parse_toml::<Outer>("[ctl]\ngain = 2\nlo = 1\nhi = 3\n", "test").unwrap();
        assert_eq!((o.ctl.gain, o.ctl.lo, o.ctl.hi), (2.0, 1.0, 3.0));
    }
}
