//! Smart-camera detections: MAVLink CAMERA_TRACKING_IMAGE_STATUS → `Frame`.
//!
//! Owns: the interpretation of the camera's normalised rectangle. Must never: trust a field
//! without checking it (NaN means unknown), or read a clock.
//!
//! The message carries no capture time, so frames are stamped with the receipt time
//! (`TimeSource::Receipt`). A frame has one box when the camera reports ACTIVE tracking of
//! a rectangle (`tracking_mode = RECTANGLE`) with finite corners; a point with a radius
//! becomes the square box around it (radius normalised to the image width); anything else
//! (idle, error, point without radius, NaN corners) is a frame seen without a target.
//! Boxes go through the same checks (finite, well formed, clipped) and counters as JSON ones.

use mavlink::dialects::ardupilotmega::{CameraTrackingMode, CameraTrackingStatusFlags, CAMERA_TRACKING_IMAGE_STATUS_DATA};

use super::json::Validator;
use super::{Candidate, DropReason, Frame, TimeSource};
use crate::camera::BoxPx;

/// The normalised box of a status message, in pixels of a `w × h` image, if it has one.
pub fn box_from_status(s: &CAMERA_TRACKING_IMAGE_STATUS_DATA, w_px: f64, h_px: f64) -> Option<BoxPx> {
    let active = s.tracking_status.contains(CameraTrackingStatusFlags::CAMERA_TRACKING_STATUS_FLAGS_ACTIVE)
        && !s.tracking_status.contains(CameraTrackingStatusFlags::CAMERA_TRACKING_STATUS_FLAGS_ERROR);
    if !active {
        return None;
    }
    let f = |v: f32| v as f64;
    match s.tracking_mode {
        CameraTrackingMode::CAMERA_TRACKING_MODE_RECTANGLE => Some(BoxPx {
            x0: f(s.rec_top_x) * w_px,
            y0: f(s.rec_top_y) * h_px,
            x1: f(s.rec_bottom_x) * w_px,
            y1: f(s.rec_bottom_y) * h_px,
        }),
        CameraTrackingMode::CAMERA_TRACKING_MODE_POINT if s.radius.is_finite() && s.radius > 0.0 => {
            let (u, v, r) = (f(s.point_x) * w_px, f(s.point_y) * h_px, f(s.radius) * w_px);
            Some(BoxPx { x0: u - r, y0: v - r, x1: u + r, y1: v + r })
        }
        _ => None,
    }
}

impl Validator {
    /// A camera status received at `now_unix_s` → a frame (receipt time). Errors only for
    /// time-order problems (a status in the same microsecond as the previous frame).
    pub fn tracking_status(&mut self, s: &CAMERA_TRACKING_IMAGE_STATUS_DATA, now_unix_s: f64) -> Result<Frame, DropReason> {
        let t = (now_unix_s * 1e6).round() / 1e6;
        self.select_sender(None, now_unix_s);
        if let Err(r) = self.check_time(t, now_unix_s) {
            self.counters_mut().frames_dropped[r.index()] += 1;
            return Err(r);
        }
        let (w, h) = self.image_size();
        let mut boxes = Vec::new();
        if let Some(b) = box_from_status(s, w, h) {
            match self.checked_box(b) {
                Ok(bbox) => boxes.push(Candidate { bbox, score: 1.0, class: None, id: None }),
                Err(r) => self.counters_mut().boxes_dropped[r.index()] += 1,
            }
        }
        Ok(self.accept(t, now_unix_s, TimeSource::Receipt, boxes))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::detection::DetectionConfig;
    use mavlink::dialects::ardupilotmega::CameraTrackingTargetData;

    fn status(flags: CameraTrackingStatusFlags, mode: CameraTrackingMode, rect: [f32; 4]) -> CAMERA_TRACKING_IMAGE_STATUS_DATA {
        CAMERA_TRACKING_IMAGE_STATUS_DATA {
            point_x: f32::NAN,
            point_y: f32::NAN,
            radius: f32::NAN,
            rec_top_x: rect[0],
            rec_top_y: rect[1],
            rec_bottom_x: rect[2],
            rec_bottom_y: rect[3],
            tracking_status: flags,
            tracking_mode: mode,
            target_data: CameraTrackingTargetData::CAMERA_TRACKING_TARGET_DATA_IN_STATUS,
        }
    }

    const ACTIVE: CameraTrackingStatusFlags = CameraTrackingStatusFlags::CAMERA_TRACKING_STATUS_FLAGS_ACTIVE;
    const RECT: CameraTrackingMode = CameraTrackingMode::CAMERA_TRACKING_MODE_RECTANGLE;

    #[test]
    fn active_rectangle_becomes_one_box_in_pixels() {
        let mut v = Validator::new(DetectionConfig::default(), &Intrinsics::default());
        let f = v.tracking_status(&status(ACTIVE, RECT, [0.25, 0.5, 0.5, 0.75]), 1000.0).unwrap();
        assert_eq!(f.time_source, TimeSource::Receipt);
        assert_eq!(f.boxes.len(), 1);
        assert_eq!(f.boxes[0].bbox, BoxPx { x0: 160.0, y0: 240.0, x1: 320.0, y1: 360.0 });
    }

    #[test]
    fn idle_error_or_nan_means_no_target() {
        let mut v = Validator::new(DetectionConfig::default(), &Intrinsics::default());
        let idle = CameraTrackingStatusFlags::CAMERA_TRACKING_STATUS_FLAGS_IDLE;
        assert!(v.tracking_status(&status(idle, RECT, [0.2, 0.2, 0.4, 0.4]), 1000.0).unwrap().boxes.is_empty());
        let err = ACTIVE | CameraTrackingStatusFlags::CAMERA_TRACKING_STATUS_FLAGS_ERROR;
        assert!(v.tracking_status(&status(err, RECT, [0.2, 0.2, 0.4, 0.4]), 1001.0).unwrap().boxes.is_empty());
        let nan = status(ACTIVE, RECT, [f32::NAN, 0.2, 0.4, 0.4]);
        assert!(v.tracking_status(&nan, 1002.0).unwrap().boxes.is_empty());
        assert_eq!(v.counters().boxes_dropped(DropReason::NonFinite), 1);
        let point = CameraTrackingMode::CAMERA_TRACKING_MODE_POINT;
        assert!(v.tracking_status(&status(ACTIVE, point, [0.0; 4]), 1003.0).unwrap().boxes.is_empty());
    }

    #[test]
    fn point_with_radius_is_a_square() {
        let mut s = status(ACTIVE, CameraTrackingMode::CAMERA_TRACKING_MODE_POINT, [f32::NAN; 4]);
        (s.point_x, s.point_y, s.radius) = (0.5, 0.5, 0.0625);
        assert_eq!(box_from_status(&s, 640.0, 480.0), Some(BoxPx { x0: 280.0, y0: 200.0, x1: 360.0, y1: 280.0 }));
    }
}
