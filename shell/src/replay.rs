//! `p2m replay`: the pipeline on a tcpdump capture of Livox traffic, deterministic.
//!
//! The capture (pcap or pcapng; Ethernet, Linux cooked, loopback/null or raw IPv4 links) is
//! read in order; UDP datagrams to the configured point port go through the same acceptance
//! as in flight (source address, header, duplicates, CRC, counters), stamped with their
//! capture time. The state comes from a MAVLink telemetry log (`.tlog`: each frame after an
//! 8-byte big-endian microsecond timestamp) through the PX4 link's state, or, without one,
//! is a stationary vehicle at the origin, level, heading east (a bench capture). Ticks run
//! every 20 ms of capture time from the first packet, through the core pipeline and the
//! supervisor (as if in OFFBOARD); every stage's output is written as `.npy`, and the whole
//! run as MCAP.

use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};

use mavlink::dialects::common::MavMessage;
use p2m_core::dims::{MAP_H, MAP_W};
use p2m_core::flow::{BlockMatcher, FlowEstimator};
use p2m_core::frame::Pose;
use pcap_file::pcap::PcapReader;
use pcap_file::pcapng::{Block, PcapNgReader};
use serde::Serialize;

use crate::fly::config::FlyConfig;
use crate::fly::supervisor::{Supervisor, VehicleSide};
use crate::fly::{
    core_batches, pose_batches, vehicle_state, AttitudeHistory, FlowChoice, PositionHistory,
};
use crate::livox::client::{LidarBatch, LivoxCounters, PointStream};
use crate::px4::{Px4Config, Px4State};
use crate::record::{tick_record, Recorder};

/// One UDP datagram from the capture.
#[derive(Debug, Clone)]
pub struct Datagram {
    /// Capture time, us.
    pub t_us: i64,
    /// Source.
    pub from: SocketAddr,
    /// Destination port.
    pub dst_port: u16,
    /// Payload.
    pub payload: Vec<u8>,
}

/// What was in the capture besides usable datagrams.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct CaptureCounts {
    /// Frames read.
    pub frames: u64,
    /// UDP datagrams.
    pub udp: u64,
    /// Not IPv4/UDP, or an unknown link type.
    pub other: u64,
    /// IP fragments (not reassembled).
    pub fragments: u64,
    /// Truncated frames.
    pub truncated: u64,
}

/// The IPv4/UDP datagram of a link-layer frame.
pub fn udp_of(
    link: u32,
    frame: &[u8],
    c: &mut CaptureCounts,
) -> Option<(SocketAddr, u16, Vec<u8>)> {
    let ip = match link {
        1 => {
            // Ethernet, with up to two VLAN tags.
            let mut off = 12;
            let mut et = u16::from_be_bytes([*frame.get(off)?, *frame.get(off + 1)?]);
            while et == 0x8100 || et == 0x88a8 {
                off += 4;
                et = u16::from_be_bytes([*frame.get(off)?, *frame.get(off + 1)?]);
            }
            if et != 0x0800 {
                c.other += 1;
                return None;
            }
            frame.get(off + 2..)?
        }
        113 => {
            if u16::from_be_bytes([*frame.get(14)?, *frame.get(15)?]) != 0x0800 {
                c.other += 1;
                return None;
            }
            frame.get(16..)?
        }
        0 | 108 => frame.get(4..)?,
        101 | 228 => frame,
        _ => {
            c.other += 1;
            return None;
        }
    };
    if ip.len() < 20 || ip[0] >> 4 != 4 {
        c.other += 1;
        return None;
    }
    let ihl = usize::from(ip[0] & 15) * 4;
    let total = usize::from(u16::from_be_bytes([ip[2], ip[3]]));
    if ip[9] != 17 {
        c.other += 1;
        return None;
    }
    let frag = u16::from_be_bytes([ip[6], ip[7]]);
    if frag & 0x2000 != 0 || frag & 0x1fff != 0 {
        c.fragments += 1;
        return None;
    }
    if ip.len() < total || total < ihl + 8 || ihl < 20 {
        c.truncated += 1;
        return None;
    }
    let udp = &ip[ihl..total];
    let src = Ipv4Addr::new(ip[12], ip[13], ip[14], ip[15]);
    let sport = u16::from_be_bytes([udp[0], udp[1]]);
    let dport = u16::from_be_bytes([udp[2], udp[3]]);
    let ulen = usize::from(u16::from_be_bytes([udp[4], udp[5]]));
    if ulen < 8 || ulen > udp.len() {
        c.truncated += 1;
        return None;
    }
    c.udp += 1;
    Some((SocketAddr::from((src, sport)), dport, udp[8..ulen].to_vec()))
}

/// Reads every UDP datagram of a pcap or pcapng file, in file order.
///
/// # Errors
/// The file or its format.
pub fn read_capture(path: &Path) -> Result<(Vec<Datagram>, CaptureCounts), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let name = path.display().to_string();
    let mut c = CaptureCounts::default();
    let mut out = Vec::new();
    let mut push = |t_us: i64, link: u32, data: &[u8], c: &mut CaptureCounts| {
        c.frames += 1;
        if let Some((from, dst_port, payload)) = udp_of(link, data, c) {
            out.push(Datagram { t_us, from, dst_port, payload });
        }
    };
    if bytes.get(..4) == Some(&[0x0a, 0x0d, 0x0d, 0x0a]) {
        let mut r = PcapNgReader::new(&bytes[..]).map_err(|e| format!("{name}: {e}"))?;
        while let Some(b) = r.next_block() {
            let packet = match b.map_err(|e| format!("{name}: {e}"))? {
                Block::EnhancedPacket(p) => Some((p.interface_id, p.timestamp, p.data.to_vec())),
                _ => None,
            };
            if let Some((iface, ts, data)) = packet {
                let link =
                    r.interfaces().get(iface as usize).map_or(u32::MAX, |i| u32::from(i.linktype));
                push(ts.as_micros() as i64, link, &data, &mut c);
            }
        }
    } else {
        let mut r = PcapReader::new(&bytes[..])
            .map_err(|e| format!("{name}: not a pcap or pcapng file ({e})"))?;
        let link = u32::from(r.header().datalink);
        while let Some(p) = r.next_packet() {
            let p = p.map_err(|e| format!("{name}: {e}"))?;
            push(p.timestamp.as_micros() as i64, link, &p.data, &mut c);
        }
    }
    Ok((out, c))
}

/// MAVLink frames of a telemetry log with their times, us: each record is an 8-byte
/// big-endian timestamp and one MAVLink 1 or 2 frame. Records that do not parse are skipped
/// (the reader resynchronises on the next byte).
///
/// # Errors
/// The file.
pub fn read_tlog(path: &Path) -> Result<Vec<(i64, mavlink::MavHeader, MavMessage)>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::new();
    let mut i = 0;
    while i + 8 + 8 <= bytes.len() {
        let t = u64::from_be_bytes(bytes[i..i + 8].try_into().unwrap_or([0; 8])) as i64;
        let f = &bytes[i + 8..];
        let len = match f[0] {
            0xFD => 12 + usize::from(f[1]) + if f[2] & 1 == 1 { 13 } else { 0 },
            0xFE => 8 + usize::from(f[1]),
            _ => 0,
        };
        if len == 0 || len > f.len() {
            i += 1;
            continue;
        }
        match mavlink::MavlinkReader::new(&f[..len]).read_any_message::<MavMessage>() {
            Ok((h, m)) => {
                out.push((t, h, m));
                i += 8 + len;
            }
            Err(_) => i += 1,
        }
    }
    Ok(out)
}

/// Replay options.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// The capture.
    pub capture: PathBuf,
    /// The configuration (sensor address and ports, mount, models, flight limits).
    pub config: FlyConfig,
    /// A MAVLink telemetry log for the state.
    pub tlog: Option<PathBuf>,
    /// The goal, m (ENU).
    pub goal_m: [f32; 3],
    /// Output folder.
    pub out: PathBuf,
}

/// What a replay did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ReplaySummary {
    /// Ticks run.
    pub ticks: u64,
    /// The capture's frames.
    pub capture: CaptureCounts,
    /// Point batches used.
    pub batches: u64,
    /// Datagrams to other ports.
    pub other_ports: u64,
    /// Point batches before the first state (telemetry log), not used.
    pub unposed_batches: u64,
    /// LiDAR counters (as in flight).
    pub lidar: Vec<(String, u64)>,
    /// Ticks whose command was the policy's.
    pub policy_ticks: u64,
    /// Brake episodes and ticks by reason.
    pub failsafes: Vec<(String, u64, u64)>,
}

/// Replays a capture.
///
/// # Errors
/// Reading the inputs, loading the models, writing the outputs.
pub fn run(o: &ReplayOptions) -> Result<ReplaySummary, String> {
    let (policy, flow) = crate::fly::load_models(&o.config)?;
    match flow {
        FlowChoice::Int8(net) => replay_with(o, &policy, *net),
        FlowChoice::Block => replay_with(o, &policy, BlockMatcher::new()),
        FlowChoice::None => replay_with(o, &policy, p2m_core::NoFlow),
    }
}

fn replay_with<E: FlowEstimator>(
    o: &ReplayOptions,
    policy: &[u8],
    est: E,
) -> Result<ReplaySummary, String> {
    let cfg = &o.config;
    let (grams, counts) = read_capture(&o.capture)?;
    let tlog = match &o.tlog {
        Some(p) => read_tlog(p)?,
        None => Vec::new(),
    };
    std::fs::create_dir_all(&o.out).map_err(|e| format!("{}: {e}", o.out.display()))?;
    let mut pipeline = crate::fly::configured_pipeline(cfg, policy, est)?;
    let rec = Recorder::create(&o.out.join("replay.mcap"))?;
    let lc = LivoxCounters::default();
    let mut stream = PointStream::default();
    let mut sum = ReplaySummary { capture: counts, ..Default::default() };
    let px4cfg = Px4Config::default();
    let mut px4 = Px4State::default();
    let mut pos_hist = PositionHistory::default();
    let mut att_hist = AttitudeHistory::default();
    let mut poses: Vec<Pose> = Vec::new();
    let mut sup = Supervisor::default();
    let lim = cfg.flight.limits();
    let Some(first) =
        grams.iter().find(|g| g.dst_port == cfg.lidar.host_point_port).map(|g| g.t_us)
    else {
        return Err(format!(
            "{}: no datagram to the point port {} (lidar.host_point_port)",
            o.capture.display(),
            cfg.lidar.host_point_port
        ));
    };
    let last = grams.last().map_or(first, |g| g.t_us);
    let tick_us = p2m_core::dims::TICK_US;
    let (mut gi, mut ti) = (0usize, 0usize);
    let mut pending: Vec<LidarBatch> = Vec::new();
    let mut last_lidar: Option<i64> = None;
    let (mut maps, mut flows, mut cmds, mut flags, mut times) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut t = first + tick_us;
    while t <= last + 5 * tick_us {
        while ti < tlog.len() && tlog[ti].0 <= t {
            px4.handle(&px4cfg, &tlog[ti].1, &tlog[ti].2, tlog[ti].0);
            ti += 1;
        }
        pending.clear();
        while gi < grams.len() && grams[gi].t_us <= t {
            let g = &grams[gi];
            gi += 1;
            if g.dst_port != cfg.lidar.host_point_port {
                sum.other_ports += 1;
                continue;
            }
            if let Some(b) = stream.accept(&g.payload, g.from, &cfg.lidar, g.t_us, &lc) {
                pending.push(b);
            }
        }
        if !pending.is_empty() {
            last_lidar = Some(t);
        }
        if o.tlog.is_none() {
            // A bench capture: stationary at the origin, level, heading east.
            px4.position = Some((t, [0.0; 3], [0.0; 3]));
            px4.attitude = Some((t, [1.0, 0.0, 0.0, 0.0]));
        }
        let vs = vehicle_state(&px4, &mut pos_hist, &mut att_hist);
        sum.unposed_batches += pose_batches(&mut pending, &mut poses, &pos_hist, &att_hist);
        let batches = core_batches(&pending, &poses);
        let cmd = pipeline.tick(t, &batches, &vs, o.goal_m);
        let age = t.saturating_sub(vs.time_us);
        let side = VehicleSide {
            offboard: true,
            heartbeat_fresh: true,
            position_m: vs.position_m,
            velocity_m_s: vs.velocity_m_s,
            state_age_us: age,
            lidar_age_us: last_lidar.map_or(i64::MAX, |l| t - l),
        };
        let (accel, reason, _) = sup.decide(&cmd, &side, o.goal_m, &lim);
        pipeline.commanded(accel);
        sum.policy_ticks += u64::from(reason.is_none());
        sum.batches += batches.len() as u64;
        let r = tick_record(
            t,
            &pipeline,
            &vs,
            age,
            o.goal_m,
            &batches,
            &cmd,
            accel,
            reason.map(|r| r.name()),
        );
        maps.extend_from_slice(&r.distance_map);
        flows.extend_from_slice(&r.flow);
        cmds.extend_from_slice(&accel);
        flags.push(cmd.status.flags());
        times.push(t);
        // A replay is not real time: wait for the writer rather than drop.
        rec.record_blocking(r);
        sum.ticks += 1;
        t += tick_us;
    }
    rec.finish()?;
    let n = sum.ticks;
    let w = |f: &str| o.out.join(f);
    crate::npy::write_f32(&w("distance_map.npy"), &[n, MAP_W as u64, MAP_H as u64], &maps)?;
    crate::npy::write_f32(&w("flow.npy"), &[n, 2, MAP_W as u64, MAP_H as u64], &flows)?;
    crate::npy::write_f32(&w("command.npy"), &[n, 3], &cmds)?;
    crate::npy::write(&w("flags.npy"), &[n], &flags)?;
    crate::npy::write(&w("time_us.npy"), &[n], &times)?;
    sum.lidar = lc.snapshot().into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    sum.failsafes = sup.summary().into_iter().map(|(a, b, c)| (a.to_string(), b, c)).collect();
    let j = serde_json::to_string_pretty(&sum).map_err(|e| e.to_string())?;
    std::fs::write(w("summary.json"), j).map_err(|e| e.to_string())?;
    Ok(sum)
}
