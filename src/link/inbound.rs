//! What we accept from the link: the signing policy, the autopilot's system id, decoding.
//!
//! Owns: the decision, for each CRC-valid frame, to accept or drop it, with a counter per
//! reason, and the identity of the autopilot we talk to. Must never: do I/O; accept a frame
//! from another system once the autopilot is known; accept an unsigned frame when signing is
//! required.
//!
//! # Policy, in order
//! 1. Signing. With `require_signed`, unsigned frames (all MAVLink 1 frames included) are
//!    dropped (`unsigned_rejected`). With a key, signed frames must verify (signature and
//!    timestamp per stream, `SigningData::verify_signature`), else `bad_signature`. Without a
//!    key, signed frames are accepted unverified (`signed_unverified`).
//! 2. Decoding with the dialect; failures (e.g. an enum value newer than our XML) are
//!    `undecodable`.
//! 3. System. With `autopilot_system_id` configured, only that system is accepted. Without
//!    it, nothing is accepted (`before_autopilot`) until a HEARTBEAT with `autopilot !=
//!    MAV_AUTOPILOT_INVALID` arrives from component `autopilot_component_id` (1): that
//!    system is then locked for the life of the link. Frames from other systems are
//!    `other_system`. Every component of the locked system is accepted (a camera sends
//!    CAMERA_TRACKING_IMAGE_STATUS as component 100); `Accepted::from_autopilot` says
//!    whether it came from the autopilot component itself.
//!
//! # Public API
//! - `InboundPolicy { autopilot_system_id, autopilot_component_id, require_signed }`
//! - `InboundFilter::new(policy, Option<Arc<SigningData>>)`, `accept(&RawFrame) ->
//!   Result<Accepted, Rejection>`, `autopilot_system_id()`, `counters()`

use std::sync::Arc;

use mavlink::dialects::ardupilotmega::{MavAutopilot, MavMessage};
use mavlink::{MavHeader, SigningData};

use super::frame::RawFrame;
use super::messages::AUTOPILOT_COMPONENT_ID;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InboundPolicy {
    /// The autopilot's system id; `None`: the first autopilot heard.
    pub autopilot_system_id: Option<u8>,
    /// The autopilot's component id (1).
    pub autopilot_component_id: u8,
    /// Drop every unsigned frame.
    pub require_signed: bool,
}

impl Default for InboundPolicy {
    fn default() -> Self {
        Self { autopilot_system_id: None, autopilot_component_id: AUTOPILOT_COMPONENT_ID, require_signed: false }
    }
}

/// Why a frame was dropped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Rejection {
    #[error("unsigned frame while signing is required")]
    Unsigned,
    #[error("bad signature or replayed timestamp")]
    BadSignature,
    #[error("does not decode: {0}")]
    Undecodable(String),
    #[error("from system {0}, not the autopilot's")]
    OtherSystem(u8),
    #[error("no autopilot identified yet")]
    BeforeAutopilot,
    /// udpin: accepted by this filter, but from another address than the locked autopilot's
    /// (`connection`'s address lock decides this, not the filter).
    #[error("from {0}, not the autopilot's address")]
    OtherAddress(std::net::SocketAddr),
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InboundCounters {
    pub accepted: u64,
    pub unsigned_rejected: u64,
    pub bad_signature: u64,
    pub signed_unverified: u64,
    pub undecodable: u64,
    pub other_system: u64,
    pub before_autopilot: u64,
}

/// An accepted frame, decoded.
#[derive(Debug, Clone)]
pub struct Accepted {
    pub header: MavHeader,
    pub msg: MavMessage,
    /// Sent by the autopilot component (not a camera or another companion).
    pub from_autopilot: bool,
    /// This frame identified the autopilot.
    pub locked_now: bool,
}

pub struct InboundFilter {
    policy: InboundPolicy,
    signing: Option<Arc<SigningData>>,
    autopilot: Option<u8>,
    counters: InboundCounters,
}

fn is_autopilot_heartbeat(msg: &MavMessage) -> bool {
    matches!(msg, MavMessage::HEARTBEAT(h) if h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID)
}

impl InboundFilter {
    pub fn new(policy: InboundPolicy, signing: Option<Arc<SigningData>>) -> Self {
        Self { policy, signing, autopilot: policy.autopilot_system_id, counters: InboundCounters::default() }
    }

    pub fn autopilot_system_id(&self) -> Option<u8> {
        self.autopilot
    }

    pub fn counters(&self) -> InboundCounters {
        self.counters
    }

    fn check_signature(&mut self, frame: &RawFrame) -> Result<(), Rejection> {
        if !frame.is_signed() {
            if self.policy.require_signed {
                self.counters.unsigned_rejected += 1;
                return Err(Rejection::Unsigned);
            }
            return Ok(());
        }
        let (Some(signing), Some(raw)) = (&self.signing, frame.to_v2_raw()) else {
            self.counters.signed_unverified += 1;
            return Ok(());
        };
        if signing.verify_signature(&raw) {
            Ok(())
        } else {
            self.counters.bad_signature += 1;
            Err(Rejection::BadSignature)
        }
    }

    /// Accepts or drops one frame (counted either way).
    pub fn accept(&mut self, frame: &RawFrame) -> Result<Accepted, Rejection> {
        self.check_signature(frame)?;
        let msg = frame.decode().map_err(|e| {
            self.counters.undecodable += 1;
            Rejection::Undecodable(e.to_string())
        })?;
        let (sys, comp) = (frame.system_id(), frame.component_id());
        let mut locked_now = false;
        match self.autopilot {
            Some(ap) if ap != sys => {
                self.counters.other_system += 1;
                return Err(Rejection::OtherSystem(sys));
            }
            Some(_) => {}
            None if comp == self.policy.autopilot_component_id && is_autopilot_heartbeat(&msg) => {
                self.autopilot = Some(sys);
                locked_now = true;
            }
            None => {
                self.counters.before_autopilot += 1;
                return Err(Rejection::BeforeAutopilot);
            }
        }
        self.counters.accepted += 1;
        Ok(Accepted {
            header: frame.header(),
            msg,
            from_autopilot: comp == self.policy.autopilot_component_id,
            locked_now,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::messages::{heartbeat, statustext};
    use mavlink::dialects::ardupilotmega::{MavModeFlag, MavSeverity, MavState, MavType, HEARTBEAT_DATA};
    use mavlink::{MAVLinkV2MessageRaw, SigningConfig};

    pub(crate) fn px4_heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    fn frame(sys: u8, comp: u8, msg: &MavMessage) -> RawFrame {
        RawFrame::encode_v2(MavHeader { system_id: sys as u32, component_id: comp, sequence: 0 }, msg)
    }

    fn signed(key: [u8; 32], sys: u8, msg: &MavMessage) -> RawFrame {
        let data = SigningData::from_config(SigningConfig::new(key, 0, true, false));
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message_for_signing(MavHeader { system_id: sys as u32, component_id: 1, sequence: 0 }, msg);
        data.sign_message(&mut raw);
        RawFrame::from_bytes(raw.raw_bytes()).unwrap()
    }

    #[test]
    fn the_first_autopilot_heartbeat_locks_its_system() {
        let mut f = InboundFilter::new(InboundPolicy::default(), None);
        let text = statustext(MavSeverity::MAV_SEVERITY_INFO, "x");
        assert_eq!(f.accept(&frame(1, 1, &text)).unwrap_err(), Rejection::BeforeAutopilot);
        // A companion's heartbeat (autopilot INVALID) does not lock.
        assert_eq!(f.accept(&frame(5, 1, &heartbeat())).unwrap_err(), Rejection::BeforeAutopilot);
        // An autopilot heartbeat from a non-autopilot component does not lock either.
        assert_eq!(f.accept(&frame(5, 100, &px4_heartbeat())).unwrap_err(), Rejection::BeforeAutopilot);
        let a = f.accept(&frame(2, 1, &px4_heartbeat())).unwrap();
        assert!(a.locked_now && a.from_autopilot);
        assert_eq!(f.autopilot_system_id(), Some(2));
        assert_eq!(f.accept(&frame(3, 1, &px4_heartbeat())).unwrap_err(), Rejection::OtherSystem(3));
        let cam = f.accept(&frame(2, 100, &text)).unwrap();
        assert!(!cam.from_autopilot && !cam.locked_now);
        let c = f.counters();
        assert_eq!((c.before_autopilot, c.other_system, c.accepted), (3, 1, 2));
    }

    #[test]
    fn a_configured_system_is_the_only_one_accepted() {
        let policy = InboundPolicy { autopilot_system_id: Some(7), ..Default::default() };
        let mut f = InboundFilter::new(policy, None);
        assert!(f.accept(&frame(7, 1, &heartbeat())).is_ok());
        assert_eq!(f.accept(&frame(1, 1, &px4_heartbeat())).unwrap_err(), Rejection::OtherSystem(1));
    }

    #[test]
    fn signing_policy() {
        let key = [7u8; 32];
        let data = Arc::new(SigningData::from_config(SigningConfig::new(key, 0, true, false)));
        let policy = InboundPolicy { autopilot_system_id: Some(1), require_signed: true, ..Default::default() };
        let mut f = InboundFilter::new(policy, Some(data));
        assert!(f.accept(&signed(key, 1, &px4_heartbeat())).is_ok());
        assert_eq!(f.accept(&frame(1, 1, &px4_heartbeat())).unwrap_err(), Rejection::Unsigned);
        assert_eq!(f.accept(&signed([8u8; 32], 1, &px4_heartbeat())).unwrap_err(), Rejection::BadSignature);
        let c = f.counters();
        assert_eq!((c.accepted, c.unsigned_rejected, c.bad_signature), (1, 1, 1));
        // Without a key, signed frames pass unverified and unsigned ones pass.
        let mut open = InboundFilter::new(InboundPolicy { autopilot_system_id: Some(1), ..Default::default() }, None);
        assert!(open.accept(&signed([8u8; 32], 1, &px4_heartbeat())).is_ok());
        assert!(open.accept(&frame(1, 1, &px4_heartbeat())).is_ok());
        assert_eq!(open.counters().signed_unverified, 1);
    }
}
