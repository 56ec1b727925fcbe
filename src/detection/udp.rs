//! The tokio UDP source of detector datagrams.
//!
//! Owns: the socket, the receive loop, and the hand-off of validated frames to the runtime
//! through an `mpsc` channel. Must never: block the runtime (a full channel drops the newest
//! frame and counts it), or bind anything but the configured address.
//!
//! # API
//! - `UdpSource::bind(cfg, &Intrinsics) -> io::Result<UdpSource>` (binds `cfg.bind`; port 0
//!   picks a free port, see `local_addr()`)
//! - `UdpSource::next_frame(&mut self) -> io::Result<Frame>`: the next valid frame (drops are
//!   counted); cancel-safe (the only await is the socket's `recv_from`)
//! - `UdpSource::spawn(self) -> (mpsc::Receiver<Frame>, SourceHandle)`: runs the loop in a
//!   task; `SourceHandle::counters()` gives the validator's counters plus `channel_full`.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use tokio::net::UdpSocket;
use tokio::sync::mpsc;

use super::{DetectionConfig, DetectionCounters, Frame, Receipt, Validator};
use crate::camera::Intrinsics;
use crate::link::connection::unix_now_s;

/// Counters of a running source.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SourceCounters {
    pub validation: DetectionCounters,
    /// Valid frames dropped because the runtime had not consumed the previous ones.
    pub channel_full: u64,
    /// Socket errors (each is logged; the loop continues).
    pub socket_errors: u64,
}

pub struct UdpSource {
    socket: UdpSocket,
    validator: Validator,
    buf: Vec<u8>,
    socket_errors: u64,
}

/// Handle on a spawned source.
pub struct SourceHandle {
    counters: Arc<Mutex<SourceCounters>>,
    pub task: tokio::task::JoinHandle<()>,
}

impl SourceHandle {
    pub fn counters(&self) -> SourceCounters {
        *self.counters.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl UdpSource {
    pub async fn bind(cfg: DetectionConfig, intrinsics: &Intrinsics) -> std::io::Result<UdpSource> {
        let addr = cfg.bind_addr().map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string()))?;
        let socket = UdpSocket::bind(addr).await?;
        Ok(UdpSource { socket, validator: Validator::new(cfg, intrinsics), buf: vec![0; 65_536], socket_errors: 0 })
    }

    /// Parses at most `n` boxes per datagram (`Validator::with_max_boxes`).
    pub fn with_max_boxes(mut self, n: usize) -> Self {
        self.validator = self.validator.with_max_boxes(n);
        self
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    pub fn counters(&self) -> DetectionCounters {
        self.validator.counters()
    }

    /// Per sender (address and port): frames accepted and dropped.
    pub fn senders(&self) -> Vec<super::SenderCount> {
        self.validator.senders()
    }

    /// One datagram: `Some(frame)` if it validates, `None` if it was dropped (counted).
    pub async fn recv_one(&mut self) -> std::io::Result<Option<Frame>> {
        self.recv_one_with(|| Receipt::same_clock(unix_now_s())).await
    }

    /// As `recv_one`, with the receipt from `now()` (the runtime's clock and the wall
    /// clock's offset from it), read when the datagram is in.
    pub async fn recv_one_with(&mut self, now: impl Fn() -> Receipt) -> std::io::Result<Option<Frame>> {
        let (n, peer) = match self.socket.recv_from(&mut self.buf).await {
            Ok(got) => got,
            Err(e) if matches!(e.kind(), std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::ConnectionRefused) => {
                self.socket_errors += 1;
                return Ok(None);
            }
            Err(e) => return Err(e),
        };
        Ok(self.validator.datagram_from(&self.buf[..n], now(), Some(peer)).ok())
    }

    /// The next datagram that validates.
    pub async fn next_frame(&mut self) -> std::io::Result<Frame> {
        loop {
            if let Some(frame) = self.recv_one().await? {
                return Ok(frame);
            }
        }
    }

    /// Runs the receive loop in a task, sending frames to the returned channel.
    pub fn spawn(mut self) -> (mpsc::Receiver<Frame>, SourceHandle) {
        let (tx, rx) = mpsc::channel(self.validator.config().channel_capacity);
        let counters = Arc::new(Mutex::new(SourceCounters::default()));
        let shared = counters.clone();
        let task = tokio::spawn(async move {
            let mut channel_full = 0;
            loop {
                let received = self.recv_one().await;
                if let Err(e) = &received {
                    tracing::error!("detection socket failed: {e}");
                    self.socket_errors += 1;
                }
                // Publish the counters before the frame, so a consumer that has a frame
                // sees counters covering every datagram up to it.
                let publish = |full: u64, v: &Validator, errors: u64| {
                    *shared.lock().unwrap_or_else(|e| e.into_inner()) =
                        SourceCounters { validation: v.counters(), channel_full: full, socket_errors: errors };
                };
                publish(channel_full, &self.validator, self.socket_errors);
                match received {
                    Ok(Some(frame)) => match tx.try_send(frame) {
                        Ok(()) => {}
                        Err(mpsc::error::TrySendError::Full(_)) => {
                            channel_full += 1;
                            publish(channel_full, &self.validator, self.socket_errors);
                        }
                        Err(mpsc::error::TrySendError::Closed(_)) => return,
                    },
                    Ok(None) => {}
                    // Back off so a persistent socket error does not spin.
                    Err(_) => tokio::time::sleep(std::time::Duration::from_millis(100)).await,
                }
            }
        });
        (rx, SourceHandle { counters, task })
    }
}
