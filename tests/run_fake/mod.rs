//! A fake autopilot on loopback UDP for the `run` integration tests and the latency bench.
//!
//! Owns: one UDP socket on 127.0.0.1:0 that behaves like the companion port of a PX4 or
//! ArduPilot vehicle: it sends HEARTBEAT (1 Hz, and at once on every mode change), ATTITUDE
//! and LOCAL_POSITION_NED (50 Hz) once it has heard a peer; answers COMMAND_LONG with
//! COMMAND_ACK (DO_SET_MODE switches its mode; PX4 refuses offboard without a live setpoint
//! stream); flies a point-mass kinematics from velocity setpoints while in offboard/GUIDED;
//! and records every frame it receives. Must never: bind anything but 127.0.0.1, or sleep as
//! synchronisation (tests wait on `wait_until`, which wakes on every received frame).
#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message, SigningConfig, SigningData};
use tokio::net::UdpSocket;
use tokio::sync::Notify;

pub const PX4_OFFBOARD: u32 = 6 << 16;
pub const PX4_POSCTL: u32 = 3 << 16;
pub const PX4_AUTO_LAND: u32 = (4 << 16) | (6 << 24);
pub const APM_GUIDED: u32 = 4;
pub const APM_LOITER: u32 = 5;
pub const APM_LAND: u32 = 9;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flavour {
    Px4,
    ArduPilot,
}

#[derive(Debug, Clone)]
pub struct FakeConfig {
    pub flavour: Flavour,
    pub system_id: u8,
    pub component_id: u8,
    pub custom_mode: u32,
    pub armed: bool,
    /// Sign outgoing frames and verify incoming ones with this key.
    pub signing_key: Option<[u8; 32]>,
    pub telemetry_hz: f64,
    /// Answer DO_SET_MODE by switching (false: ACK DENIED, mode unchanged).
    pub accept_mode_requests: bool,
    /// The operator switches to offboard/GUIDED once boxtrack's stream is live (after
    /// `OPERATOR_ENGAGES_AFTER` setpoints), as a pilot handing over would.
    pub operator_engages: bool,
    /// Send HOME_POSITION (the takeoff point, the ground under the start) with each heartbeat.
    pub home: bool,
}

/// Setpoints the fake's operator waits for before switching to offboard/GUIDED.
pub const OPERATOR_ENGAGES_AFTER: usize = 5;

impl FakeConfig {
    pub fn px4() -> Self {
        Self {
            flavour: Flavour::Px4,
            system_id: 1,
            component_id: 1,
            custom_mode: PX4_POSCTL,
            armed: true,
            signing_key: None,
            telemetry_hz: 50.0,
            accept_mode_requests: true,
            operator_engages: false,
            home: true,
        }
    }
    pub fn ardupilot() -> Self {
        Self { flavour: Flavour::ArduPilot, custom_mode: APM_LOITER, ..Self::px4() }
    }
    pub fn offboard_mode(&self) -> u32 {
        match self.flavour {
            Flavour::Px4 => PX4_OFFBOARD,
            Flavour::ArduPilot => APM_GUIDED,
        }
    }
    pub fn manual_mode(&self) -> u32 {
        match self.flavour {
            Flavour::Px4 => PX4_POSCTL,
            Flavour::ArduPilot => APM_LOITER,
        }
    }
}

/// One frame the fake received.
#[derive(Debug, Clone)]
pub struct Rx {
    pub at: Instant,
    pub header: MavHeader,
    pub msg: MavMessage,
    pub signed: bool,
}

/// A mode change, by whom.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModeChange {
    pub at: Instant,
    pub custom_mode: u32,
    pub by_request: bool,
}

#[derive(Debug)]
pub struct State {
    pub peer: Option<SocketAddr>,
    pub custom_mode: u32,
    pub armed: bool,
    pub heartbeats_on: bool,
    pub telemetry_on: bool,
    pub received: Vec<Rx>,
    pub rejected_signature: usize,
    pub undecodable: usize,
    pub mode_changes: Vec<ModeChange>,
    pub r_ned_m: [f64; 3],
    pub v_ned_mps: [f64; 3],
    pub yaw_rad: f64,
    pub yaw_rate_radps: f64,
    pub last_setpoint: Option<Instant>,
    /// Whether the operator's handover (`FakeConfig::operator_engages`) has happened.
    pub operator_engaged: bool,
}

impl State {
    pub fn count(&self, pred: impl Fn(&MavMessage) -> bool) -> usize {
        self.received.iter().filter(|r| pred(&r.msg)).count()
    }
    pub fn first(&self, pred: impl Fn(&MavMessage) -> bool) -> Option<&Rx> {
        self.received.iter().find(|r| pred(&r.msg))
    }
}

pub fn is_setpoint(m: &MavMessage) -> bool {
    matches!(m, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_) | MavMessage::SET_ATTITUDE_TARGET(_))
}

#[allow(deprecated)]
pub fn is_mode_command(m: &MavMessage) -> bool {
    matches!(m, MavMessage::COMMAND_LONG(c) if c.command == apm::MavCmd::MAV_CMD_DO_SET_MODE)
        || matches!(m, MavMessage::SET_MODE(_))
}

pub fn is_heartbeat(m: &MavMessage) -> bool {
    matches!(m, MavMessage::HEARTBEAT(_))
}

struct Inner {
    cfg: FakeConfig,
    socket: UdpSocket,
    state: Mutex<State>,
    changed: Notify,
    signing: Option<SigningData>,
    started: Instant,
}

/// Handle to a running fake autopilot; dropping it stops its tasks.
pub struct FakeAutopilot {
    inner: Arc<Inner>,
    pub addr: SocketAddr,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl Drop for FakeAutopilot {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

impl FakeAutopilot {
    pub async fn start(cfg: FakeConfig) -> Self {
        let socket = UdpSocket::bind("127.0.0.1:0").await.expect("bind fake autopilot");
        let addr = socket.local_addr().unwrap();
        let signing = cfg.signing_key.map(|k| SigningData::from_config(SigningConfig::new(k, 7, true, false)));
        let inner = Arc::new(Inner {
            state: Mutex::new(State {
                peer: None,
                custom_mode: cfg.custom_mode,
                armed: cfg.armed,
                heartbeats_on: true,
                telemetry_on: true,
                received: Vec::new(),
                rejected_signature: 0,
                undecodable: 0,
                mode_changes: Vec::new(),
                r_ned_m: [0.0, 0.0, -10.0],
                v_ned_mps: [0.0; 3],
                yaw_rad: 0.0,
                yaw_rate_radps: 0.0,
                last_setpoint: None,
                operator_engaged: false,
            }),
            cfg,
            socket,
            changed: Notify::new(),
            signing,
            started: Instant::now(),
        });
        let tasks = vec![
            tokio::spawn(receiver(inner.clone())),
            tokio::spawn(heartbeats(inner.clone())),
            tokio::spawn(telemetry(inner.clone())),
        ];
        Self { inner, addr, tasks }
    }

    /// The link URL the runtime should use.
    pub fn url(&self) -> String {
        format!("udpout:{}", self.addr)
    }

    pub fn with<T>(&self, f: impl FnOnce(&State) -> T) -> T {
        f(&self.inner.state.lock().unwrap())
    }

    /// Waits until `pred` holds (re-checked on every received frame and every 50 ms).
    pub async fn wait_until(&self, timeout: Duration, what: &str, pred: impl Fn(&State) -> bool) {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let notified = self.inner.changed.notified();
            if self.with(&pred) {
                return;
            }
            if tokio::time::Instant::now() >= deadline {
                panic!("timed out after {timeout:?} waiting for: {what}");
            }
            let _ = tokio::time::timeout(Duration::from_millis(50), notified).await;
        }
    }

    /// The pilot switches the mode (and the heartbeat says so at once). Like PX4, the fake
    /// refuses a switch into offboard without a live setpoint stream; returns whether the
    /// mode changed.
    pub async fn pilot_sets_mode(&self, custom_mode: u32) -> bool {
        let refused = {
            let s = self.inner.state.lock().unwrap();
            self.inner.cfg.flavour == Flavour::Px4 && is_offboard(&self.inner.cfg, custom_mode) && !stream_live(&s)
        };
        if refused {
            return false;
        }
        set_mode(&self.inner, custom_mode, false);
        send_heartbeat(&self.inner).await;
        true
    }

    /// Sends a message as another component of the vehicle's system (a camera: 100).
    pub async fn send_from_component(&self, component_id: u8, msg: &MavMessage) {
        let header = MavHeader { component_id, ..self.header() };
        self.send_as(header, msg, self.inner.signing.is_some()).await;
    }

    pub fn set_heartbeats(&self, on: bool) {
        self.inner.state.lock().unwrap().heartbeats_on = on;
    }

    pub fn set_telemetry(&self, on: bool) {
        self.inner.state.lock().unwrap().telemetry_on = on;
    }

    /// Starts talking to a runtime that listens (`udpin`): `addr` becomes the peer and gets
    /// a heartbeat at once; telemetry and heartbeats follow.
    pub async fn talk_to(&self, addr: SocketAddr) {
        self.inner.state.lock().unwrap().peer = Some(addr);
        send_heartbeat(&self.inner).await;
    }

    /// Sends raw bytes to the runtime (garbage, hand-made frames).
    pub async fn send_bytes(&self, bytes: &[u8]) {
        let peer = self.with(|s| s.peer).expect("no peer yet");
        self.inner.socket.send_to(bytes, peer).await.unwrap();
    }

    /// Sends a message with an explicit header, signed or not.
    pub async fn send_as(&self, header: MavHeader, msg: &MavMessage, signed: bool) {
        let bytes = encode(&self.inner, header, msg, signed);
        self.send_bytes(&bytes).await;
    }

    /// `msg` as the autopilot would frame it (its header, signed if the fake signs).
    pub fn frame_bytes(&self, msg: &MavMessage) -> Vec<u8> {
        encode(&self.inner, self.header(), msg, self.inner.signing.is_some())
    }

    pub fn header(&self) -> MavHeader {
        MavHeader { system_id: self.inner.cfg.system_id as u32, component_id: self.inner.cfg.component_id, sequence: 0 }
    }
}

fn encode(inner: &Inner, header: MavHeader, msg: &MavMessage, signed: bool) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    match (&inner.signing, signed) {
        (Some(s), true) => {
            raw.serialize_message_for_signing(header, msg);
            s.sign_message(&mut raw);
        }
        _ => raw.serialize_message(header, msg),
    }
    raw.raw_bytes().to_vec()
}

async fn send(inner: &Inner, msg: &MavMessage) {
    let Some(peer) = inner.state.lock().unwrap().peer else { return };
    let header = MavHeader { system_id: inner.cfg.system_id as u32, component_id: inner.cfg.component_id, sequence: 0 };
    let bytes = encode(inner, header, msg, inner.signing.is_some());
    let _ = inner.socket.send_to(&bytes, peer).await;
}

fn set_mode(inner: &Inner, custom_mode: u32, by_request: bool) {
    let mut s = inner.state.lock().unwrap();
    if s.custom_mode != custom_mode {
        s.custom_mode = custom_mode;
        s.mode_changes.push(ModeChange { at: Instant::now(), custom_mode, by_request });
    }
    drop(s);
    inner.changed.notify_waiters();
}

fn heartbeat_msg(inner: &Inner) -> MavMessage {
    let s = inner.state.lock().unwrap();
    let mut base = apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if s.armed {
        base |= apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode: s.custom_mode,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot: match inner.cfg.flavour {
            Flavour::Px4 => apm::MavAutopilot::MAV_AUTOPILOT_PX4,
            Flavour::ArduPilot => apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        },
        base_mode: base,
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

async fn send_heartbeat(inner: &Inner) {
    let on = inner.state.lock().unwrap().heartbeats_on;
    if on {
        send(inner, &heartbeat_msg(inner)).await;
    }
}

async fn heartbeats(inner: Arc<Inner>) {
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    loop {
        tick.tick().await;
        send_heartbeat(&inner).await;
        let on = inner.state.lock().unwrap().heartbeats_on;
        if inner.cfg.home && on {
            send(&inner, &home_position()).await;
        }
    }
}

/// HOME_POSITION: the ground under the start point (NED origin), as a vehicle that took off
/// from there reports it.
pub fn home_position() -> MavMessage {
    MavMessage::HOME_POSITION(apm::HOME_POSITION_DATA { x: 0.0, y: 0.0, z: 0.0, q: [1.0, 0.0, 0.0, 0.0], ..Default::default() })
}

fn time_boot_ms(inner: &Inner) -> u32 {
    (inner.started.elapsed().as_millis() as u32).wrapping_add(10_000)
}

/// Integrates the point mass and sends ATTITUDE + LOCAL_POSITION_NED.
async fn telemetry(inner: Arc<Inner>) {
    let dt = 1.0 / inner.cfg.telemetry_hz;
    let mut tick = tokio::time::interval(Duration::from_secs_f64(dt));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tick.tick().await;
        let (att, pos, on) = {
            let mut s = inner.state.lock().unwrap();
            let flying = is_offboard(&inner.cfg, s.custom_mode);
            if !flying {
                s.v_ned_mps = [0.0; 3];
                s.yaw_rate_radps = 0.0;
            }
            for i in 0..3 {
                s.r_ned_m[i] += s.v_ned_mps[i] * dt;
            }
            s.yaw_rad = wrap(s.yaw_rad + s.yaw_rate_radps * dt);
            let t = time_boot_ms(&inner);
            let att = MavMessage::ATTITUDE(apm::ATTITUDE_DATA {
                time_boot_ms: t,
                roll: 0.0,
                pitch: 0.0,
                yaw: s.yaw_rad as f32,
                rollspeed: 0.0,
                pitchspeed: 0.0,
                yawspeed: s.yaw_rate_radps as f32,
            });
            let pos = MavMessage::LOCAL_POSITION_NED(apm::LOCAL_POSITION_NED_DATA {
                time_boot_ms: t,
                x: s.r_ned_m[0] as f32,
                y: s.r_ned_m[1] as f32,
                z: s.r_ned_m[2] as f32,
                vx: s.v_ned_mps[0] as f32,
                vy: s.v_ned_mps[1] as f32,
                vz: s.v_ned_mps[2] as f32,
            });
            (att, pos, s.telemetry_on)
        };
        if on {
            send(&inner, &att).await;
            send(&inner, &pos).await;
        }
    }
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

pub fn is_offboard(cfg: &FakeConfig, custom_mode: u32) -> bool {
    match cfg.flavour {
        Flavour::Px4 => (custom_mode >> 16) & 0xFF == 6,
        Flavour::ArduPilot => custom_mode == APM_GUIDED,
    }
}

async fn receiver(inner: Arc<Inner>) {
    let mut buf = vec![0u8; 2048];
    loop {
        let Ok((n, from)) = inner.socket.recv_from(&mut buf).await else { continue };
        let first_peer = {
            let mut s = inner.state.lock().unwrap();
            let first = s.peer.is_none();
            s.peer = Some(from);
            first
        };
        if first_peer {
            send_heartbeat(&inner).await;
        }
        let mut reader = mavlink::MavlinkReader::new(&buf[..n]);
        while let Ok(raw) = reader.read_raw_message::<MavMessage>(MavlinkVersion::V2) {
            let MAVLinkMessageRaw::V2(v2) = raw else { continue };
            handle_frame(&inner, &v2).await;
        }
        inner.changed.notify_waiters();
    }
}

async fn handle_frame(inner: &Inner, raw: &MAVLinkV2MessageRaw) {
    let signed = raw.incompatibility_flags() & 0x01 != 0;
    if let Some(s) = &inner.signing {
        if !s.verify_signature(raw) {
            inner.state.lock().unwrap().rejected_signature += 1;
            return;
        }
    }
    let Ok(msg) = MavMessage::parse(MavlinkVersion::V2, raw.message_id(), raw.payload()) else {
        inner.state.lock().unwrap().undecodable += 1;
        return;
    };
    let header = MavHeader { system_id: raw.system_id(), component_id: raw.component_id(), sequence: raw.sequence() };
    let reply = {
        let mut s = inner.state.lock().unwrap();
        s.received.push(Rx { at: Instant::now(), header, msg: msg.clone(), signed });
        respond(inner, &mut s, &msg)
    };
    if let Some((ack, mode)) = reply {
        send(inner, &ack).await;
        if let Some(m) = mode {
            set_mode(inner, m, true);
            send_heartbeat(inner).await;
        }
    }
    let handover = {
        let mut s = inner.state.lock().unwrap();
        let due = inner.cfg.operator_engages && !s.operator_engaged && s.count(is_setpoint) >= OPERATOR_ENGAGES_AFTER;
        s.operator_engaged |= due;
        due
    };
    if handover {
        set_mode(inner, inner.cfg.offboard_mode(), false);
        send_heartbeat(inner).await;
    }
}

/// Applies a setpoint or answers a command: `(ack, new mode)`.
fn respond(inner: &Inner, s: &mut State, msg: &MavMessage) -> Option<(MavMessage, Option<u32>)> {
    let cfg = &inner.cfg;
    match msg {
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(p) if p.target_system == cfg.system_id => {
            s.last_setpoint = Some(Instant::now());
            if is_offboard(cfg, s.custom_mode) {
                s.v_ned_mps = [p.vx as f64, p.vy as f64, p.vz as f64];
                s.yaw_rate_radps = p.yaw_rate as f64;
            }
            None
        }
        MavMessage::SET_ATTITUDE_TARGET(a) if a.target_system == cfg.system_id => {
            s.last_setpoint = Some(Instant::now());
            if is_offboard(cfg, s.custom_mode) {
                s.yaw_rate_radps = a.body_yaw_rate as f64;
            }
            None
        }
        MavMessage::COMMAND_LONG(c) if c.target_system == cfg.system_id => {
            let (result, mode) = match c.command {
                apm::MavCmd::MAV_CMD_DO_SET_MODE => mode_request(cfg, s, c),
                apm::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => (apm::MavResult::MAV_RESULT_ACCEPTED, None),
                _ => (apm::MavResult::MAV_RESULT_UNSUPPORTED, None),
            };
            let ack = MavMessage::COMMAND_ACK(apm::COMMAND_ACK_DATA { command: c.command, result });
            Some((ack, mode))
        }
        _ => None,
    }
}

/// PX4 refuses offboard without a setpoint stream (offboardCheck.cpp, COM_OF_LOSS_T).
fn stream_live(s: &State) -> bool {
    s.last_setpoint.is_some_and(|t| t.elapsed() < Duration::from_millis(500))
}

fn mode_request(cfg: &FakeConfig, s: &State, c: &apm::COMMAND_LONG_DATA) -> (apm::MavResult, Option<u32>) {
    if !cfg.accept_mode_requests || c.param1 != 1.0 {
        return (apm::MavResult::MAV_RESULT_DENIED, None);
    }
    let mode = match cfg.flavour {
        Flavour::Px4 => ((c.param2 as u32) << 16) | ((c.param3 as u32) << 24),
        Flavour::ArduPilot => c.param2 as u32,
    };
    if cfg.flavour == Flavour::Px4 && is_offboard(cfg, mode) && !stream_live(s) {
        return (apm::MavResult::MAV_RESULT_DENIED, None);
    }
    (apm::MavResult::MAV_RESULT_ACCEPTED, Some(mode))
}

// ---- helpers shared by the run tests ---------------------------------------------------

use boxtrack::runtime::config::RunConfig;
use boxtrack::runtime::supervisor::EngageMode;

/// A run configuration pointed at `fake`, with the detection port on 127.0.0.1:0 and
/// short timeouts so that the tests do not wait long.
pub fn config_for(fake: &FakeAutopilot, engage: EngageMode) -> RunConfig {
    let mut c = RunConfig::default();
    c.link.url = fake.url();
    c.detection.bind = "127.0.0.1:0".into();
    c.runtime.engage = engage;
    c.runtime.link_timeout_s = 1.5;
    c.runtime.mode_confirm_s = 1.5;
    c
}

/// The box of a car 5.5 m straight ahead of a level, forward camera (the paper's
/// geometry), moved `dx_px` to the right: `[x0, y0, x1, y1]`.
pub fn car_box(dx_px: f64) -> [f64; 4] {
    [161.0 + dx_px, 188.5, 480.0 + dx_px, 292.5]
}

/// A JSON detection of `car_box(dx_px)`, captured now.
pub fn car_datagram(dx_px: f64) -> Vec<u8> {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64();
    let [x0, y0, x1, y1] = car_box(dx_px);
    format!(
        r#"{{"t": {t:.6}, "w": 640, "h": 480, "detections": [{{"x0": {x0}, "y0": {y0}, "x1": {x1}, "y1": {y1}, "score": 0.9, "class": "car", "id": 1}}]}}"#
    )
    .into_bytes()
}

/// The car straight ahead (`car_datagram(0.0)`).
pub fn car_ahead_datagram() -> Vec<u8> {
    car_datagram(0.0)
}

/// The car straight ahead among `n − 1` other boxes (the most expensive valid frame: every
/// candidate is judged): the car first (detectors list by score), clutter spread over the image.
pub fn car_in_clutter_datagram(n: usize) -> Vec<u8> {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64();
    let [x0, y0, x1, y1] = car_box(0.0);
    let car = format!(r#"{{"x0": {x0}, "y0": {y0}, "x1": {x1}, "y1": {y1}, "score": 0.9, "class": "car", "id": 1}}"#);
    let clutter = (1..n)
        .map(|i| {
            let dx = ((i * 37) % 400) as f64 - 150.0;
            let dy = ((i * 13) % 120) as f64 - 60.0;
            format!(
                r#"{{"x0": {:.1}, "y0": {:.1}, "x1": {:.1}, "y1": {:.1}, "score": 0.5, "class": "car"}}"#,
                (x0 + dx).max(0.0),
                y0 + dy,
                (x1 + dx).min(640.0),
                y1 + dy
            )
        })
        .collect::<Vec<String>>();
    let boxes: Vec<String> = std::iter::once(car).chain(clutter).collect();
    format!(r#"{{"t": {t:.6}, "w": 640, "h": 480, "detections": [{}]}}"#, boxes.join(",")).into_bytes()
}

/// Sends `car_datagram(dx_px)` at `hz` to `to` until dropped.
pub struct DetectionSender {
    task: tokio::task::JoinHandle<()>,
}

impl DetectionSender {
    pub async fn start(to: SocketAddr, hz: f64) -> Self {
        Self::start_offset(to, hz, 0.0).await
    }

    pub async fn start_offset(to: SocketAddr, hz: f64, dx_px: f64) -> Self {
        let socket = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let task = tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / hz));
            loop {
                tick.tick().await;
                let _ = socket.send_to(&car_datagram(dx_px), to).await;
            }
        });
        Self { task }
    }
}

/// Velocity setpoints after `at`, as `(vx, vy, vz, yaw_rate)`.
pub fn velocity_setpoints_after(s: &State, at: Instant) -> Vec<[f32; 4]> {
    s.received
        .iter()
        .filter(|r| r.at > at)
        .filter_map(|r| match &r.msg {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(p) => Some([p.vx, p.vy, p.vz, p.yaw_rate]),
            _ => None,
        })
        .collect()
}

/// A statustext containing `what` has been received.
pub fn said(s: &State, what: &str) -> bool {
    statustexts(s).iter().any(|t| t.contains(what))
}

impl Drop for DetectionSender {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// The STATUSTEXTs received, in order.
pub fn statustexts(s: &State) -> Vec<String> {
    s.received
        .iter()
        .filter_map(|r| match &r.msg {
            MavMessage::STATUSTEXT(t) => Some(t.text.to_str().unwrap_or("").to_owned()),
            _ => None,
        })
        .collect()
}
