//! Frames, rotations and the level virtual camera.
//!
//! Owns: the frame conventions of boxtrack and every rotation between them.
//! Must never: know about MAVLink, sockets, files or clocks.
//!
//! # Conventions
//! - World `n`: the autopilot's local NED (metres). Body `b`: FRD.
//! - Camera `c`: OpenCV axes (x right, y down, z along the optical axis).
//! - Level virtual camera `v`: the camera with the vehicle's yaw but zero roll and pitch,
//!   `R_nv = Rz(yaw) R_bc` (DESIGN.md, "Frames and conventions").
//! - `R_ab` maps a vector's coordinates in frame `b` into frame `a`: `v_a = R_ab v_b`.
#![allow(non_snake_case)]

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Rotation about the world down axis by `yaw` (rad), i.e. `Rz(yaw)`.
pub fn rot_z(yaw_rad: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_rad)
}

/// Body → NED rotation from ZYX Euler angles (rad), as MAVLink `ATTITUDE` reports them.
pub fn R_nb_from_euler(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> Rotation3<f64> {
    Rotation3::from_euler_angles(roll_rad, pitch_rad, yaw_rad)
}

/// Camera → body rotation of a camera looking along the body's x axis (forward).
pub fn R_bc_forward() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 0.0, 1.0, //
        1.0, 0.0, 0.0, //
        0.0, 1.0, 0.0,
    ))
}

/// How the camera is fixed to the body: its rotation and lever arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraMount {
    /// Camera → body rotation.
    pub R_bc: Rotation3<f64>,
    /// Camera optical centre in body axes, from the vehicle's reference point (m).
    pub lever_b_m: Vector3<f64>,
}

impl CameraMount {
    /// A camera looking forward, tilted up by `pitch_up_rad` (negative looks down),
    /// at `lever_b_m` from the vehicle's reference point.
    pub fn forward(pitch_up_rad: f64, lever_b_m: Vector3<f64>) -> Self {
        // Pitching the camera up is a rotation about the body y axis by +pitch.
        let R_b_tilt = Rotation3::from_axis_angle(&Vector3::y_axis(), pitch_up_rad);
        Self { R_bc: R_b_tilt * R_bc_forward(), lever_b_m }
    }
}

impl Default for CameraMount {
    fn default() -> Self {
        Self::forward(0.0, Vector3::zeros())
    }
}

/// The frame the estimator and controller work in (DESIGN.md: level is the product's
/// default; `camera` is the paper's formulation, kept to compare against).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Frame {
    /// Level virtual camera: the vehicle's yaw, zero roll and pitch.
    #[default]
    Level,
    /// The real camera at the vehicle's attitude (the paper).
    Camera,
}

/// Pose and motion of the vehicle at one instant: the common language of the link, the
/// simulator and the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Position of the vehicle reference point in NED (m).
    pub r_ned_m: Vector3<f64>,
    /// Velocity in NED (m/s).
    pub v_ned_mps: Vector3<f64>,
    /// Attitude, body → NED.
    pub q_nb: UnitQuaternion<f64>,
    /// Angular velocity of the body in body axes (rad/s), as `ATTITUDE` reports it.
    pub w_b_radps: Vector3<f64>,
}

impl VehicleState {
    pub fn is_finite(&self) -> bool {
        self.r_ned_m.iter().all(|v| v.is_finite())
            && self.v_ned_mps.iter().all(|v| v.is_finite())
            && self.q_nb.coords.iter().all(|v| v.is_finite())
            && self.w_b_radps.iter().all(|v| v.is_finite())
    }

    /// (roll, pitch, yaw) in rad.
    pub fn euler_rad(&self) -> (f64, f64, f64) {
        self.q_nb.euler_angles()
    }

    /// Yaw (rad), ZYX convention.
    pub fn yaw_rad(&self) -> f64 {
        self.euler_rad().2
    }

    /// Rate of change of the ZYX yaw angle (rad/s) from the body rates.
    pub fn yaw_rate_radps(&self) -> f64 {
        let (roll, pitch, _) = self.euler_rad();
        let (q, r) = (self.w_b_radps.y, self.w_b_radps.z);
        (q * roll.sin() + r * roll.cos()) / pitch.cos().max(1e-6)
    }
}

/// Level camera → NED rotation for a vehicle with `yaw_rad`: `R_nv = Rz(yaw) R_bc`.
pub fn R_nv(yaw_rad: f64, mount: &CameraMount) -> Rotation3<f64> {
    rot_z(yaw_rad) * mount.R_bc
}

/// Real camera → NED rotation: `R_nc = R_nb R_bc`.
pub fn R_nc(vehicle: &VehicleState, mount: &CameraMount) -> Rotation3<f64> {
    vehicle.q_nb.to_rotation_matrix() * mount.R_bc
}

/// What the estimator needs to know of the camera, expressed in the estimator's frame `e`
/// (the level or the real camera).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraKinematics {
    /// Estimator frame → NED.
    pub R_ne: Rotation3<f64>,
    /// Camera linear velocity in `e` axes (m/s).
    pub v_e_mps: Vector3<f64>,
    /// Angular velocity of frame `e` in `e` axes (rad/s).
    pub w_e_radps: Vector3<f64>,
    /// Camera optical centre in NED (m).
    pub r_c_ned_m: Vector3<f64>,
}

/// The camera's pose and twist in the chosen frame, from the vehicle's state.
pub fn camera_kinematics(frame: Frame, vehicle: &VehicleState, mount: &CameraMount) -> CameraKinematics {
    let R_nb = vehicle.q_nb.to_rotation_matrix();
    let lever_n = R_nb * mount.lever_b_m;
    let r_c_ned_m = vehicle.r_ned_m + lever_n;
    // Velocity of the optical centre: vehicle velocity plus the lever arm's rotation.
    let v_c_ned = vehicle.v_ned_mps + R_nb * vehicle.w_b_radps.cross(&mount.lever_b_m);
    match frame {
        Frame::Level => {
            let R_nv = R_nv(vehicle.yaw_rad(), mount);
            // The level frame turns only about world down, at the yaw rate.
            let w_n = Vector3::new(0.0, 0.0, vehicle.yaw_rate_radps());
            CameraKinematics {
                R_ne: R_nv,
                v_e_mps: R_nv.inverse() * v_c_ned,
                w_e_radps: R_nv.inverse() * w_n,
                r_c_ned_m,
            }
        }
        Frame::Camera => {
            let R_nc = R_nb * mount.R_bc;
            CameraKinematics {
                R_ne: R_nc,
                v_e_mps: R_nc.inverse() * v_c_ned,
                w_e_radps: mount.R_bc.inverse() * vehicle.w_b_radps,
                r_c_ned_m,
            }
        }
    }
}

/// Real camera → estimator frame rotation `R_ec` (identity in `camera` mode).
pub fn R_ec(frame: Frame, vehicle: &VehicleState, mount: &CameraMount) -> Rotation3<f64> {
    match frame {
        Frame::Camera => Rotation3::identity(),
        Frame::Level => {
            let R_nv = R_nv(vehicle.yaw_rad(), mount);
            R_nv.inverse() * R_nc(vehicle, mount)
        }
    }
}

/// A normalised image feature: centre `(x1, x2) = (X/Z, Y/Z)` and box area (px²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageFeature {
    pub x1: f64,
    pub x2: f64,
    pub area_px2: f64,
}

/// Maps a feature seen by a camera into a camera rotated by `R_vc` about the same optical
/// centre (the level virtual camera, for `R_vc = R_vn R_nc`).
///
/// The centre maps exactly through the rotation homography: `q = R_vc [x1, x2, 1]`,
/// `(q1/q3, q2/q3)`. The area is scaled by the homography's Jacobian determinant at the
/// centre, `1/q3³` (for equal intrinsics), which is exact for an infinitesimal box and
/// first-order for a real one. Returns `None` when the point falls behind the new camera.
pub fn rotate_feature(f: &ImageFeature, R_vc: &Rotation3<f64>) -> Option<ImageFeature> {
    let q = R_vc * Vector3::new(f.x1, f.x2, 1.0);
    // det(R) = 1, and the Jacobian of p -> (Hp)_{12}/(Hp)_3 at p=[x,y,1] is det(H)/q3^3.
    if !(q.z > 1e-6) {
        return None;
    }
    Some(ImageFeature { x1: q.x / q.z, x2: q.y / q.z, area_px2: f.area_px2 / q.z.powi(3) })
}

/// Wraps an angle to (-π, π].
pub fn wrap_pi(angle_rad: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut a = (angle_rad + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if a <= -std::f64::consts::PI {
        a += two_pi;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn approx(a: &Vector3<f64>, b: &Vector3<f64>, tol: f64) -> bool {
        (a - b).norm() < tol
    }

    #[test]
    fn forward_camera_axes_map_to_body_axes() {
        let R_bc = R_bc_forward();
        assert!(approx(&(R_bc * Vector3::z()), &Vector3::x(), 1e-15)); // optical axis = forward
        assert!(approx(&(R_bc * Vector3::x()), &Vector3::y(), 1e-15)); // image right = body right
        assert!(approx(&(R_bc * Vector3::y()), &Vector3::z(), 1e-15)); // image down = body down
    }

    #[test]
    fn euler_matches_zyx_composition() {
        let (r, p, y) = (0.1, -0.2, 2.0);
        let R = R_nb_from_euler(r, p, y);
        let expect = rot_z(y)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), p)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), r);
        assert!((R.matrix() - expect.matrix()).norm() < 1e-14);
    }

    #[test]
    fn level_camera_sees_yaw_rate_about_its_y_axis() {
        let v = VehicleState {
            r_ned_m: Vector3::zeros(),
            v_ned_mps: Vector3::new(1.0, 0.0, 0.0),
            q_nb: UnitQuaternion::from_euler_angles(0.0, 0.0, FRAC_PI_2),
            w_b_radps: Vector3::new(0.0, 0.0, 0.3),
        };
        let k = camera_kinematics(Frame::Level, &v, &CameraMount::default());
        assert!(approx(&k.w_e_radps, &Vector3::new(0.0, 0.3, 0.0), 1e-12));
        // Facing east, moving north is moving to the camera's left (negative x).
        assert!(approx(&k.v_e_mps, &Vector3::new(-1.0, 0.0, 0.0), 1e-12));
    }

    #[test]
    fn wrap_pi_stays_in_range() {
        for k in -20..20 {
            let a = 0.37 * k as f64;
            let w = wrap_pi(a);
            assert!(w > -std::f64::consts::PI && w <= std::f64::consts::PI);
            assert!(((a - w) / std::f64::consts::TAU).fract().abs() < 1e-9
                || (1.0 - ((a - w) / std::f64::consts::TAU).fract().abs()) < 1e-9);
        }
    }
}
