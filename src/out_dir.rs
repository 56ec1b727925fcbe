//! An output directory that a command rewrites on every run (`boxtrack sim --out`): after a
//! run it holds only that run's files, and nothing the command did not write is touched.
//!
//! Owns: the manifest (`MANIFEST`: one path a line, relative to the directory) of the files
//! the last run wrote there. Opening the directory removes the files the manifest lists (and
//! the sub-directories this leaves empty), so `sim --compare` after a plain `sim` leaves none
//! of the plain run's top-level files, and a plain `sim` after `--compare` none of the
//! variants' directories. Each file is listed before it is written, so a run that fails half
//! way still leaves a manifest of what it wrote. A file the manifest does not list (the
//! user's own, or one written before the manifest existed) is never removed.
//! Must never: follow a listed path out of the directory (absolute, `..`), or remove a
//! directory that is not empty.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Component, Path, PathBuf};

/// The manifest's name in the directory.
pub const MANIFEST: &str = "boxtrack-files.txt";

/// An output directory opened for one run.
pub struct OutDir {
    root: PathBuf,
    manifest: File,
}

impl OutDir {
    /// Creates `root` if needed and removes what the previous run listed there.
    pub fn open(root: &Path) -> io::Result<Self> {
        fs::create_dir_all(root)?;
        remove_listed(root)?;
        let manifest = File::create(root.join(MANIFEST))?;
        Ok(Self { root: root.to_owned(), manifest })
    }

    /// Writes `text` to `relative` (sub-directories made as needed); the path written.
    pub fn write(&mut self, relative: &str, text: &str) -> io::Result<PathBuf> {
        let rel = inside(relative)
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, format!("{relative:?} is not a path inside the output directory")))?;
        writeln!(self.manifest, "{relative}")?;
        let path = self.root.join(rel);
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent)?;
        }
        fs::write(&path, text)?;
        Ok(path)
    }
}

/// Removes the files the manifest in `root` lists, then their directories while empty.
fn remove_listed(root: &Path) -> io::Result<()> {
    let listed = match fs::read_to_string(root.join(MANIFEST)) {
        Ok(text) => text,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e),
    };
    for rel in listed.lines().filter_map(inside) {
        match fs::remove_file(root.join(rel)) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => return Err(e),
            _ => {}
        }
        // Innermost first; `remove_dir` refuses a directory that still holds anything.
        for dir in rel.ancestors().skip(1).filter(|d| !d.as_os_str().is_empty()) {
            if fs::remove_dir(root.join(dir)).is_err() {
                break;
            }
        }
    }
    Ok(())
}

/// `line` as a path that stays inside the directory (plain names only), or None.
fn inside(line: &str) -> Option<&Path> {
    let p = Path::new(line);
    (!line.is_empty() && p.components().all(|c| matches!(c, Component::Normal(_)))).then_some(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("boxtrack-outdir-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// The files under `dir`, relative, sorted.
    fn files(dir: &Path) -> Vec<String> {
        fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) {
            for e in fs::read_dir(dir).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    walk(root, &p, out);
                } else {
                    out.push(p.strip_prefix(root).unwrap().display().to_string());
                }
            }
        }
        let mut out = Vec::new();
        walk(dir, dir, &mut out);
        out.sort();
        out
    }

    #[test]
    fn a_run_leaves_only_its_own_files_and_never_touches_others() {
        // GIVEN a first run's files, and a file of the user's.
        let dir = scratch("fresh");
        fs::write(dir.join("notes.txt"), "mine").unwrap();
        let mut first = OutDir::open(&dir).unwrap();
        first.write("a.csv", "1").unwrap();
        first.write("v1/a.csv", "1").unwrap();
        first.write("v1/fig.svg", "1").unwrap();
        drop(first);
        // WHEN a second run writes other files.
        let mut second = OutDir::open(&dir).unwrap();
        second.write("b.svg", "2").unwrap();
        drop(second);
        // THEN only the second run's files, the manifest and the user's file remain; the
        // emptied sub-directory is gone.
        assert_eq!(files(&dir), ["b.svg", MANIFEST, "notes.txt"]);
        assert!(!dir.join("v1").exists());
        assert_eq!(fs::read_to_string(dir.join("notes.txt")).unwrap(), "mine");
    }

    #[test]
    fn a_listed_directory_holding_a_users_file_is_kept() {
        let dir = scratch("keep");
        let mut first = OutDir::open(&dir).unwrap();
        first.write("v1/a.csv", "1").unwrap();
        drop(first);
        fs::write(dir.join("v1/mine.txt"), "mine").unwrap();
        drop(OutDir::open(&dir).unwrap());
        assert_eq!(files(&dir), [MANIFEST, "v1/mine.txt"]);
    }

    #[test]
    fn a_manifest_cannot_reach_outside_the_directory() {
        let dir = scratch("escape");
        let outside = dir.join("outside.txt");
        fs::write(&outside, "keep").unwrap();
        let sub = dir.join("out");
        fs::create_dir_all(&sub).unwrap();
        fs::write(sub.join(MANIFEST), format!("../outside.txt\n{}\n", outside.display())).unwrap();
        let mut out = OutDir::open(&sub).unwrap();
        assert!(outside.exists(), "a listed path outside the directory was removed");
        assert!(out.write("../x.svg", "no").is_err());
        assert!(out.write("/tmp/x.svg", "no").is_err());
    }
}
