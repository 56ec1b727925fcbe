//! The pinhole camera: intrinsics, pixel ↔ normalised coordinates, bounding boxes.
//!
//! Owns: the mapping between pixels and the normalised image plane, and the box type every
//! detection source produces. Must never: know about frames other than the camera's own,
//! or about where a box came from.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, ConfigErrors, Validate};
use crate::geometry::{CameraMount, ImageFeature};

/// Pinhole intrinsics and image size. Defaults are the paper's: K = [[381.36, 0, 320.5],
/// [0, 381.36, 240.5], [0, 0, 1]], 640 × 480.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Focal length along x (px).
    pub fx: f64,
    /// Focal length along y (px).
    pub fy: f64,
    /// Principal point x (px).
    pub cu: f64,
    /// Principal point y (px).
    pub cv: f64,
    /// Image width (px).
    pub width_px: u32,
    /// Image height (px).
    pub height_px: u32,
}

impl Default for Intrinsics {
    fn default() -> Self {
        Self { fx: 381.36, fy: 381.36, cu: 320.5, cv: 240.5, width_px: 640, height_px: 480 }
    }
}

impl Validate for Intrinsics {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::positive(key, "fx", self.fx));
        errors.check(ConfigError::positive(key, "fy", self.fy));
        errors.check(ConfigError::finite(key, "cu", self.cu));
        errors.check(ConfigError::finite(key, "cv", self.cv));
        if self.width_px == 0 || self.height_px == 0 {
            errors.push(ConfigError::new(format!("{key}.width_px"), "image size must be non-zero"));
        }
    }
}

impl Intrinsics {
    /// Pixel → normalised image coordinates `(x1, x2) = ((u - cu)/fx, (v - cv)/fy)`.
    pub fn normalise(&self, u_px: f64, v_px: f64) -> (f64, f64) {
        ((u_px - self.cu) / self.fx, (v_px - self.cv) / self.fy)
    }

    /// Normalised → pixel coordinates.
    pub fn to_pixels(&self, x1: f64, x2: f64) -> (f64, f64) {
        (self.fx * x1 + self.cu, self.fy * x2 + self.cv)
    }

    /// Projects a point in camera axes (m) to pixels; `None` if it is not in front.
    pub fn project(&self, p_c_m: &Vector3<f64>) -> Option<(f64, f64)> {
        if p_c_m.z <= 1e-9 {
            return None;
        }
        Some(self.to_pixels(p_c_m.x / p_c_m.z, p_c_m.y / p_c_m.z))
    }

    /// Horizontal field of view (rad).
    pub fn hfov_rad(&self) -> f64 {
        2.0 * (self.width_px as f64 / (2.0 * self.fx)).atan()
    }

    /// The feature (normalised centre, area in px²) of a box.
    pub fn feature(&self, b: &BoxPx) -> ImageFeature {
        let (x1, x2) = self.normalise(b.centre_u(), b.centre_v());
        ImageFeature { x1, x2, area_px2: b.area_px2() }
    }
}

/// An axis-aligned bounding box in pixels, `(x0, y0)` top-left and `(x1, y1)` bottom-right.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxPx {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl BoxPx {
    pub fn centre_u(&self) -> f64 {
        0.5 * (self.x0 + self.x1)
    }
    pub fn centre_v(&self) -> f64 {
        0.5 * (self.y0 + self.y1)
    }
    pub fn width_px(&self) -> f64 {
        self.x1 - self.x0
    }
    pub fn height_px(&self) -> f64 {
        self.y1 - self.y0
    }
    pub fn area_px2(&self) -> f64 {
        self.width_px() * self.height_px()
    }
    /// Finite, with positive width and height.
    pub fn is_well_formed(&self) -> bool {
        [self.x0, self.y0, self.x1, self.y1].iter().all(|v| v.is_finite())
            && self.x1 > self.x0
            && self.y1 > self.y0
    }
    /// The box clipped to a `width × height` image, as a detector reports a box that is
    /// partly outside; `None` if nothing of it is inside.
    pub fn clipped(&self, width_px: f64, height_px: f64) -> Option<BoxPx> {
        let b = BoxPx {
            x0: self.x0.max(0.0),
            y0: self.y0.max(0.0),
            x1: self.x1.min(width_px),
            y1: self.y1.min(height_px),
        };
        b.is_well_formed().then_some(b)
    }
    /// Whether the box touches the image border (within `margin_px`).
    pub fn touches_border(&self, width_px: f64, height_px: f64, margin_px: f64) -> bool {
        self.x0 <= margin_px
            || self.y0 <= margin_px
            || self.x1 >= width_px - margin_px
            || self.y1 >= height_px - margin_px
    }
}

/// How the camera is fixed to the body, as configured (`[camera.mount]` in a run
/// configuration, `[mount]` in a scenario): a forward camera tilted about the body's y axis,
/// at a lever arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct MountConfig {
    /// Tilt of the optical axis above the body's forward axis (deg); −90 looks straight
    /// down. Default 0.
    pub pitch_up_deg: f64,
    /// Optical centre from the vehicle's reference point, body FRD (m). Default 0.
    pub lever_b_m: [f64; 3],
}

impl Validate for MountConfig {
    fn check(&self, key: &str, errors: &mut ConfigErrors) {
        errors.check(ConfigError::in_range(key, "pitch_up_deg", self.pitch_up_deg, -90.0, 90.0));
        if !self.lever_b_m.iter().all(|v| v.is_finite() && v.abs() <= 10.0) {
            errors.push(ConfigError::new(ConfigError::key(key, "lever_b_m"), "must be 3 finite numbers within ±10 m"));
        }
    }
}

impl MountConfig {
    pub fn mount(&self) -> CameraMount {
        CameraMount::forward(self.pitch_up_deg.to_radians(), Vector3::from(self.lever_b_m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalise_and_back() {
        let k = Intrinsics::default();
        let (x1, x2) = k.normalise(400.0, 100.0);
        let (u, v) = k.to_pixels(x1, x2);
        assert!((u - 400.0).abs() < 1e-12 && (v - 100.0).abs() < 1e-12);
        assert!(k.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn clipping_keeps_the_inside() {
        let b = BoxPx { x0: -10.0, y0: 20.0, x1: 100.0, y1: 500.0 };
        let c = b.clipped(640.0, 480.0).unwrap();
        assert_eq!(c, BoxPx { x0: 0.0, y0: 20.0, x1: 100.0, y1: 480.0 });
        assert!(BoxPx { x0: 700.0, y0: 0.0, x1: 800.0, y1: 10.0 }.clipped(640.0, 480.0).is_none());
        assert!(!BoxPx { x0: 1.0, y0: 1.0, x1: 1.0, y1: 2.0 }.is_well_formed());
    }
}
