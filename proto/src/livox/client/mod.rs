//! The host side of the Mid-360 protocol without the vendor SDK: bring-up over the control
//! port (discovery, firmware check, stream destinations, point format, work mode, IMU),
//! and the receiver threads that turn point packets into timed batches for the tick.
//!
//! Only datagrams from the configured sensor address are accepted; every rejected datagram
//! is counted by reason and logged (the first, then at powers of two).

use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Deserialize;

use super::wire::{
    self, cmd, key, ControlFrame, DataCrc, DataPacket, DataType, FrameKind, SeqEvent,
};
use crate::clock::ClockMap;

mod bring_up;
mod receive;

pub use bring_up::{bring_up, Commander};
pub use receive::{PointStream, Receivers};

/// The `[lidar]` section of the flight configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LivoxConfig {
    /// The sensor's address (192.168.1.1XX, XX the serial's last two digits).
    pub sensor_ip: Ipv4Addr,
    /// This computer's address on the sensor's network: the streams are sent here.
    pub host_ip: Ipv4Addr,
    /// Send a discovery request first and check the sensor answers as a Mid-360.
    pub discovery: bool,
    /// Where the discovery request goes (the broadcast address, or the sensor's).
    pub discovery_addr: SocketAddrV4,
    /// The sensor's command port.
    pub sensor_cmd_port: u16,
    /// Host ports: commands, points, IMU, push messages.
    pub host_cmd_port: u16,
    /// Host port for the point stream.
    pub host_point_port: u16,
    /// Host port for the IMU stream.
    pub host_imu_port: u16,
    /// Host port for the push stream.
    pub host_push_port: u16,
    /// How long to wait for an acknowledgement, ms.
    pub ack_timeout_ms: u64,
    /// Requests sent before bring-up gives up.
    pub attempts: u32,
    /// `"drop"`: packets whose CRC-32 is present and wrong are dropped (and counted);
    /// `"count"`: counted only, for firmware whose CRC coverage differs (spec 2.1).
    pub crc: CrcPolicy,
    /// Bound of the queue from the receiver thread to the tick, packets (a tick at 50 Hz
    /// takes about 42).
    pub queue_packets: usize,
}

/// What to do with a point packet whose CRC does not match.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CrcPolicy {
    /// Drop it.
    Drop,
    /// Count it and use it.
    Count,
}

impl Default for LivoxConfig {
    fn default() -> Self {
        LivoxConfig {
            sensor_ip: Ipv4Addr::new(192, 168, 1, 100),
            host_ip: Ipv4Addr::new(192, 168, 1, 50),
            discovery: true,
            discovery_addr: SocketAddrV4::new(Ipv4Addr::BROADCAST, 56000),
            sensor_cmd_port: 56100,
            host_cmd_port: 56101,
            host_point_port: 56301,
            host_imu_port: 56401,
            host_push_port: 56201,
            ack_timeout_ms: 1000,
            attempts: 5,
            crc: CrcPolicy::Drop,
            queue_packets: 512,
        }
    }
}

/// Source ports of the sensor's streams.
pub const SENSOR_PUSH_PORT: u16 = 56200;
/// Point stream source port.
pub const SENSOR_POINT_PORT: u16 = 56300;
/// IMU stream source port.
pub const SENSOR_IMU_PORT: u16 = 56400;

/// Why bring-up failed.
#[derive(Debug)]
pub enum LivoxError {
    /// A socket could not be bound or used.
    Io(String, std::io::Error),
    /// No acknowledgement after every attempt.
    NoAnswer(&'static str),
    /// The sensor answered with an error code.
    Refused {
        /// The request.
        what: &'static str,
        /// Its return code.
        code: u8,
        /// The key it refused.
        key: u16,
    },
    /// The answer is not a Mid-360 running its application firmware.
    NotReady(String),
}

impl std::fmt::Display for LivoxError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LivoxError::Io(what, e) => write!(f, "{what}: {e}"),
            LivoxError::NoAnswer(what) => write!(f, "the sensor did not acknowledge {what}"),
            LivoxError::Refused { what, code, key } => {
                write!(f, "the sensor refused {what}: return code {code:#04x}, key {key:#06x}")
            }
            LivoxError::NotReady(why) => f.write_str(why),
        }
    }
}

impl std::error::Error for LivoxError {}

/// What bring-up learned.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SensorInfo {
    /// Serial number.
    pub serial: String,
    /// Whether a configuration write answered "takes effect after reboot".
    pub needs_reboot: bool,
}

/// Counters of everything the receivers saw, by outcome.
#[derive(Debug, Default)]
pub struct LivoxCounters {
    /// Point packets passed to the tick.
    pub points_accepted: AtomicU64,
    /// IMU packets parsed.
    pub imu_accepted: AtomicU64,
    /// Datagrams from another address.
    pub wrong_source: AtomicU64,
    /// Shorter than their header or length.
    pub truncated: AtomicU64,
    /// Bad version byte.
    pub bad_version: AtomicU64,
    /// Length disagrees with the sample count.
    pub bad_length: AtomicU64,
    /// Unknown data type.
    pub unknown_type: AtomicU64,
    /// An IMU packet on the point port or the reverse.
    pub wrong_stream: AtomicU64,
    /// CRC present and wrong.
    pub crc_mismatch: AtomicU64,
    /// CRC absent (zero).
    pub crc_absent: AtomicU64,
    /// Duplicated counters (dropped).
    pub duplicates: AtomicU64,
    /// Packets lost, from counter gaps.
    pub lost: AtomicU64,
    /// Counter jumps (resets or reorders).
    pub reordered: AtomicU64,
    /// Dropped because the tick's queue was full.
    pub queue_full: AtomicU64,
    /// Points with no return (at the origin), skipped.
    pub empty_points: AtomicU64,
    /// Time-base changes seen.
    pub clock_resets: AtomicU64,
}

impl LivoxCounters {
    /// Every counter by name.
    pub fn snapshot(&self) -> Vec<(&'static str, u64)> {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        vec![
            ("points_accepted", g(&self.points_accepted)),
            ("imu_accepted", g(&self.imu_accepted)),
            ("wrong_source", g(&self.wrong_source)),
            ("truncated", g(&self.truncated)),
            ("bad_version", g(&self.bad_version)),
            ("bad_length", g(&self.bad_length)),
            ("unknown_type", g(&self.unknown_type)),
            ("wrong_stream", g(&self.wrong_stream)),
            ("crc_mismatch", g(&self.crc_mismatch)),
            ("crc_absent", g(&self.crc_absent)),
            ("duplicates", g(&self.duplicates)),
            ("lost", g(&self.lost)),
            ("reordered", g(&self.reordered)),
            ("queue_full", g(&self.queue_full)),
            ("empty_points", g(&self.empty_points)),
            ("clock_resets", g(&self.clock_resets)),
        ]
    }
}

/// Bumps a counter and logs the first event and every power of two after it.
pub fn count(c: &AtomicU64, what: &str, detail: impl std::fmt::Display) {
    let n = c.fetch_add(1, Ordering::Relaxed) + 1;
    if n.is_power_of_two() {
        tracing::warn!(target: "p2m::livox", "{what} (x{n}): {detail}");
    }
}

/// One point packet for the tick: the returns in the sensor frame and the capture time of
/// the first point on the runtime's clock.
#[derive(Debug, Clone, Copy)]
pub struct LidarBatch {
    /// Time of the first point, microseconds on the runtime clock.
    pub time_us: i64,
    /// The sensor's own time of the first point, ns.
    pub device_ns: u64,
    /// The packet counter.
    pub udp_cnt: u16,
    /// Returns (points at the origin removed), sensor frame, m.
    pub points: [[f32; 3]; wire::POINTS_PER_PACKET],
    /// How many of `points` are set.
    pub len: usize,
}

/// Asked-for receive buffer of the data sockets (spec 1.3; the kernel clamps it to
/// `net.core.rmem_max`, so raise that on the vehicle).
pub const RCVBUF_BYTES: usize = 8 << 20;

fn bind(addr: SocketAddr, what: &str) -> Result<UdpSocket, LivoxError> {
    let io = |e| LivoxError::Io(format!("bind {what} {addr}"), e);
    let s = socket2::Socket::new(
        socket2::Domain::IPV4,
        socket2::Type::DGRAM,
        Some(socket2::Protocol::UDP),
    )
    .map_err(io)?;
    s.set_reuse_address(true).map_err(io)?;
    if let Err(e) = s.set_recv_buffer_size(RCVBUF_BYTES) {
        tracing::warn!(target: "p2m::livox", "{what}: receive buffer not enlarged: {e}");
    }
    s.bind(&addr.into()).map_err(io)?;
    let s: UdpSocket = s.into();
    s.set_read_timeout(Some(Duration::from_millis(50)))
        .map_err(|e| LivoxError::Io(format!("{what} timeout"), e))?;
    Ok(s)
}
