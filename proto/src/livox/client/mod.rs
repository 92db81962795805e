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

/// The control channel: requests with retries, acknowledgements matched by sequence number
/// and command, from the sensor's address only.
pub struct Commander {
    sock: UdpSocket,
    to: SocketAddr,
    sensor_ip: Ipv4Addr,
    seq: u32,
    timeout: Duration,
    attempts: u32,
    /// Control datagrams ignored (wrong source, malformed, unmatched).
    pub ignored: u64,
}

impl Commander {
    /// Binds the host command port.
    ///
    /// # Errors
    /// [`LivoxError::Io`] if the port is taken.
    pub fn new(cfg: &LivoxConfig) -> Result<Self, LivoxError> {
        let sock = bind(SocketAddr::from((cfg.host_ip, cfg.host_cmd_port)), "command port")?;
        sock.set_broadcast(true).map_err(|e| LivoxError::Io("broadcast".into(), e))?;
        Ok(Commander {
            sock,
            to: SocketAddr::from((cfg.sensor_ip, cfg.sensor_cmd_port)),
            sensor_ip: cfg.sensor_ip,
            seq: 0,
            timeout: Duration::from_millis(cfg.ack_timeout_ms.max(1)),
            attempts: cfg.attempts.max(1),
            ignored: 0,
        })
    }

    /// Sends `cmd_id` with `data` to `to` (or the sensor's command port) until an
    /// acknowledgement arrives; each attempt has a new sequence number (1..=65535).
    ///
    /// # Errors
    /// [`LivoxError::NoAnswer`] after every attempt.
    pub fn request(
        &mut self,
        what: &'static str,
        cmd_id: u16,
        data: &[u8],
        to: Option<SocketAddr>,
    ) -> Result<Vec<u8>, LivoxError> {
        let to = to.unwrap_or(self.to);
        let mut buf = [0u8; wire::CONTROL_MAX_LEN];
        let mut rx = [0u8; 2048];
        for attempt in 0..self.attempts {
            self.seq = self.seq % 65535 + 1;
            let n = wire::write_control(&mut buf, self.seq, cmd_id, FrameKind::Request, 0, data)
                .map_err(|_| LivoxError::NotReady(format!("{what}: request too long")))?;
            if attempt > 0 {
                tracing::warn!(target: "p2m::livox", "no acknowledgement of {what}; attempt {}", attempt + 1);
            }
            self.sock
                .send_to(&buf[..n], to)
                .map_err(|e| LivoxError::Io(format!("send {what}"), e))?;
            let deadline = Instant::now() + self.timeout;
            while Instant::now() < deadline {
                let (m, from) = match self.sock.recv_from(&mut rx) {
                    Ok(x) => x,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                        ) =>
                    {
                        continue
                    }
                    Err(e) => return Err(LivoxError::Io(format!("receive {what}"), e)),
                };
                let ok_src = matches!(from, SocketAddr::V4(a) if *a.ip() == self.sensor_ip);
                let f = match ControlFrame::new_checked(&rx[..m]) {
                    Ok(f) if ok_src => f,
                    _ => {
                        self.ignored += 1;
                        continue;
                    }
                };
                if f.kind() == FrameKind::Ack && f.cmd_id() == cmd_id && f.seq() == self.seq {
                    return Ok(f.data().to_vec());
                }
                self.ignored += 1;
            }
        }
        Err(LivoxError::NoAnswer(what))
    }

    /// Writes key-values; returns whether the sensor needs a reboot for them.
    ///
    /// # Errors
    /// No answer, or a refusal naming the key.
    pub fn configure(
        &mut self,
        what: &'static str,
        kv: &[(u16, &[u8])],
    ) -> Result<bool, LivoxError> {
        let ack = self.request(what, cmd::CONFIGURE, &wire::kv_payload(kv), None)?;
        let (code, key) = wire::configure_ack(&ack).map_err(|_| LivoxError::NoAnswer(what))?;
        match code {
            0 => Ok(false),
            0x21 => Ok(true),
            _ => Err(LivoxError::Refused { what, code, key }),
        }
    }

    /// Reads keys.
    ///
    /// # Errors
    /// No answer, a refusal, or a malformed answer.
    pub fn inquire(&mut self, keys: &[u16]) -> Result<Vec<(u16, Vec<u8>)>, LivoxError> {
        let ack = self.request("an inquiry", cmd::INQUIRE, &wire::inquire_payload(keys), None)?;
        let (code, entries) = wire::inquire_ack_entries(&ack)
            .map_err(|_| LivoxError::NotReady("malformed inquiry answer".into()))?;
        if code != 0 {
            return Err(LivoxError::Refused { what: "an inquiry", code, key: keys[0] });
        }
        entries
            .map(|e| e.map(|(k, v)| (k, v.to_vec())))
            .collect::<Result<_, _>>()
            .map_err(|_| LivoxError::NotReady("malformed inquiry answer".into()))
    }
}

/// Brings the sensor up (spec 5.8): discovery, firmware type and serial, the three stream
/// destinations, Cartesian-high points, non-repetitive scan, IMU on, sampling.
///
/// # Errors
/// A [`LivoxError`] naming the step.
pub fn bring_up(cfg: &LivoxConfig) -> Result<SensorInfo, LivoxError> {
    let mut c = Commander::new(cfg)?;
    if cfg.discovery {
        let ack =
            c.request("discovery", cmd::DISCOVERY, &[], Some(SocketAddr::V4(cfg.discovery_addr)))?;
        let d = wire::Discovery::parse(&ack)
            .map_err(|_| LivoxError::NotReady("malformed discovery answer".into()))?;
        if d.ret_code != 0 || d.dev_type != wire::DEV_TYPE_MID360 {
            return Err(LivoxError::NotReady(format!(
                "discovery: device type {} (return code {}), not a Mid-360 ({})",
                d.dev_type,
                d.ret_code,
                wire::DEV_TYPE_MID360
            )));
        }
        if d.ip != cfg.sensor_ip {
            return Err(LivoxError::NotReady(format!(
                "discovery: the sensor reports address {}, the configuration says {}",
                d.ip, cfg.sensor_ip
            )));
        }
        tracing::info!(target: "p2m::livox", "discovered Mid-360 {} at {}:{}", d.serial, d.ip, d.cmd_port);
        c.to = SocketAddr::from((d.ip, d.cmd_port));
    }
    let info = c.inquire(&[key::FW_TYPE, key::SN])?;
    let get = |k: u16| info.iter().find(|e| e.0 == k).map(|e| e.1.clone());
    match get(key::FW_TYPE).as_deref() {
        Some([1]) => {}
        other => {
            return Err(LivoxError::NotReady(format!(
                "the sensor runs its loader, not its application firmware (FW_TYPE {other:?})"
            )))
        }
    }
    let serial = get(key::SN)
        .map(|s| String::from_utf8_lossy(&s).trim_end_matches('\0').to_string())
        .unwrap_or_default();
    let h = cfg.host_ip;
    let mut reboot = c.configure(
        "the stream destinations",
        &[
            (key::STATE_INFO_HOST, &wire::host_ipcfg(h, cfg.host_push_port, SENSOR_PUSH_PORT)),
            (key::POINTCLOUD_HOST, &wire::host_ipcfg(h, cfg.host_point_port, SENSOR_POINT_PORT)),
            (key::IMU_HOST, &wire::host_ipcfg(h, cfg.host_imu_port, SENSOR_IMU_PORT)),
        ],
    )?;
    reboot |= c.configure(
        "the point format and work mode",
        &[
            (key::PCL_DATA_TYPE, &[DataType::CartesianHigh.byte()]),
            (key::PATTERN_MODE, &[0]),
            (key::IMU_DATA_EN, &[1]),
            (key::WORK_TGT_MODE, &[1]),
        ],
    )?;
    tracing::info!(target: "p2m::livox", "Mid-360 {serial} configured: points to {h}:{}, IMU to {h}:{}", cfg.host_point_port, cfg.host_imu_port);
    Ok(SensorInfo { serial, needs_reboot: reboot })
}

/// The receivers' shared state.
pub struct Receivers {
    /// Counters by reason.
    pub counters: Arc<LivoxCounters>,
    /// The latest IMU sample and its time on the runtime clock.
    pub imu: Arc<Mutex<Option<(i64, wire::ImuSample)>>>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Receivers {
    /// Binds the point and IMU ports and starts a thread for each; point batches go to
    /// `tx` (bounded: a full queue drops and counts). `epoch` is the runtime clock's zero.
    ///
    /// # Errors
    /// [`LivoxError::Io`] if a port is taken.
    pub fn start(
        cfg: &LivoxConfig,
        epoch: Instant,
        tx: SyncSender<LidarBatch>,
    ) -> Result<Self, LivoxError> {
        let counters = Arc::new(LivoxCounters::default());
        let imu = Arc::new(Mutex::new(None));
        let stop = Arc::new(AtomicBool::new(false));
        let points = bind(SocketAddr::from((cfg.host_ip, cfg.host_point_port)), "point port")?;
        let imu_sock = bind(SocketAddr::from((cfg.host_ip, cfg.host_imu_port)), "IMU port")?;
        let mut threads = Vec::new();
        let (c, s, cfg2) = (counters.clone(), stop.clone(), cfg.clone());
        threads.push(
            std::thread::Builder::new()
                .name("livox-points".into())
                .spawn(move || point_loop(&points, &cfg2, epoch, &tx, &c, &s))
                .map_err(|e| LivoxError::Io("spawn".into(), e))?,
        );
        let (c, s, m, ip) = (counters.clone(), stop.clone(), imu.clone(), cfg.sensor_ip);
        threads.push(
            std::thread::Builder::new()
                .name("livox-imu".into())
                .spawn(move || imu_loop(&imu_sock, ip, epoch, &m, &c, &s))
                .map_err(|e| LivoxError::Io("spawn".into(), e))?,
        );
        Ok(Receivers { counters, imu, stop, threads })
    }

    /// Stops the threads.
    pub fn stop(self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads {
            let _ = t.join();
        }
    }
}

fn now_us(epoch: Instant) -> i64 {
    epoch.elapsed().as_micros() as i64
}

/// Classifies one datagram of the point stream; `None` when it is not to be used.
#[derive(Debug, Default)]
pub struct PointStream {
    seq: wire::SeqTracker,
    clock: ClockMap,
    last_time_type: Option<u8>,
}

impl PointStream {
    /// Checks `datagram` from `from` and, when it is a usable point packet, returns its
    /// batch. `local_us` is its receive time on the runtime clock.
    pub fn accept(
        &mut self,
        datagram: &[u8],
        from: SocketAddr,
        cfg: &LivoxConfig,
        local_us: i64,
        c: &LivoxCounters,
    ) -> Option<LidarBatch> {
        if !matches!(from, SocketAddr::V4(a) if *a.ip() == cfg.sensor_ip) {
            count(&c.wrong_source, "point datagram from another address", from);
            return None;
        }
        let p = match DataPacket::new_checked(datagram) {
            Ok(p) => p,
            Err(e) => {
                let ctr = match e {
                    wire::WireError::Truncated => &c.truncated,
                    wire::WireError::BadVersion => &c.bad_version,
                    wire::WireError::UnknownDataType => &c.unknown_type,
                    _ => &c.bad_length,
                };
                count(ctr, "malformed point packet", e);
                return None;
            }
        };
        if p.data_type() == DataType::Imu {
            count(&c.wrong_stream, "IMU packet on the point port", from);
            return None;
        }
        if self.seq.is_duplicate(p.udp_cnt()) {
            count(&c.duplicates, "duplicate point packet", p.udp_cnt());
            return None;
        }
        match p.crc() {
            DataCrc::Ok => {}
            DataCrc::Absent => count(&c.crc_absent, "point packet without CRC", p.udp_cnt()),
            DataCrc::Mismatch => {
                count(&c.crc_mismatch, "point packet CRC mismatch", p.udp_cnt());
                if cfg.crc == CrcPolicy::Drop {
                    return None;
                }
            }
        }
        match self.seq.observe(p.udp_cnt()) {
            // Duplicates were dropped before the CRC.
            SeqEvent::First | SeqEvent::InOrder | SeqEvent::Duplicate => {}
            SeqEvent::Lost(n) => {
                let total = c.lost.fetch_add(u64::from(n), Ordering::Relaxed) + u64::from(n);
                tracing::debug!(target: "p2m::livox", "{n} point packets lost ({total} in all)");
            }
            SeqEvent::Reordered => count(&c.reordered, "point packet counter jumped", p.udp_cnt()),
        }
        if self.last_time_type.is_some_and(|t| t != p.time_type()) {
            tracing::warn!(target: "p2m::livox", "time source changed to {}", p.time_type());
        }
        self.last_time_type = Some(p.time_type());
        let dev_us = (p.timestamp_ns() / 1000) as i64;
        let resets = self.clock.resets();
        self.clock.observe(dev_us, local_us);
        if self.clock.resets() != resets {
            count(&c.clock_resets, "sensor time base changed", p.timestamp_ns());
        }
        let time_us = self.clock.to_local(dev_us)?;
        let mut b = LidarBatch {
            time_us,
            device_ns: p.timestamp_ns(),
            udp_cnt: p.udp_cnt(),
            points: [[0.0; 3]; wire::POINTS_PER_PACKET],
            len: 0,
        };
        let mut empty = 0;
        for i in 0..p.dot_num() {
            if let Some((q, _)) = p.point(i) {
                if q == [0.0; 3] {
                    empty += 1;
                } else if b.len < b.points.len() {
                    b.points[b.len] = q;
                    b.len += 1;
                }
            }
        }
        c.empty_points.fetch_add(empty, Ordering::Relaxed);
        c.points_accepted.fetch_add(1, Ordering::Relaxed);
        Some(b)
    }
}

fn point_loop(
    sock: &UdpSocket,
    cfg: &LivoxConfig,
    epoch: Instant,
    tx: &SyncSender<LidarBatch>,
    c: &LivoxCounters,
    stop: &AtomicBool,
) {
    let mut buf = [0u8; 8192];
    let mut stream = PointStream::default();
    while !stop.load(Ordering::Relaxed) {
        let (n, from) = match sock.recv_from(&mut buf) {
            Ok(x) => x,
            Err(_) => continue,
        };
        let Some(b) = stream.accept(&buf[..n], from, cfg, now_us(epoch), c) else { continue };
        match tx.try_send(b) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                count(&c.queue_full, "tick queue full, packet dropped", b.udp_cnt)
            }
            Err(TrySendError::Disconnected(_)) => return,
        }
    }
}

fn imu_loop(
    sock: &UdpSocket,
    sensor: Ipv4Addr,
    epoch: Instant,
    latest: &Mutex<Option<(i64, wire::ImuSample)>>,
    c: &LivoxCounters,
    stop: &AtomicBool,
) {
    let mut buf = [0u8; 2048];
    while !stop.load(Ordering::Relaxed) {
        let Ok((n, from)) = sock.recv_from(&mut buf) else { continue };
        if !matches!(from, SocketAddr::V4(a) if *a.ip() == sensor) {
            count(&c.wrong_source, "IMU datagram from another address", from);
            continue;
        }
        match DataPacket::new_checked(&buf[..n]) {
            Ok(p) if p.data_type() == DataType::Imu && p.crc() != DataCrc::Mismatch => {
                if let Some(s) = p.imu(p.dot_num() - 1) {
                    if let Ok(mut l) = latest.lock() {
                        *l = Some((now_us(epoch), s));
                    }
                    c.imu_accepted.fetch_add(1, Ordering::Relaxed);
                }
            }
            Ok(p) if p.data_type() != DataType::Imu => {
                count(&c.wrong_stream, "point packet on the IMU port", from)
            }
            Ok(_) => count(&c.crc_mismatch, "IMU packet CRC mismatch", from),
            Err(e) => count(&c.bad_length, "malformed IMU packet", e),
        }
    }
}
