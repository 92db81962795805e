//! MCAP recordings of a flight or a replay, for Foxglove and for `p2m replay`. Per tick:
//!
//! * `/p2m/input`: the tick's inputs as they came ([`InputRecord`]: the autopilot state
//!   the step read, every point batch with its points, bit for bit, the goal), so that
//!   `p2m replay` of the recording runs the same step on the same inputs and gives the same
//!   commands (PX4's replay of a ulog is the model);
//! * `/p2m/tick`: what the tick made of them ([`TickRecord`]: the state used, the stage
//!   outputs, the command sent and its reason), as JSON;
//! * `/p2m/distance_map`: the distance map as a `foxglove.RawImage` (36 x 6, mono8,
//!   nearest = white) so it shows as a picture.
//!
//! Every message carries the tick's index (`tick`): a gap is a tick the recording dropped.
//! The flight loop never waits on the disk: records go through a bounded queue to a writer
//! thread, and a full queue drops the record and counts it.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;

use base64::Engine;
use p2m_core::dims::{MAP_H, MAP_W};
use p2m_proto::livox::client::LidarBatch;
use p2m_proto::livox::wire::POINTS_PER_PACKET;
use serde::{Deserialize, Serialize};

use crate::fly::step::{AutopilotState, Tick};

/// One point batch as recorded.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct BatchRecord {
    /// Time of the first point, us on the runtime clock.
    pub time_us: i64,
    /// The sensor's own time of the first point, ns.
    pub device_ns: u64,
    /// The packet counter.
    pub udp_cnt: u16,
    /// The points, sensor frame, m: x, y, z of each as little-endian f32, base64.
    pub points: String,
}

impl BatchRecord {
    /// The batch as the runtime had it.
    ///
    /// # Errors
    /// Not base64, or not whole points, or more than a packet holds.
    pub fn batch(&self) -> Result<LidarBatch, String> {
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(&self.points)
            .map_err(|e| format!("points: {e}"))?;
        let n = bytes.len() / 12;
        if bytes.len() % 12 != 0 || n > POINTS_PER_PACKET {
            return Err(format!(
                "points: {} bytes is not 1 to {POINTS_PER_PACKET} points",
                bytes.len()
            ));
        }
        let mut b = LidarBatch {
            time_us: self.time_us,
            device_ns: self.device_ns,
            udp_cnt: self.udp_cnt,
            points: [[0.0; 3]; POINTS_PER_PACKET],
            len: n,
        };
        for (p, c) in b.points.iter_mut().zip(bytes.chunks_exact(12)) {
            for (v, f) in p.iter_mut().zip(c.chunks_exact(4)) {
                *v = f32::from_le_bytes([f[0], f[1], f[2], f[3]]);
            }
        }
        Ok(b)
    }
}

/// One tick's inputs as recorded.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct InputRecord {
    /// The tick's index in the flight.
    pub tick: u64,
    /// Tick time, us on the runtime clock.
    pub t_us: i64,
    /// The goal, ENU m.
    pub goal_m: [f32; 3],
    /// The autopilot's state the tick read.
    pub state: AutopilotState,
    /// The point batches taken this tick, in order, before posing.
    pub batches: Vec<BatchRecord>,
}

/// The record of a tick's inputs.
pub fn input_record(
    tick: u64,
    t_us: i64,
    goal_m: [f32; 3],
    batches: &[LidarBatch],
    state: &AutopilotState,
) -> InputRecord {
    let b64 = base64::engine::general_purpose::STANDARD;
    let batches = batches
        .iter()
        .map(|b| {
            let bytes: Vec<u8> =
                b.points[..b.len].iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
            BatchRecord {
                time_us: b.time_us,
                device_ns: b.device_ns,
                udp_cnt: b.udp_cnt,
                points: b64.encode(bytes),
            }
        })
        .collect();
    InputRecord { tick, t_us, goal_m, state: *state, batches }
}

/// A tick's inputs and what it made of them.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// The inputs.
    pub input: InputRecord,
    /// The outputs.
    pub tick: TickRecord,
}

/// One tick as recorded.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TickRecord {
    /// The tick's index in the flight.
    pub tick: u64,
    /// Tick time, us on the runtime clock.
    pub t_us: i64,
    /// State used: position (ENU, m), velocity (m/s), attitude (w, x, y, z), its age (us).
    pub position_m: [f32; 3],
    /// Velocity, m/s.
    pub velocity_m_s: [f32; 3],
    /// Attitude, body FLU to ENU.
    pub attitude_wxyz: [f32; 4],
    /// State age, us.
    pub state_age_us: i64,
    /// The goal, m.
    pub goal_m: [f32; 3],
    /// Point batches this tick, and points in them.
    pub batches: u32,
    /// Points in them.
    pub points: u32,
    /// Points that landed in the grid.
    pub points_kept: u32,
    /// The core's status flags (`p2m_core::pipeline::FLAG_*`).
    pub flags: u32,
    /// The core's command, m/s^2 ENU.
    pub core_command: [f32; 3],
    /// The command sent, m/s^2 ENU.
    pub command: [f32; 3],
    /// The heading sent, NED, rad.
    pub yaw_ned: f32,
    /// Why it is the brake, if it is.
    pub reason: Option<String>,
    /// The policy's 9 state values.
    pub state_input: [f32; 9],
    /// Distance map, `[azimuth 36][elevation 6]` flattened azimuth-major.
    pub distance_map: Vec<f32>,
    /// Mean point flow, `[channel 3][azimuth 36][elevation 6]` flattened: elevation,
    /// azimuth, and the change of range / `FLOW_SCALE_RANGE_M` (the range-flow layout's
    /// fourth input; zero from a 2-D flow estimator).
    pub flow: Vec<f32>,
}

const INPUT_SCHEMA: &str = r#"{"type":"object","title":"p2m input","properties":{
"tick":{"type":"integer"},"t_us":{"type":"integer"},"goal_m":{"type":"array"},
"state":{"type":"object"},"batches":{"type":"array","items":{"type":"object","properties":{
"time_us":{"type":"integer"},"device_ns":{"type":"integer"},"udp_cnt":{"type":"integer"},
"points":{"type":"string","contentEncoding":"base64"}}}}}}"#;

const TICK_SCHEMA: &str = r#"{"type":"object","title":"p2m tick","properties":{
"tick":{"type":"integer"},"t_us":{"type":"integer"},"position_m":{"type":"array"},"velocity_m_s":{"type":"array"},
"attitude_wxyz":{"type":"array"},"state_age_us":{"type":"integer"},"goal_m":{"type":"array"},
"batches":{"type":"integer"},"points":{"type":"integer"},"points_kept":{"type":"integer"},
"flags":{"type":"integer"},"core_command":{"type":"array"},"command":{"type":"array"},
"yaw_ned":{"type":"number"},
"reason":{"type":["string","null"]},"state_input":{"type":"array"},
"distance_map":{"type":"array"},"flow":{"type":"array"}}}"#;

const RAW_IMAGE_SCHEMA: &str = r#"{"type":"object","title":"foxglove.RawImage","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},
"frame_id":{"type":"string"},"width":{"type":"integer"},"height":{"type":"integer"},
"encoding":{"type":"string"},"step":{"type":"integer"},
"data":{"type":"string","contentEncoding":"base64"}}}"#;

/// The distance map as a foxglove.RawImage JSON message: rows are elevation (top = highest),
/// columns azimuth 0..360 deg counter-clockwise from the world's x axis; 255 = touching.
pub fn distance_image_json(t_us: i64, map: &[f32]) -> String {
    let mut px = vec![0u8; MAP_W * MAP_H];
    for w in 0..MAP_W {
        for h in 0..MAP_H {
            let v = map.get(w * MAP_H + h).copied().unwrap_or(0.0);
            px[(MAP_H - 1 - h) * MAP_W + w] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    let t = t_us.max(0) as u64;
    format!(
        r#"{{"timestamp":{{"sec":{},"nsec":{}}},"frame_id":"p2m_world_heading","width":{MAP_W},"height":{MAP_H},"encoding":"mono8","step":{MAP_W},"data":"{}"}}"#,
        t / 1_000_000,
        (t % 1_000_000) * 1000,
        base64::engine::general_purpose::STANDARD.encode(&px)
    )
}

/// A recording in progress.
pub struct Recorder {
    tx: Option<SyncSender<Record>>,
    thread: Option<JoinHandle<Result<u64, String>>>,
    /// Records dropped because the writer fell behind.
    pub dropped: Arc<AtomicU64>,
}

/// Records queued at most (2 s of ticks).
pub const QUEUE: usize = 100;

impl Recorder {
    /// Creates `path` and starts the writer thread.
    ///
    /// # Errors
    /// The file or the MCAP header.
    pub fn create(path: &Path) -> Result<Self, String> {
        let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        // The crate repeats channels and schemas in the summary in hash order: leave them
        // out (readers find them in the data section), so a replay's file is the same
        // bytes every run.
        let mut w = mcap::WriteOptions::new()
            .repeat_channels(false)
            .repeat_schemas(false)
            .create(BufWriter::new(file))
            .map_err(|e| format!("{}: {e}", path.display()))?;
        let none = BTreeMap::new();
        let err = |e: mcap::McapError| format!("{}: {e}", path.display());
        let input_schema =
            w.add_schema("p2m.Input", "jsonschema", INPUT_SCHEMA.as_bytes()).map_err(err)?;
        let input = w.add_channel(input_schema, "/p2m/input", "json", &none).map_err(err)?;
        let tick_schema =
            w.add_schema("p2m.Tick", "jsonschema", TICK_SCHEMA.as_bytes()).map_err(err)?;
        let tick = w.add_channel(tick_schema, "/p2m/tick", "json", &none).map_err(err)?;
        let img_schema = w
            .add_schema("foxglove.RawImage", "jsonschema", RAW_IMAGE_SCHEMA.as_bytes())
            .map_err(err)?;
        let img = w.add_channel(img_schema, "/p2m/distance_map", "json", &none).map_err(err)?;
        let (tx, rx) = sync_channel::<Record>(QUEUE);
        let name = path.display().to_string();
        let thread = std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || {
                let err = |e: mcap::McapError| format!("{name}: {e}");
                let mut n = 0u64;
                for Record { input: i, tick: r } in rx {
                    let t = r.t_us.max(0) as u64 * 1000;
                    let h = mcap::records::MessageHeader {
                        channel_id: input,
                        sequence: n as u32,
                        log_time: t,
                        publish_time: t,
                    };
                    let json = serde_json::to_vec(&i).map_err(|e| e.to_string())?;
                    w.write_to_known_channel(&h, &json).map_err(err)?;
                    let json = serde_json::to_vec(&r).map_err(|e| e.to_string())?;
                    let h = mcap::records::MessageHeader { channel_id: tick, ..h };
                    w.write_to_known_channel(&h, &json).map_err(err)?;
                    let image = distance_image_json(r.t_us, &r.distance_map);
                    let h = mcap::records::MessageHeader { channel_id: img, ..h };
                    w.write_to_known_channel(&h, image.as_bytes()).map_err(err)?;
                    n += 1;
                }
                w.finish().map_err(err)?;
                Ok(n)
            })
            .map_err(|e| format!("mcap writer: {e}"))?;
        Ok(Recorder { tx: Some(tx), thread: Some(thread), dropped: Arc::default() })
    }

    /// Queues a record (dropped and counted if the writer is behind).
    pub fn record(&self, r: Record) {
        if let Some(tx) = &self.tx {
            if let Err(TrySendError::Full(_)) = tx.try_send(r) {
                let n = self.dropped.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    tracing::warn!(target: "p2m::record", "recording behind, tick dropped (x{n})");
                }
            }
        }
    }

    /// Queues a record, waiting for room (replays, which are not real time).
    pub fn record_blocking(&self, r: Record) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(r);
        }
    }

    /// Closes the file; returns the ticks written.
    ///
    /// # Errors
    /// A write error.
    pub fn finish(mut self) -> Result<u64, String> {
        self.tx.take();
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| "mcap writer panicked".to_string())?,
            None => Ok(0),
        }
    }
}

/// The record of what a tick made of its inputs, from the pipeline's stage outputs.
#[allow(clippy::too_many_arguments)]
pub fn tick_record<E: p2m_core::flow::FlowEstimator>(
    tick: u64,
    t_us: i64,
    p: &p2m_core::pipeline::Pipeline<E>,
    state: &p2m_core::pipeline::VehicleState,
    state_age_us: i64,
    goal_m: [f32; 3],
    batches: &[p2m_core::frame::PointBatch<'_>],
    t: &Tick,
) -> TickRecord {
    let lidar = p.lidar();
    let mut map = Vec::with_capacity(MAP_W * MAP_H);
    let mut flow = Vec::with_capacity(3 * MAP_W * MAP_H);
    for w in 0..MAP_W {
        map.extend_from_slice(&lidar[0][w]);
    }
    for c in 1..4 {
        for w in 0..MAP_W {
            flow.extend_from_slice(&lidar[c][w]);
        }
    }
    let q = state.attitude;
    TickRecord {
        tick,
        t_us,
        position_m: state.position_m,
        velocity_m_s: state.velocity_m_s,
        attitude_wxyz: [q.w, q.x, q.y, q.z],
        state_age_us,
        goal_m,
        batches: batches.len() as u32,
        points: batches.iter().map(|b| b.points.len() as u32).sum(),
        points_kept: t.core.status.geometry.points_kept,
        flags: t.core.status.flags(),
        core_command: t.core.accel_m_s2,
        command: t.accel_m_s2,
        yaw_ned: t.yaw_ned,
        reason: t.reason.map(|r| r.name().to_string()),
        state_input: *p.state_input(),
        distance_map: map,
        flow,
    }
}

/// What a recorded tick sent (read back from its [`TickRecord`]).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
pub struct Sent {
    /// The tick's index.
    pub tick: u64,
    /// The acceleration sent, m/s^2 ENU.
    pub command: [f32; 3],
    /// The heading sent, NED, rad.
    pub yaw_ned: f32,
}

/// A recording read back: each tick's inputs and, where present, what the flight sent, in
/// tick order.
#[derive(Debug, Default)]
pub struct Recording {
    /// Inputs, by tick.
    pub inputs: Vec<InputRecord>,
    /// What was sent, by tick.
    pub ticks: Vec<Sent>,
}

/// Reads an MCAP recording of `p2m fly` or `p2m replay`.
///
/// # Errors
/// Not MCAP, a message that does not parse, or no `/p2m/input` (a recording made before
/// inputs were recorded).
pub fn read(bytes: &[u8], name: &str) -> Result<Recording, String> {
    let mut r = Recording::default();
    for m in mcap::MessageStream::new(bytes).map_err(|e| format!("{name}: {e}"))? {
        let m = m.map_err(|e| format!("{name}: {e}"))?;
        let bad = |e: serde_json::Error| {
            format!("{name}: {} message {}: {e}", m.channel.topic, m.sequence)
        };
        match m.channel.topic.as_str() {
            "/p2m/input" => r.inputs.push(serde_json::from_slice(&m.data).map_err(bad)?),
            "/p2m/tick" => r.ticks.push(serde_json::from_slice(&m.data).map_err(bad)?),
            _ => {}
        }
    }
    if r.inputs.is_empty() {
        return Err(format!("{name}: no /p2m/input messages: not a recording of a tick's inputs"));
    }
    r.inputs.sort_by_key(|i| i.tick);
    r.ticks.sort_by_key(|t| t.tick);
    Ok(r)
}
