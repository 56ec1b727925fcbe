//! The MAVLink link to the autopilot: framing, message builders, autopilot flavours, the
//! vehicle's state, and the connection.
//!
//! Owns: everything between the wire and `geometry::VehicleState` / `controller::Setpoint`.
//! Must never: hold estimator or controller logic, or decide when to command (that is the
//! runtime's state machine). Only `connection` touches sockets; everything else is sans-IO,
//! driven by `(now, input)`.
//!
//! Modules (each header lists its public API):
//! - `frame`: `RawFrame`, `FrameParser` (v1/v2 frames, CRC, bad-input counters)
//! - `messages`: builders for HEARTBEAT, setpoints, COMMAND_LONG, STATUSTEXT
//! - `flavour`: `Autopilot { Px4, ArduPilot }`, custom modes, mode commands, the
//!   `[autopilot]` section (`AutopilotConfig`)
//! - `vehicle`: `VehicleTracker` (heartbeat, pose history, `state_at(t)`), stream requests
//! - `inbound`: `InboundFilter` (signing policy, autopilot system id, decoding)
//! - `signing`: the `[security]` section (`SecurityConfig`), loading the signing key
//! - `connection`: the `[link]` section (`LinkConfig`), `open(&link, &autopilot, &security)
//!   -> (LinkRx, LinkTx)` over udpin/udpout/tcpout/serial
//!
//! The dialect is `mavlink::dialects::ardupilotmega` (a superset of common); re-exported as
//! `link::dialect`.

pub use mavlink::dialects::ardupilotmega as dialect;

pub mod connection;
pub mod flavour;
pub mod frame;
pub mod inbound;
pub mod messages;
pub mod signing;
pub mod vehicle;
