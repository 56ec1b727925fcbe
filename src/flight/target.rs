//! The target as the flight core sees it: which box of a frame is the target, the filter
//! that steps at capture times, and the shadow copy that answers "where is it now".
//!
//! Owns: the box cap per frame, the gate (one prediction per frame, whatever the number of
//! candidates), the selector, the estimator proper (stepped only at capture times, in
//! order), the shadow (the estimator re-cloned after each step and advanced to every
//! setpoint's time), and the decisions about a frame's time (in the future of the core's
//! clock: clamped; before the filter's last step: dropped). Must never: read a clock, do
//! I/O, or hand a non-finite estimate to the controller. `FlightCore` and `replay` both
//! drive it, so a replay re-runs exactly this logic.
//!
//! # One frame
//! 1. At most `max_boxes` candidates are considered (the first ones, in the detector's
//!    order; the rest are counted in `boxes_capped`).
//! 2. One box: it goes to the estimator as is (its own NIS gate decides). Several: one
//!    `TargetEstimator::gate` judges them all; the selector picks the locked id or the
//!    nearest inside the gate; when none is inside, the nearest is still offered to the
//!    estimator, which rejects it but counts it, so `reinit_after_rejected` can restart
//!    the filter on a target that moved while unseen. No box at all (a frame that saw
//!    nothing): the estimator steps on the camera position alone.
//! 3. The shadow is re-cloned from the estimator after every step.

use crate::camera::BoxPx;
use crate::detection::select::Selector;
use crate::detection::Frame;
use crate::estimator::{Estimate, EstimatorConfig, EstimatorError, Fusion, ResetReason, TargetEstimator};
use crate::geometry::VehicleState;
use crate::tlog::records::FusionCode;

/// What one frame did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameOutcome {
    /// The step time used (the capture time, clamped to the core's clock).
    pub t_s: f64,
    /// Index (in `frame.boxes`) of the box given to the estimator.
    pub offered: Option<usize>,
    /// The estimator's verdict, if it stepped.
    pub step: Option<StepVerdict>,
}

/// The estimator's verdict on one step, as recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepVerdict {
    pub code: FusionCode,
    /// NIS of the box rows, when a box was judged.
    pub nis: Option<f64>,
    /// The box was fused (or initialised the filter).
    pub fused: bool,
    /// The filter dropped its state with nothing to restart from.
    pub lost: Option<ResetReason>,
}

/// Why a frame did not reach the estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSkip {
    /// No pose at the capture time.
    NoPose,
    /// The capture time is before the filter's last step.
    OutOfOrder,
}

/// Counters of the frames' handling.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TargetCounters {
    pub frames: u64,
    pub boxes_capped: u64,
    pub capture_in_future: u64,
    pub out_of_order: u64,
    pub no_pose: u64,
    pub offered: u64,
    /// Frames with boxes where none was inside the gate (the nearest was offered).
    pub none_in_gate: u64,
    pub fused: u64,
    pub rejected: u64,
    pub shadow_failures: u64,
}

/// Selector + estimator + shadow.
#[derive(Debug, Clone)]
pub struct TargetTrack {
    estimator: TargetEstimator,
    shadow: Option<TargetEstimator>,
    selector: Selector,
    max_boxes: usize,
    counters: TargetCounters,
}

impl TargetTrack {
    pub fn new(estimator: TargetEstimator, max_boxes: usize) -> Self {
        let gate = estimator.config().nis_gate_box;
        Self { estimator, shadow: None, selector: Selector::new(gate), max_boxes: max_boxes.max(1), counters: TargetCounters::default() }
    }

    pub fn estimator(&self) -> &TargetEstimator {
        &self.estimator
    }

    pub fn config(&self) -> &EstimatorConfig {
        self.estimator.config()
    }

    pub fn counters(&self) -> TargetCounters {
        self.counters
    }

    /// The estimate at the filter's last step.
    pub fn estimate(&self) -> Option<Estimate> {
        self.estimator.estimate()
    }

    /// The estimate the last setpoint acted on (the shadow's), else the filter's.
    pub fn estimate_now(&self) -> Option<Estimate> {
        self.shadow.as_ref().and_then(|s| s.estimate()).or_else(|| self.estimator.estimate())
    }

    /// The ground's down coordinate (NED, m; home's), for the estimator's size estimate.
    pub fn set_ground_d(&mut self, ground_d_m: Option<f64>) {
        self.estimator.set_ground_d(ground_d_m);
        if let Some(s) = &mut self.shadow {
            s.set_ground_d(ground_d_m);
        }
    }

    /// Forgets the target (the next box initialises afresh).
    pub fn reset(&mut self) {
        self.estimator.reset();
        self.selector.reset();
        self.shadow = None;
    }

    /// The step time a frame captured at `t_capture_s` gets when handled at `now_s`, or
    /// why it cannot step.
    pub fn step_time(&mut self, t_capture_s: f64, now_s: f64) -> Result<f64, FrameSkip> {
        let t = if t_capture_s > now_s {
            self.counters.capture_in_future += 1;
            now_s
        } else {
            t_capture_s
        };
        match self.estimator.estimate() {
            Some(e) if t < e.t_s => {
                self.counters.out_of_order += 1;
                Err(FrameSkip::OutOfOrder)
            }
            _ => Ok(t),
        }
    }

    /// Handles one frame at step time `t_s` (from `step_time`) with the pose there.
    pub fn on_frame(&mut self, t_s: f64, pose: Option<&VehicleState>, frame: &Frame) -> Result<FrameOutcome, FrameSkip> {
        self.counters.frames += 1;
        let n = frame.boxes.len().min(self.max_boxes);
        self.counters.boxes_capped += (frame.boxes.len() - n) as u64;
        let Some(pose) = pose else {
            self.counters.no_pose += 1;
            return Err(FrameSkip::NoPose);
        };
        let offered = self.choose(t_s, pose, frame, n);
        let bbox = offered.map(|i| frame.boxes[i].bbox);
        self.counters.offered += u64::from(offered.is_some());
        let step = Some(self.step(t_s, pose, bbox.as_ref()));
        Ok(FrameOutcome { t_s, offered, step })
    }

    /// The box to offer among the first `n` (module doc, step 2).
    fn choose(&mut self, t_s: f64, pose: &VehicleState, frame: &Frame, n: usize) -> Option<usize> {
        if n == 0 {
            return None;
        }
        let capped;
        let frame = if n < frame.boxes.len() {
            capped = Frame { boxes: frame.boxes[..n].to_vec(), ..frame.clone() };
            &capped
        } else {
            frame
        };
        let Some(gate) = (n > 1).then(|| self.estimator.gate(t_s, pose)).flatten() else {
            return self.selector.select_initial(frame).map(|s| s.index);
        };
        if let Some(s) = self.selector.select_gated(frame, |b| gate.nis(b)) {
            return Some(s.index);
        }
        self.counters.none_in_gate += 1;
        frame
            .boxes
            .iter()
            .enumerate()
            .filter_map(|(i, c)| gate.nis(&c.bbox).map(|nis| (i, nis)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, _)| i)
    }

    fn step(&mut self, t_s: f64, pose: &VehicleState, bbox: Option<&BoxPx>) -> StepVerdict {
        let verdict = match self.estimator.step(t_s, pose, bbox) {
            Ok(r) => verdict_of(r.fusion),
            Err(e) => {
                // Inputs were refused: the state is untouched (checked before stepping).
                debug_assert!(!matches!(e, EstimatorError::TimeWentBackwards { .. }), "step_time orders frames");
                StepVerdict { code: FusionCode::Error, nis: None, fused: false, lost: None }
            }
        };
        self.counters.fused += u64::from(verdict.fused);
        self.counters.rejected += u64::from(bbox.is_some() && !verdict.fused);
        self.shadow = self.estimator.estimate().is_some().then(|| self.estimator.clone());
        verdict
    }

    /// The estimate advanced to `t_s` with `vehicle` there (the shadow), for a setpoint.
    /// `Err` if the shadow could not step; `Ok(None)` if there is no estimate.
    pub fn estimate_at(&mut self, t_s: f64, vehicle: &VehicleState) -> Result<Option<Estimate>, EstimatorError> {
        let Some(shadow) = self.shadow.as_mut() else { return Ok(None) };
        if shadow.estimate().is_some_and(|e| e.t_s >= t_s) {
            // Already at `t_s` (a box's own setpoint): stepping again would fuse the camera
            // position a second time at the same instant.
            return Ok(shadow.estimate());
        }
        if let Err(e) = shadow.step(t_s, vehicle, None) {
            self.counters.shadow_failures += 1;
            return Err(e);
        }
        Ok(shadow.estimate())
    }
}

fn verdict_of(f: Fusion) -> StepVerdict {
    let v = |code, nis, fused| StepVerdict { code, nis, fused, lost: None };
    match f {
        Fusion::Fused { nis } => v(FusionCode::Fused, Some(nis), true),
        Fusion::Initialised { .. } => v(FusionCode::Initialised, None, true),
        Fusion::BoxRejected { nis } => v(FusionCode::RejectedNis, Some(nis), false),
        Fusion::Reset { reason } => StepVerdict { code: FusionCode::Reset, nis: None, fused: false, lost: Some(reason) },
        Fusion::Waiting | Fusion::CameraOnly => v(FusionCode::Predicted, None, false),
    }
}
