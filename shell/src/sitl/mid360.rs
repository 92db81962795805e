//! An emulated Mid-360 on UDP: it answers discovery, configuration and inquiry like the
//! sensor (spec section 5), and sends the simulator's packets as real SDK2 point and IMU
//! packets to the destinations the host configured, from the sensor's ports.

use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use p2m_proto::livox::client::{SENSOR_IMU_PORT, SENSOR_POINT_PORT};
use p2m_proto::livox::wire::{self, cmd, key, ControlFrame, FrameKind, ImuSample};

/// The sensor's configurable state, as the host wrote it.
#[derive(Debug, Clone, Default)]
pub struct SensorState {
    /// Point stream destination.
    pub points_to: Option<SocketAddr>,
    /// IMU stream destination.
    pub imu_to: Option<SocketAddr>,
    /// Work mode (1 sampling).
    pub work_mode: u8,
    /// IMU on.
    pub imu_on: bool,
    /// Control requests answered.
    pub requests: u64,
}

/// The emulated sensor.
pub struct Mid360Emu {
    /// Its state.
    pub state: Arc<Mutex<SensorState>>,
    points: UdpSocket,
    imu: UdpSocket,
    stray: Option<UdpSocket>,
    stop: Arc<AtomicBool>,
    udp_cnt: u16,
    imu_cnt: u16,
    /// Device time at simulation time 0, ns (the sensor was powered on earlier).
    pub boot_offset_ns: u64,
}

/// One point packet to send: the simulator's packet (points in the sensor frame, the
/// zero vector for no return).
#[derive(Debug, Clone, Copy)]
pub struct OutPacket {
    /// Time of the first point, ns of simulation.
    pub time_ns: u64,
    /// Last point minus first, ns.
    pub interval_ns: u64,
    /// Points, m.
    pub points: [[f32; 3]; wire::POINTS_PER_PACKET],
    /// Reflectivity.
    pub reflectivity: [u8; wire::POINTS_PER_PACKET],
}

/// How a packet goes out (the faults).
#[derive(Debug, Clone, Copy)]
pub struct Delivery {
    /// Copies sent.
    pub copies: u32,
    /// Flip a byte at this offset (modulo the covered length).
    pub corrupt: Option<usize>,
    /// From the wrong address.
    pub stray: bool,
}

/// The serial number it reports.
pub const SERIAL: &str = "47MDSITL000001";

impl Mid360Emu {
    /// Binds the sensor's ports on `ip` (discovery 56000, commands `cmd_port`, data
    /// 56300/56400) and starts answering; `stray_ip`, if set, is an address the flood of
    /// wrong-source packets is sent from.
    ///
    /// # Errors
    /// A port that cannot be bound.
    pub fn start(
        ip: Ipv4Addr,
        cmd_port: u16,
        discovery_port: u16,
        stray_ip: Option<Ipv4Addr>,
    ) -> std::io::Result<Self> {
        let state = Arc::new(Mutex::new(SensorState::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let ctrl = UdpSocket::bind(SocketAddrV4::new(ip, cmd_port))?;
        let disc = UdpSocket::bind(SocketAddrV4::new(ip, discovery_port))?;
        for (sock, name) in [(ctrl, "mid360-ctrl"), (disc, "mid360-discovery")] {
            sock.set_read_timeout(Some(Duration::from_millis(50)))?;
            let (st, stp) = (state.clone(), stop.clone());
            std::thread::Builder::new()
                .name(name.into())
                .spawn(move || control_loop(&sock, ip, cmd_port, &st, &stp))?;
        }
        let stray = match stray_ip {
            Some(s) => Some(UdpSocket::bind(SocketAddrV4::new(s, 0))?),
            None => None,
        };
        Ok(Mid360Emu {
            state,
            points: UdpSocket::bind(SocketAddrV4::new(ip, SENSOR_POINT_PORT))?,
            imu: UdpSocket::bind(SocketAddrV4::new(ip, SENSOR_IMU_PORT))?,
            stray,
            stop,
            udp_cnt: 0,
            imu_cnt: 0,
            boot_offset_ns: 7_000_000_000,
        })
    }

    /// Whether the host has it sampling, and where the points go.
    pub fn destination(&self) -> Option<(SocketAddr, Option<SocketAddr>)> {
        let s = self.state.lock().ok()?;
        (s.work_mode == 1).then_some(())?;
        Some((s.points_to?, if s.imu_on { s.imu_to } else { None }))
    }

    /// Sends one point packet; `how` says how many copies, whether a byte is flipped after
    /// the CRC was computed, and whether it goes out from the wrong address.
    pub fn send_points(&mut self, to: SocketAddr, pk: &OutPacket, how: Delivery) {
        let mut buf = [0u8; wire::DATA_HEADER_LEN + wire::POINTS_PER_PACKET * 14];
        let cnt = self.udp_cnt;
        self.udp_cnt = self.udp_cnt.wrapping_add(1);
        let t = pk.time_ns + self.boot_offset_ns;
        wire::write_point_packet(&mut buf, cnt, t, pk.interval_ns, &pk.points, &pk.reflectivity);
        if let Some(i) = how.corrupt {
            // Within the CRC's coverage (timestamp and data).
            let j = wire::DATA_HEADER_LEN - 8 + i % (buf.len() - wire::DATA_HEADER_LEN + 8);
            buf[j] ^= 0x5a;
        }
        let sock = match (&self.stray, how.stray) {
            (Some(s), true) => s,
            _ => &self.points,
        };
        for _ in 0..how.copies.max(1) {
            let _ = sock.send_to(&buf, to);
        }
    }

    /// Sends one IMU sample.
    pub fn send_imu(&mut self, to: SocketAddr, time_ns: u64, s: &ImuSample) {
        let mut buf = [0u8; wire::DATA_HEADER_LEN + 24];
        let cnt = self.imu_cnt;
        self.imu_cnt = self.imu_cnt.wrapping_add(1);
        wire::write_imu_packet(&mut buf, cnt, time_ns + self.boot_offset_ns, s);
        let _ = self.imu.send_to(&buf, to);
    }
}

impl Drop for Mid360Emu {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

fn ack(sock: &UdpSocket, to: SocketAddr, req: &ControlFrame<'_>, data: &[u8]) {
    let mut out = [0u8; wire::CONTROL_MAX_LEN];
    if let Ok(n) = wire::write_control(&mut out, req.seq(), req.cmd_id(), FrameKind::Ack, 1, data) {
        let _ = sock.send_to(&out[..n], to);
    }
}

fn control_loop(
    sock: &UdpSocket,
    ip: Ipv4Addr,
    cmd_port: u16,
    state: &Mutex<SensorState>,
    stop: &AtomicBool,
) {
    let mut buf = [0u8; 2048];
    while !stop.load(Ordering::Relaxed) {
        let Ok((n, from)) = sock.recv_from(&mut buf) else { continue };
        let Ok(f) = ControlFrame::new_checked(&buf[..n]) else { continue };
        if f.kind() != FrameKind::Request {
            continue;
        }
        if let Ok(mut s) = state.lock() {
            s.requests += 1;
        }
        match f.cmd_id() {
            cmd::DISCOVERY => {
                let d = wire::Discovery {
                    ret_code: 0,
                    dev_type: wire::DEV_TYPE_MID360,
                    serial: SERIAL.into(),
                    ip,
                    cmd_port,
                };
                ack(sock, from, &f, &d.encode());
            }
            cmd::CONFIGURE => {
                let mut code = 0u8;
                let mut bad_key = 0u16;
                match wire::kv_entries(f.data()) {
                    Ok(entries) => {
                        for e in entries {
                            let Ok((k, v)) = e else {
                                code = 0x24;
                                break;
                            };
                            let Ok(mut s) = state.lock() else { break };
                            let ok = match k {
                                key::POINTCLOUD_HOST | key::IMU_HOST | key::STATE_INFO_HOST => {
                                    match wire::parse_host_ipcfg(v) {
                                        Some((a, hp, _)) => {
                                            let dst = Some(SocketAddr::from((a, hp)));
                                            match k {
                                                key::POINTCLOUD_HOST => s.points_to = dst,
                                                key::IMU_HOST => s.imu_to = dst,
                                                _ => {}
                                            }
                                            true
                                        }
                                        None => false,
                                    }
                                }
                                key::PCL_DATA_TYPE => v == [1],
                                key::PATTERN_MODE => v == [0],
                                key::IMU_DATA_EN => {
                                    s.imu_on = v == [1];
                                    v.len() == 1
                                }
                                key::WORK_TGT_MODE => {
                                    s.work_mode = v.first().copied().unwrap_or(0);
                                    v.len() == 1
                                }
                                _ => false,
                            };
                            if !ok {
                                code = 0x03;
                                bad_key = k;
                                break;
                            }
                        }
                    }
                    Err(_) => code = 0x23,
                }
                let mut d = [code, 0, 0];
                d[1..3].copy_from_slice(&bad_key.to_le_bytes());
                ack(sock, from, &f, &d);
            }
            cmd::INQUIRE => {
                let keys = wire::inquire_keys(f.data()).unwrap_or_default();
                let mut entries: Vec<u8> = Vec::new();
                let mut n = 0u16;
                let work = state.lock().map(|s| s.work_mode).unwrap_or(0);
                for k in keys {
                    let v: Vec<u8> = match k {
                        key::FW_TYPE => vec![1],
                        key::SN => {
                            let mut sn = [0u8; 16];
                            sn[..SERIAL.len()].copy_from_slice(SERIAL.as_bytes());
                            sn.to_vec()
                        }
                        key::CUR_WORK_STATE => vec![if work == 1 { 1 } else { 2 }],
                        _ => continue,
                    };
                    wire::push_kv(&mut entries, k, &v);
                    n += 1;
                }
                let mut d = vec![0u8];
                d.extend_from_slice(&n.to_le_bytes());
                d.extend_from_slice(&entries);
                ack(sock, from, &f, &d);
            }
            _ => ack(sock, from, &f, &[0x20, 0, 0]),
        }
    }
}
