//! Which box is the target when a frame has several.
//!
//! Owns: the locked track id and the choice by the estimator's gate. Must never: depend on
//! the estimator — its gate comes in as a closure returning the NIS (normalised innovation
//! squared) a box would have, without changing the filter.
//!
//! Rules, in order:
//! 1. Frames come from `Validator`, which has already removed boxes of other classes
//!    (`DetectionConfig::classes`): every box in a frame is a candidate.
//! 2. `select_initial` (the estimator has no prediction yet): the box with the locked id if
//!    present, else the highest score (ties: the largest area).
//! 3. `select_gated` (with the estimator's `nis`): the box with the locked id if its NIS is
//!    within `max_nis`, else the box with the smallest NIS within `max_nis`, else none
//!    (the target is not in this frame: the estimator predicts).
//! 4. Choosing a box with an id locks that id; `reset()` (the runtime calls it when the
//!    estimator is reset) unlocks.

use super::{Candidate, Frame};
use crate::camera::BoxPx;

/// Why a box was chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SelectedBy {
    LockedId,
    NearestInGate,
    BestScore,
}

/// The chosen box: its index in `frame.boxes`, its NIS if gated, and why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Selection {
    pub index: usize,
    pub nis: Option<f64>,
    pub by: SelectedBy,
}

#[derive(Debug, Clone)]
pub struct Selector {
    max_nis: f64,
    locked_id: Option<i64>,
}

impl Selector {
    /// Gates at `max_nis` (the runtime passes the estimator's `nis_gate_box`, so a box the
    /// selector picks is one the estimator fuses).
    pub fn new(max_nis: f64) -> Self {
        Self { max_nis, locked_id: None }
    }

    pub fn locked_id(&self) -> Option<i64> {
        self.locked_id
    }

    /// Forgets the locked id.
    pub fn reset(&mut self) {
        self.locked_id = None;
    }

    fn candidates<'a>(&'a self, frame: &'a Frame) -> impl Iterator<Item = (usize, &'a Candidate)> + 'a {
        frame.boxes.iter().enumerate()
    }

    fn locked(&self, frame: &Frame) -> Option<usize> {
        let id = self.locked_id?;
        frame.boxes.iter().position(|c| c.id == Some(id))
    }

    fn lock(&mut self, frame: &Frame, s: Selection) -> Option<Selection> {
        if let Some(id) = frame.boxes[s.index].id {
            self.locked_id = Some(id);
        }
        Some(s)
    }

    /// Choice without a prediction (the estimator is not initialised).
    pub fn select_initial(&mut self, frame: &Frame) -> Option<Selection> {
        if let Some(index) = self.locked(frame) {
            return self.lock(frame, Selection { index, nis: None, by: SelectedBy::LockedId });
        }
        let key = |c: &Candidate| (c.score, c.bbox.area_px2());
        let (index, _) = self
            .candidates(frame)
            .max_by(|(_, a), (_, b)| key(a).partial_cmp(&key(b)).unwrap_or(std::cmp::Ordering::Equal))?;
        self.lock(frame, Selection { index, nis: None, by: SelectedBy::BestScore })
    }

    /// Choice by the estimator's gate: `nis(box)` is the NIS the box would have (`None` if it
    /// cannot be evaluated, which counts as outside the gate).
    pub fn select_gated(&mut self, frame: &Frame, mut nis: impl FnMut(&BoxPx) -> Option<f64>) -> Option<Selection> {
        let max = self.max_nis;
        let mut in_gate = |c: &Candidate| nis(&c.bbox).filter(|n| n.is_finite() && *n <= max);
        if let Some(index) = self.locked(frame) {
            if let Some(n) = in_gate(&frame.boxes[index]) {
                return self.lock(frame, Selection { index, nis: Some(n), by: SelectedBy::LockedId });
            }
        }
        let best = self
            .candidates(frame)
            .filter_map(|(i, c)| in_gate(c).map(|n| (i, n)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        let (index, n) = best?;
        self.lock(frame, Selection { index, nis: Some(n), by: SelectedBy::NearestInGate })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detection::TimeSource;

    fn cand(x0: f64, score: f64, class: &str, id: Option<i64>) -> Candidate {
        Candidate { bbox: BoxPx { x0, y0: 100.0, x1: x0 + 50.0, y1: 150.0 }, score, class: Some(class.into()), id }
    }

    fn frame(boxes: Vec<Candidate>) -> Frame {
        Frame { t_capture_unix_s: 0.0, t_receipt_unix_s: 0.0, time_source: TimeSource::Capture, boxes }
    }

    /// A fake gate: NIS grows with the distance of the box's left edge from `x`.
    fn gate(x: f64) -> impl FnMut(&BoxPx) -> Option<f64> {
        move |b| Some(((b.x0 - x) / 10.0).powi(2))
    }

    fn selector() -> Selector {
        Selector::new(16.27)
    }

    #[test]
    fn best_score_without_prediction() {
        let f = frame(vec![cand(0.0, 0.6, "car", None), cand(100.0, 0.99, "person", None), cand(200.0, 0.8, "car", None)]);
        let sel = selector().select_initial(&f).unwrap();
        assert_eq!((sel.index, sel.by), (1, SelectedBy::BestScore));
    }

    #[test]
    fn the_gate_is_the_configured_nis() {
        let f = frame(vec![cand(0.0, 0.9, "car", None)]);
        let mut tight = Selector::new(3.0);
        assert!(tight.select_gated(&f, gate(20.0)).is_none(), "NIS 4 > 3");
        assert_eq!(selector().select_gated(&f, gate(20.0)).unwrap().nis, Some(4.0));
    }

    #[test]
    fn nearest_inside_the_gate_or_nothing() {
        let f = frame(vec![cand(0.0, 0.9, "car", None), cand(100.0, 0.5, "car", None)]);
        let mut s = selector();
        let sel = s.select_gated(&f, gate(90.0)).unwrap();
        assert_eq!((sel.index, sel.by, sel.nis), (1, SelectedBy::NearestInGate, Some(1.0)));
        assert!(s.select_gated(&f, gate(500.0)).is_none(), "all outside the gate");
    }

    #[test]
    fn a_locked_id_is_preferred_while_it_stays_in_the_gate() {
        let mut s = selector();
        let f1 = frame(vec![cand(0.0, 0.9, "car", Some(7)), cand(60.0, 0.9, "car", Some(8))]);
        assert_eq!(s.select_gated(&f1, gate(0.0)).unwrap().index, 0);
        assert_eq!(s.locked_id(), Some(7));
        // id 7 is a little further from the prediction than id 8, but still in the gate.
        let f2 = frame(vec![cand(30.0, 0.9, "car", Some(8)), cand(25.0, 0.9, "car", Some(7))]);
        let sel = s.select_gated(&f2, gate(35.0)).unwrap();
        assert_eq!((sel.index, sel.by), (1, SelectedBy::LockedId));
        // id 7 jumps out of the gate: the nearest box wins and its id is locked.
        let f3 = frame(vec![cand(30.0, 0.9, "car", Some(8)), cand(400.0, 0.9, "car", Some(7))]);
        let sel = s.select_gated(&f3, gate(35.0)).unwrap();
        assert_eq!((sel.index, sel.by), (0, SelectedBy::NearestInGate));
        assert_eq!(s.locked_id(), Some(8));
        s.reset();
        assert_eq!(s.locked_id(), None);
    }
}
