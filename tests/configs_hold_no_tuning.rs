//! A shipped configuration or scenario says only what its user knows (camera, mount, target
//! class and size, d_exp, the vehicle's limits): no key of `boxtrack::tuning::TUNING_KEYS`.
//! The defaults are the one configuration `boxtrack envelope` measures; a file that tunes
//! flies something else. `check-config` warns about every tuning key of a user's file.

use std::path::{Path, PathBuf};
use std::process::Command;

fn toml_files(dir: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(dir);
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn no_shipped_config_or_scenario_holds_a_tuning_key() {
    let files: Vec<PathBuf> = ["configs", "configs/scenarios", "sitl/tests/scenarios"].iter().flat_map(|d| toml_files(d)).collect();
    assert!(files.len() >= 14, "{files:?}");
    let mut found = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        text.parse::<toml::Table>().unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        for key in boxtrack::tuning::tuning_overrides(&text) {
            found.push(format!("{}: {key}", f.display()));
        }
    }
    assert!(found.is_empty(), "tuning keys in shipped files (the defaults are what flies):\n{}", found.join("\n"));
}

#[test]
fn check_config_warns_about_every_tuning_override_and_nothing_else() {
    let dir = std::env::temp_dir().join(format!("boxtrack-tuning-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tuned.toml");
    std::fs::write(
        &path,
        "[camera.mount]\npitch_up_deg = -30.0\n[estimator]\nr_diag = [20, 20, 500, 1e-4, 1e-4, 1e-4]\ncoast_fuse_rc = true\n\
         [estimator.target]\nlength_m = 4.2\nshape = \"flat\"\n[controller]\nd_exp_m = 8.0\n[controller.angle_law]\ngain_mps_per_rad = 2.0\n",
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_boxtrack")).arg("check-config").arg(&path).output().unwrap();
    assert!(out.status.success(), "a tuned file is valid: {}", String::from_utf8_lossy(&out.stderr));
    let stderr = String::from_utf8(out.stderr).unwrap();
    let warned: Vec<&str> = stderr.lines().filter(|l| l.starts_with("warning:")).collect();
    for key in ["estimator.r_diag", "estimator.coast_fuse_rc", "estimator.target.shape", "controller.angle_law.gain_mps_per_rad"] {
        assert!(warned.iter().any(|l| l.contains(&format!("`{key}`"))), "no warning for {key}: {stderr}");
    }
    assert_eq!(warned.len(), 4, "only the tuning keys: {stderr}");
    // The shipped configs give none.
    for f in toml_files("configs") {
        let out = Command::new(env!("CARGO_BIN_EXE_boxtrack")).arg("check-config").arg(&f).output().unwrap();
        assert!(out.status.success(), "{}: {}", f.display(), String::from_utf8_lossy(&out.stderr));
        assert!(!String::from_utf8_lossy(&out.stderr).contains("warning:"), "{}", f.display());
    }
    std::fs::remove_dir_all(&dir).ok();
}
