//! The receiver threads: point and IMU datagrams checked, counted and turned into timed
//! batches for the tick.

use super::*;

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
