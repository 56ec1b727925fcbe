//! The byte pipe to the autopilot for the live loop: UDP (in/out) and TCP (out), framed by
//! `link::frame::FrameParser` so that garbage and bad CRCs are counted, not silently eaten.
//!
//! Owns: the socket and the peer address. Must never: decode or interpret messages, or
//! decide what to send. (A stop-gap until `link::connection` provides the same with serial;
//! `serial:` URLs are refused with a clear error here.)

use std::net::SocketAddr;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpStream, UdpSocket};

use crate::link::frame::{FrameParser, RawFrame};

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("link {url}: {reason}")]
    Url { url: String, reason: String },
    #[error("link {url}: {source}")]
    Io { url: String, source: std::io::Error },
}

enum Pipe {
    /// Listening: replies go to the last peer heard.
    UdpIn { socket: UdpSocket, peer: Option<SocketAddr> },
    /// Sending to a fixed address (connected socket).
    UdpOut { socket: UdpSocket },
    Tcp { rx: OwnedReadHalf, tx: OwnedWriteHalf },
}

/// A connected (or listening) link with its frame parser.
pub struct Transport {
    pipe: Pipe,
    parser: FrameParser,
    buf: Vec<u8>,
    local: Option<SocketAddr>,
}

impl Transport {
    pub async fn open(url: &str) -> Result<Transport, TransportError> {
        let bad = |reason: &str| TransportError::Url { url: url.to_owned(), reason: reason.to_owned() };
        let io = |source| TransportError::Io { url: url.to_owned(), source };
        let (scheme, addr) = url.split_once(':').ok_or_else(|| bad("expected SCHEME:ADDRESS"))?;
        let pipe = match scheme {
            "udpin" => Pipe::UdpIn { socket: UdpSocket::bind(addr).await.map_err(io)?, peer: None },
            "udpout" => {
                let target: SocketAddr = tokio::net::lookup_host(addr)
                    .await
                    .map_err(io)?
                    .next()
                    .ok_or_else(|| bad("address does not resolve"))?;
                // Bind on the interface family that reaches the target (loopback stays local).
                let local = if target.ip().is_loopback() { "127.0.0.1:0" } else { "0.0.0.0:0" };
                let socket = UdpSocket::bind(local).await.map_err(io)?;
                socket.connect(target).await.map_err(io)?;
                Pipe::UdpOut { socket }
            }
            "tcpout" => {
                let (rx, tx) = TcpStream::connect(addr).await.map_err(io)?.into_split();
                Pipe::Tcp { rx, tx }
            }
            "serial" => return Err(bad("serial links are not supported by this build yet")),
            _ => return Err(bad("unknown scheme (udpin, udpout, tcpout, serial)")),
        };
        let local = match &pipe {
            Pipe::UdpIn { socket, .. } | Pipe::UdpOut { socket } => socket.local_addr().ok(),
            Pipe::Tcp { rx, .. } => rx.local_addr().ok(),
        };
        Ok(Transport { pipe, parser: FrameParser::new(), buf: vec![0u8; 4096], local })
    }

    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.local
    }

    pub fn parser_stats(&self) -> crate::link::frame::ParserStats {
        self.parser.stats()
    }

    /// Waits for bytes and appends the complete frames in them to `out`. Cancel-safe (one
    /// datagram or one read at a time). A closed TCP stream is an error.
    pub async fn recv_frames(&mut self, out: &mut Vec<RawFrame>) -> std::io::Result<()> {
        let datagram = match &mut self.pipe {
            Pipe::UdpIn { socket, peer } => {
                let (n, from) = socket.recv_from(&mut self.buf).await?;
                *peer = Some(from);
                self.parser.push(&self.buf[..n]);
                true
            }
            Pipe::UdpOut { socket } => {
                let n = socket.recv(&mut self.buf).await?;
                self.parser.push(&self.buf[..n]);
                true
            }
            Pipe::Tcp { rx, .. } => {
                let n = rx.read(&mut self.buf).await?;
                if n == 0 {
                    return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "TCP link closed"));
                }
                self.parser.push(&self.buf[..n]);
                false
            }
        };
        // A datagram holds whole frames: what is left at its end is garbage.
        while let Some(f) = self.parser.next_frame(datagram) {
            out.push(f);
        }
        Ok(())
    }

    /// Sends one frame; `Ok(false)` when there is nobody to send to yet (udpin before the
    /// first datagram).
    pub async fn send(&mut self, bytes: &[u8]) -> std::io::Result<bool> {
        match &mut self.pipe {
            Pipe::UdpIn { socket, peer } => match peer {
                Some(p) => socket.send_to(bytes, *p).await.map(|_| true),
                None => Ok(false),
            },
            Pipe::UdpOut { socket } => match socket.send(bytes).await {
                Ok(_) => Ok(true),
                // Nobody listening yet (ICMP port unreachable): not fatal on UDP.
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => Ok(false),
                Err(e) => Err(e),
            },
            Pipe::Tcp { tx, .. } => tx.write_all(bytes).await.map(|_| true),
        }
    }
}
