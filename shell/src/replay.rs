//! `p2m replay`: the flight's tick step ([`Step`], the one `p2m fly` runs) on recorded
//! inputs, deterministic. Two kinds of input:
//!
//! * **A flight's own recording** (`p2m fly --record`, MCAP): every tick's inputs as the
//!   flight had them (the batches and the autopilot state, bit for bit), run through the
//!   same step in the same order, so every command, braking ticks included, is the one the
//!   flight sent; the replay compares them and says so (PX4's replay of a ulog is the
//!   model). The models and limits are the configuration's, so a changed model or setting
//!   can be tried on a real flight.
//! * **A tcpdump capture** of Livox traffic (pcap or pcapng; Ethernet, Linux cooked,
//!   loopback/null or raw IPv4 links), read in order; UDP datagrams to the configured point
//!   port go through the same acceptance as in flight (source address, header, duplicates,
//!   CRC, counters), stamped with their capture time. The state comes from a MAVLink
//!   telemetry log (`.tlog`: each frame after an 8-byte big-endian microsecond timestamp)
//!   through the PX4 link's state, or, without one, is a stationary vehicle at the origin,
//!   level, heading east (a bench capture). Ticks run every 20 ms of capture time from the
//!   first packet, through the step (as if in OFFBOARD with the autopilot's heartbeat
//!   fresh).
//!
//! Either way every stage's output is written as `.npy`, and the whole run as MCAP (itself
//! a recording that replays).

use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};

use mavlink::dialects::common::MavMessage;
use p2m_core::dims::{MAP_H, MAP_W};
use p2m_core::flow::{BlockMatcher, FlowEstimator};
use p2m_proto::livox::client::{LidarBatch, LivoxCounters, PointStream};
use p2m_proto::px4::{Px4Config, Px4State, PX4_MAIN_OFFBOARD};
use pcap_file::pcap::PcapReader;
use pcap_file::pcapng::{Block, PcapNgReader};
use serde::Serialize;

use crate::fly::config::FlyConfig;
use crate::fly::step::{AutopilotState, Step};
use crate::fly::FlowChoice;
use crate::record::{Record, Recorder};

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
    /// The capture (pcap, pcapng) or a flight's recording (MCAP).
    pub capture: PathBuf,
    /// The configuration (sensor address and ports, mount, models, flight limits).
    pub config: FlyConfig,
    /// A MAVLink telemetry log for the state (captures only).
    pub tlog: Option<PathBuf>,
    /// The goal, m (ENU); default: a recording's own, `0,10,0` for a capture.
    pub goal_m: Option<[f32; 3]>,
    /// Output folder.
    pub out: PathBuf,
}

/// A capture's goal when none is given, ENU m.
pub const CAPTURE_GOAL_M: [f32; 3] = [0.0, 10.0, 0.0];

/// A recording's commands against the replay's.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct RecordingCheck {
    /// Ticks with recorded inputs.
    pub ticks: u64,
    /// Ticks missing from the recording (dropped by the flight's writer): the replay
    /// diverges from the first.
    pub missing_ticks: u64,
    /// Ticks whose recorded command was compared.
    pub compared: u64,
    /// Of those, commands (acceleration or heading) that differ in any bit.
    pub differing: u64,
    /// The first tick that differs.
    pub first_differing_tick: Option<u64>,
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
    /// A recording's commands against the replay's (recordings only).
    pub recording: Option<RecordingCheck>,
}

/// Replays a capture or a recording.
///
/// # Errors
/// Reading the inputs, loading the models, writing the outputs.
pub fn run(o: &ReplayOptions) -> Result<ReplaySummary, String> {
    let crate::fly::Models { policy, flow, .. } = crate::fly::load_models(&o.config)?;
    match flow {
        FlowChoice::Int8(net) => replay_with(o, &policy, *net),
        FlowChoice::Block => replay_with(o, &policy, BlockMatcher::new()),
        FlowChoice::Association(c) => replay_with(o, &policy, crate::fly::associator(c)?),
        FlowChoice::None => replay_with(o, &policy, p2m_core::NoFlow),
    }
}

/// Whether `bytes` are MCAP (its magic).
pub fn is_mcap(bytes: &[u8]) -> bool {
    bytes.starts_with(b"\x89MCAP0\r\n")
}

/// The replay's outputs, tick by tick.
struct Outputs {
    rec: Recorder,
    maps: Vec<f32>,
    flows: Vec<f32>,
    cmds: Vec<f32>,
    flags: Vec<u32>,
    times: Vec<i64>,
}

impl Outputs {
    fn create(out: &Path) -> Result<Self, String> {
        std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
        let rec = Recorder::create(&out.join("replay.mcap"))?;
        let (maps, flows, cmds, flags, times) = Default::default();
        Ok(Outputs { rec, maps, flows, cmds, flags, times })
    }

    fn push(&mut self, r: Record) {
        let t = &r.tick;
        self.maps.extend_from_slice(&t.distance_map);
        self.flows.extend_from_slice(&t.flow);
        self.cmds.extend_from_slice(&t.command);
        self.flags.push(t.flags);
        self.times.push(t.t_us);
        // A replay is not real time: wait for the writer rather than drop.
        self.rec.record_blocking(r);
    }

    fn finish(self, out: &Path) -> Result<(), String> {
        self.rec.finish()?;
        let n = self.times.len() as u64;
        let w = |f: &str| out.join(f);
        crate::npy::write_f32(
            &w("distance_map.npy"),
            &[n, MAP_W as u64, MAP_H as u64],
            &self.maps,
        )?;
        crate::npy::write_f32(&w("flow.npy"), &[n, 3, MAP_W as u64, MAP_H as u64], &self.flows)?;
        crate::npy::write_f32(&w("command.npy"), &[n, 3], &self.cmds)?;
        crate::npy::write(&w("flags.npy"), &[n], &self.flags)?;
        crate::npy::write(&w("time_us.npy"), &[n], &self.times)
    }
}

fn replay_with<E: FlowEstimator>(
    o: &ReplayOptions,
    policy: &[u8],
    est: E,
) -> Result<ReplaySummary, String> {
    let bytes = std::fs::read(&o.capture).map_err(|e| format!("{}: {e}", o.capture.display()))?;
    let sum = if is_mcap(&bytes) {
        let name = o.capture.display().to_string();
        if let Some(t) = &o.tlog {
            return Err(format!(
                "{}: a telemetry log is for captures; {name} is a recording, with its own state",
                t.display()
            ));
        }
        let recording = crate::record::read(&bytes, &name)?;
        drop(bytes);
        let goal = o.goal_m.unwrap_or(recording.inputs[0].goal_m);
        let mut step = Step::new(&o.config, policy, est, goal)?;
        let mut out = Outputs::create(&o.out)?;
        let sum = replay_recording(&recording, &mut step, &mut out);
        out.finish(&o.out)?;
        finish(sum, &step)
    } else {
        drop(bytes);
        let mut step = Step::new(&o.config, policy, est, o.goal_m.unwrap_or(CAPTURE_GOAL_M))?;
        let mut out = Outputs::create(&o.out)?;
        let sum = replay_capture(o, &mut step, &mut out)?;
        out.finish(&o.out)?;
        finish(sum, &step)
    };
    let j = serde_json::to_string_pretty(&sum).map_err(|e| e.to_string())?;
    std::fs::write(o.out.join("summary.json"), j).map_err(|e| e.to_string())?;
    Ok(sum)
}

fn finish<E: FlowEstimator>(mut sum: ReplaySummary, step: &Step<E>) -> ReplaySummary {
    sum.ticks = step.ticks();
    sum.policy_ticks = step.policy_ticks;
    sum.unposed_batches = step.unposed_batches;
    sum.failsafes =
        step.supervisor().summary().into_iter().map(|(a, b, c)| (a.to_string(), b, c)).collect();
    sum
}

/// A flight's recording: each recorded tick's inputs through the step, its command
/// compared with the one the flight sent.
fn replay_recording<E: FlowEstimator>(
    r: &crate::record::Recording,
    step: &mut Step<E>,
    out: &mut Outputs,
) -> ReplaySummary {
    let mut check = RecordingCheck { ticks: r.inputs.len() as u64, ..Default::default() };
    let mut sum = ReplaySummary::default();
    let mut sent = r.ticks.iter().peekable();
    let mut pending: Vec<LidarBatch> = Vec::with_capacity(Step::<E>::MAX_BATCHES);
    let mut expect = r.inputs[0].tick;
    for input in &r.inputs {
        check.missing_ticks += input.tick.saturating_sub(expect);
        expect = input.tick + 1;
        pending.clear();
        for (i, b) in input.batches.iter().enumerate() {
            match b.batch() {
                Ok(b) => pending.push(b),
                Err(e) => {
                    tracing::warn!(target: "p2m::replay", "tick {} batch {i}: {e}; left out", input.tick)
                }
            }
        }
        let mut made = None;
        let mut hook = |rec: Record| made = Some(rec);
        let tick = step.tick(input.t_us, &mut pending, &input.state, Some(&mut hook));
        sum.batches += tick.batches as u64;
        while sent.next_if(|s| s.tick < input.tick).is_some() {}
        if let Some(s) = sent.next_if(|s| s.tick == input.tick) {
            check.compared += 1;
            let same = s.command.map(f32::to_bits) == tick.accel_m_s2.map(f32::to_bits)
                && s.yaw_ned.to_bits() == tick.yaw_ned.to_bits();
            if !same {
                check.differing += 1;
                check.first_differing_tick.get_or_insert(input.tick);
            }
        }
        if let Some(mut rec) = made {
            // The replay's own record keeps the flight's tick index.
            rec.input.tick = input.tick;
            rec.tick.tick = input.tick;
            out.push(rec);
        }
    }
    if check.missing_ticks > 0 {
        tracing::warn!(target: "p2m::replay", "the recording misses {} ticks (dropped by the flight's writer): the replay diverges from the first", check.missing_ticks);
    }
    sum.recording = Some(check);
    sum
}

/// A capture: ticks every 20 ms of capture time from its first point packet.
fn replay_capture<E: FlowEstimator>(
    o: &ReplayOptions,
    step: &mut Step<E>,
    out: &mut Outputs,
) -> Result<ReplaySummary, String> {
    let cfg = &o.config;
    let (grams, counts) = read_capture(&o.capture)?;
    let tlog = match &o.tlog {
        Some(p) => read_tlog(p)?,
        None => Vec::new(),
    };
    let lc = LivoxCounters::default();
    let mut stream = PointStream::default();
    let mut sum = ReplaySummary { capture: counts, ..Default::default() };
    let px4cfg = Px4Config::default();
    let mut px4 = Px4State::default();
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
        if o.tlog.is_none() {
            // A bench capture: stationary at the origin, level, heading east.
            px4.position = Some((t, [0.0; 3], [0.0; 3]));
            px4.attitude = Some((t, [1.0, 0.0, 0.0, 0.0]));
        }
        // As if in OFFBOARD, the autopilot heard.
        let state = AutopilotState {
            main_mode: PX4_MAIN_OFFBOARD,
            heartbeat_us: Some(t),
            ..AutopilotState::of(&px4)
        };
        let mut made = None;
        let mut hook = |rec: Record| made = Some(rec);
        let tick = step.tick(t, &mut pending, &state, Some(&mut hook));
        sum.batches += tick.batches as u64;
        if let Some(rec) = made {
            out.push(rec);
        }
        t += tick_us;
    }
    sum.lidar = lc.snapshot().into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    Ok(sum)
}
