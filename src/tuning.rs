//! Which configuration keys are tuning, and which a user knows.
//!
//! Owns: the one list of tuning keys ([`TUNING_KEYS`]) and of the user's keys in the same
//! sections ([`USER_KEYS`]), and finding the tuning keys a TOML document sets
//! ([`tuning_overrides`]). Must never: hold the defaults themselves (those are
//! `EstimatorConfig::default()` and `ControllerConfig::default()`).
//!
//! boxtrack flies one configuration, the one `boxtrack envelope` measures: the estimator's and
//! controller's defaults. A scenario or a run configuration says only what its user knows —
//! the camera's intrinsics and mount, the target's class and nominal size, d_exp, the
//! vehicle's limits (`[envelope]`) — and a file that sets a tuning key flies something that was
//! not measured: the shipped configs and scenarios hold none (a test checks), and
//! `boxtrack check-config` warns about each one a user's file sets.
//!
//! Keys are dotted paths from the document's root, the same in a scenario and in a run
//! configuration (`estimator.r_diag`, `controller.angle_law.gain_mps_per_rad`). An entry
//! covers the key itself and everything below it (`estimator.adaptive_q` covers
//! `estimator.adaptive_q.nis_gain`). Every key of `[estimator]` and `[controller]` is in
//! exactly one of the two lists (tested against the serialised defaults, so a new field must
//! be classified).

/// The tuning keys: the estimator's noise model, gains, gates and heuristics, and the
/// controller's gains and laws.
pub const TUNING_KEYS: &[&str] = &[
    // The estimator: frame, measurement model and noise.
    "estimator.frame",
    "estimator.area_measurement",
    "estimator.r_area",
    "estimator.edge_noise_px",
    "estimator.box_deroll",
    "estimator.r_diag",
    // Process noise and its adaptation.
    "estimator.q0_diag",
    "estimator.q_reference_dt_s",
    "estimator.process_noise",
    "estimator.feature_noise_rel",
    "estimator.vertical_accel_rel",
    "estimator.adaptive_q",
    "estimator.adaptive_r",
    "estimator.manoeuvre",
    "estimator.sigma",
    // Gating, re-initialisation, coasting.
    "estimator.reinit_after_rejected",
    "estimator.coast_fuse_rc",
    "estimator.nis_gate_box",
    "estimator.nis_inflate_max",
    "estimator.max_dt_s",
    "estimator.max_coast_s",
    "estimator.rates",
    "estimator.velocity_confident_std_mps",
    "estimator.x3_min_per_m",
    "estimator.init_x3_rel_std",
    "estimator.init_velocity_std_mps",
    // The target model's shape and heading heuristics (its size is the user's).
    "estimator.target.shape",
    "estimator.size",
    "estimator.target.heading_min_speed_mps",
    "estimator.target.heading_baseline_m",
    "estimator.target.heading_std_deg",
    "estimator.target.heading_velocity_std_deg",
    "estimator.target.heading_std_unknown_deg",
    "estimator.target.heading_from_aspect",
    "estimator.target.heading_rate_std_dps",
    "estimator.target.heading_turn_radius_m",
    "estimator.target.heading_velocity_snr",
    "estimator.target.heading_velocity_min_age_s",
    // The controller's gains and laws.
    "controller.gain_lambda_per_s",
    "controller.feed_forward",
    "controller.max_feedback_speed_mps",
    "controller.rank_tol_rel",
    "controller.angle_law.enabled",
    "controller.angle_law.gain_mps_per_rad",
    "controller.angle_law.max_mps",
    "controller.angle_law.min_target_speed_mps",
    "controller.keep_out",
    "controller.closing_gate",
    "controller.standoff_sigmas",
];

/// The keys of `[estimator]` and `[controller]` that say what the user knows: the target's
/// nominal size, the physical bounds of a real target (the divergence guard), the distance
/// to hold, where in the image to hold the target, which degrees of freedom the vehicle and
/// camera realise, and which side of the target to fly on.
pub const USER_KEYS: &[&str] = &[
    "estimator.target.length_m",
    "estimator.target.width_m",
    "estimator.target.height_m",
    "estimator.guard",
    "controller.d_exp_m",
    "controller.x1_star",
    "controller.x2_star",
    "controller.dofs",
    "controller.angle_law.side",
];

fn covered(key: &str, list: &[&str]) -> bool {
    list.iter().any(|e| key == *e || key.strip_prefix(e).is_some_and(|rest| rest.starts_with('.')))
}

/// Whether `key` (dotted, from the root) is a tuning key.
pub fn is_tuning(key: &str) -> bool {
    covered(key, TUNING_KEYS)
}

/// Whether `key` is one of the user's keys of `[estimator]` / `[controller]`.
pub fn is_user(key: &str) -> bool {
    covered(key, USER_KEYS)
}

/// Every leaf key of a TOML table, dotted from the root (arrays are leaves).
pub fn leaf_keys(table: &toml::Table) -> Vec<String> {
    fn walk(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
        for (k, v) in t {
            let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
            match v {
                toml::Value::Table(inner) => walk(&key, inner, out),
                _ => out.push(key),
            }
        }
    }
    let mut out = Vec::new();
    walk("", table, &mut out);
    out
}

/// The tuning keys a TOML document sets, sorted (none for a document that does
/// not parse: its parser reports that).
pub fn tuning_overrides(text: &str) -> Vec<String> {
    match text.parse::<toml::Table>() {
        Ok(t) => leaf_keys(&t).into_iter().filter(|k| is_tuning(k)).collect(),
        Err(_) => Vec::new(),
    }
}

/// The warning `check-config` (and `sim` for a scenario file) prints for one override.
pub fn warning(what: &str, key: &str) -> String {
    format!(
        "warning: {what}: `{key}` overrides a tuning default: this flies a configuration that \
         `boxtrack envelope` did not measure (the defaults are; docs/envelope.md)"
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::ControllerConfig;
    use crate::estimator::EstimatorConfig;

    #[test]
    fn every_estimator_and_controller_key_is_classified_once() {
        let mut doc = toml::Table::new();
        doc.insert("estimator".into(), toml::Value::try_from(EstimatorConfig::default()).unwrap());
        doc.insert("controller".into(), toml::Value::try_from(ControllerConfig::default()).unwrap());
        let keys = leaf_keys(&doc);
        assert!(keys.len() > 40, "{keys:?}");
        for k in &keys {
            assert!(is_tuning(k) != is_user(k), "`{k}` must be in exactly one of TUNING_KEYS and USER_KEYS");
        }
        for e in TUNING_KEYS.iter().chain(USER_KEYS) {
            assert!(keys.iter().any(|k| k == e || k.starts_with(&format!("{e}."))), "`{e}` is not a key of the configuration");
        }
    }

    #[test]
    fn overrides_are_found_in_tables_and_dotted_keys() {
        let text = "[estimator]\nr_diag = [1, 1, 1, 1, 1, 1]\nadaptive_q.nis_gain = 0.1\n[estimator.target]\nlength_m = 4.0\nshape = \"flat\"\n\
                    [controller]\nd_exp_m = 6.0\nangle_law = { gain_mps_per_rad = 2.0, side = \"right\" }\n[envelope]\nmin_altitude_m = 2.0\n";
        let mut found = tuning_overrides(text);
        found.sort();
        assert_eq!(
            found,
            ["controller.angle_law.gain_mps_per_rad", "estimator.adaptive_q.nis_gain", "estimator.r_diag", "estimator.target.shape"]
        );
        assert!(tuning_overrides("[camera.mount]\npitch_up_deg = -30.0\n").is_empty());
        assert!(!is_tuning("estimator.target.length_m") && !is_tuning("estimator.r_diagonal"));
    }
}
