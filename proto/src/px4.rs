//! The PX4 link over MAVLink (the `mavlink` crate, common dialect): state in, acceleration
//! setpoints, heartbeats, obstacle distances and failsafe texts out.
//!
//! p2m works in a local ENU world frame (x east, y north, z up) with FLU body axes; PX4 in
//! NED with FRD body axes. Every conversion between the two is in this module
//! ([`ned_from_enu`], [`enu_from_ned`], [`quat_enu_flu_from_ned_frd`], [`yaw_ned_from_enu`]),
//! tested against the cases of ../shared/spec/px4-offboard.md section 2.5.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use mavlink::dialects::common::{self as c, MavMessage};
use mavlink::{Connectable, MavConnection, MavHeader};
use serde::Deserialize;

use crate::clock::ClockMap;

/// PX4's main mode for OFFBOARD (`custom_mode >> 16 & 0xff`).
pub const PX4_MAIN_OFFBOARD: u8 = 6;
/// PX4's main mode for POSCTL.
pub const PX4_MAIN_POSCTL: u8 = 3;

/// A world vector (position, velocity, acceleration) from ENU to NED; its own inverse.
pub fn ned_from_enu(v: [f32; 3]) -> [f32; 3] {
    [v[1], v[0], -v[2]]
}

/// A world vector from NED to ENU.
pub fn enu_from_ned(v: [f32; 3]) -> [f32; 3] {
    ned_from_enu(v)
}

fn qmul(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// PX4's attitude (w, x, y, z; body FRD to NED) as p2m's (body FLU to ENU):
/// `q_NED<-ENU * q * q_FRD<-FLU`, both fixed rotations being their own inverses.
pub fn quat_enu_flu_from_ned_frd(q: [f32; 4]) -> [f32; 4] {
    let h = core::f32::consts::FRAC_1_SQRT_2;
    qmul(qmul([0.0, h, h, 0.0], q), [0.0, 1.0, 0.0, 0.0])
}

/// p2m's attitude as PX4's (the same fixed rotations).
pub fn quat_ned_frd_from_enu_flu(q: [f32; 4]) -> [f32; 4] {
    quat_enu_flu_from_ned_frd(q)
}

/// A heading from ENU (counter-clockwise from east) to NED (clockwise from north), rad,
/// wrapped to (-pi, pi].
pub fn yaw_ned_from_enu(yaw_enu: f32) -> f32 {
    use core::f32::consts::{FRAC_PI_2, PI, TAU};
    let mut y = FRAC_PI_2 - yaw_enu;
    while y > PI {
        y -= TAU;
    }
    while y <= -PI {
        y += TAU;
    }
    y
}

/// The yaw (heading) of an NED attitude quaternion, rad.
pub fn yaw_of_ned_quat(q: [f32; 4]) -> f32 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// The `[px4]` section of the flight configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Px4Config {
    /// `serial:/dev/ttyTHS1:921600`, or any `mavlink` address (`udpin:0.0.0.0:14540`).
    pub connection: String,
    /// Our system id: the autopilot's (PX4 ignores onboard heartbeats from another).
    pub system_id: u8,
    /// Our component id (191, onboard computer; never 1).
    pub component_id: u8,
    /// The autopilot's system id.
    pub target_system: u8,
    /// The autopilot's component id.
    pub target_component: u8,
    /// Where the state comes from: `"local-position"` (LOCAL_POSITION_NED with
    /// ATTITUDE_QUATERNION) or `"odometry"` (ODOMETRY from an external estimator).
    pub state: StateSource,
    /// Rate requested for the state messages, Hz (0: leave PX4's rates alone).
    pub state_hz: f32,
    /// Send the distance map as OBSTACLE_DISTANCE (PX4's collision prevention).
    pub obstacle_distance: bool,
}

/// Which messages carry the vehicle state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StateSource {
    /// LOCAL_POSITION_NED and ATTITUDE_QUATERNION.
    LocalPosition,
    /// ODOMETRY (frame LOCAL_NED, velocity in LOCAL_NED).
    Odometry,
}

impl Default for Px4Config {
    fn default() -> Self {
        Px4Config {
            connection: "serial:/dev/ttyTHS1:921600".into(),
            system_id: 1,
            component_id: 191,
            target_system: 1,
            target_component: 1,
            state: StateSource::LocalPosition,
            state_hz: 50.0,
            obstacle_distance: true,
        }
    }
}

/// Opens a MAVLink connection; serial ports get a 100 ms read timeout (the crate's 1 ms
/// default spins a core).
///
/// # Errors
/// The I/O error, with the address.
pub fn connect(address: &str) -> Result<mavlink::Connection<MavMessage>, String> {
    let mut conn = if let Some(rest) = address.strip_prefix("serial:") {
        let (path, baud) = rest
            .rsplit_once(':')
            .and_then(|(p, b)| b.parse::<u32>().ok().map(|b| (p, b)))
            .ok_or_else(|| format!("'{address}': expected serial:PATH:BAUD"))?;
        mavlink::SerialConfig::new(path.to_string(), baud)
            .timeout(Duration::from_millis(100))
            .connect::<MavMessage>()
    } else {
        mavlink::connect::<MavMessage>(address)
    }
    .map_err(|e| format!("{address}: {e}"))?;
    // PX4 may start a link in MAVLink 1 and upgrade when it sees our first v2 frame.
    conn.set_allow_recv_any_version(true);
    Ok(conn)
}

/// Everything known about the autopilot, updated by [`Px4State::handle`].
#[derive(Debug, Clone, Default)]
pub struct Px4State {
    /// Last autopilot heartbeat, runtime clock, us.
    pub heartbeat_us: Option<i64>,
    /// PX4 main mode from the last heartbeat.
    pub main_mode: u8,
    /// Armed, from the last heartbeat.
    pub armed: bool,
    /// Position (m) and velocity (m/s), ENU, and their time on the runtime clock.
    pub position: Option<(i64, [f32; 3], [f32; 3])>,
    /// Body FLU to ENU attitude and its time.
    pub attitude: Option<(i64, [f32; 4])>,
    /// PX4's heading, NED, rad (for the fixed-yaw setpoint).
    pub yaw_ned: Option<f32>,
    /// PX4 boot time to runtime clock.
    pub clock: ClockMap,
    /// Messages from the autopilot used.
    pub used: u64,
    /// Messages ignored: other systems or components, or unusable content.
    pub ignored: u64,
    /// The last command acknowledgement.
    pub last_ack: Option<(c::MavCmd, c::MavResult)>,
    /// SET_MESSAGE_INTERVAL requests the autopilot accepted.
    pub intervals_accepted: u32,
    /// STATUSTEXTs received.
    pub texts: u64,
}

/// What a handled message changed that the runtime reports.
#[derive(Debug, Clone, PartialEq)]
pub enum Px4Event {
    /// The main mode or the armed state changed.
    Mode {
        /// New main mode.
        main_mode: u8,
        /// Armed.
        armed: bool,
    },
    /// A command was acknowledged.
    Ack(c::MavCmd, c::MavResult),
    /// The autopilot said something.
    Text(String),
}

fn finite<const N: usize>(v: &[f32; N]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl Px4State {
    /// Folds one received message in; `local_us` is its receive time on the runtime clock.
    /// Messages not from the autopilot (`target` system and component), non-finite
    /// values and odometry in frames p2m does not use are ignored and counted.
    pub fn handle(
        &mut self,
        cfg: &Px4Config,
        header: &MavHeader,
        msg: &MavMessage,
        local_us: i64,
    ) -> Option<Px4Event> {
        if header.system_id != u32::from(cfg.target_system)
            || header.component_id != cfg.target_component
        {
            self.ignored += 1;
            return None;
        }
        let boot = |ms: u32, clock: &mut ClockMap| {
            let remote = i64::from(ms) * 1000;
            clock.observe(remote, local_us);
            clock.to_local(remote).unwrap_or(local_us)
        };
        let ev = match msg {
            MavMessage::HEARTBEAT(h) => {
                if h.autopilot == c::MavAutopilot::MAV_AUTOPILOT_INVALID {
                    self.ignored += 1;
                    return None;
                }
                let main = ((h.custom_mode >> 16) & 0xff) as u8;
                let armed = h.base_mode.contains(c::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                let changed =
                    self.heartbeat_us.is_none() || main != self.main_mode || armed != self.armed;
                self.heartbeat_us = Some(local_us);
                self.main_mode = main;
                self.armed = armed;
                changed.then_some(Px4Event::Mode { main_mode: main, armed })
            }
            MavMessage::LOCAL_POSITION_NED(p) if cfg.state == StateSource::LocalPosition => {
                let (pos, vel) = ([p.x, p.y, p.z], [p.vx, p.vy, p.vz]);
                if !(finite(&pos) && finite(&vel)) {
                    self.ignored += 1;
                    return None;
                }
                let t = boot(p.time_boot_ms, &mut self.clock);
                self.position = Some((t, enu_from_ned(pos), enu_from_ned(vel)));
                None
            }
            MavMessage::ATTITUDE_QUATERNION(a) if cfg.state == StateSource::LocalPosition => {
                let q = [a.q1, a.q2, a.q3, a.q4];
                if !finite(&q) {
                    self.ignored += 1;
                    return None;
                }
                let t = boot(a.time_boot_ms, &mut self.clock);
                self.attitude = Some((t, quat_enu_flu_from_ned_frd(q)));
                self.yaw_ned = Some(yaw_of_ned_quat(q));
                None
            }
            MavMessage::ODOMETRY(o) if cfg.state == StateSource::Odometry => {
                let (pos, vel) = ([o.x, o.y, o.z], [o.vx, o.vy, o.vz]);
                let frames_ok = o.frame_id == c::MavFrame::MAV_FRAME_LOCAL_NED
                    && o.child_frame_id == c::MavFrame::MAV_FRAME_LOCAL_NED;
                if !(frames_ok && finite(&pos) && finite(&vel) && finite(&o.q)) {
                    self.ignored += 1;
                    return None;
                }
                // ODOMETRY's time is us since boot (or since the epoch: the clock map
                // absorbs either).
                let remote = (o.time_usec / 1000) as i64 * 1000;
                self.clock.observe(remote, local_us);
                let t = self.clock.to_local(remote).unwrap_or(local_us);
                self.position = Some((t, enu_from_ned(pos), enu_from_ned(vel)));
                self.attitude = Some((t, quat_enu_flu_from_ned_frd(o.q)));
                self.yaw_ned = Some(yaw_of_ned_quat(o.q));
                None
            }
            MavMessage::COMMAND_ACK(a) => {
                self.last_ack = Some((a.command, a.result));
                if a.command == c::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
                    && a.result == c::MavResult::MAV_RESULT_ACCEPTED
                {
                    self.intervals_accepted += 1;
                }
                Some(Px4Event::Ack(a.command, a.result))
            }
            MavMessage::STATUSTEXT(s) => {
                self.texts += 1;
                Some(Px4Event::Text(s.text.to_str().unwrap_or("(not UTF-8)").to_string()))
            }
            _ => {
                self.ignored += 1;
                return None;
            }
        };
        self.used += 1;
        ev
    }
}

/// The columns of the distance map as OBSTACLE_DISTANCE's 72 sectors, cm, in
/// MAV_FRAME_LOCAL_NED (clockwise from north): sector `i` is centred at `5 + 10 i` deg,
/// i.e. ENU azimuth `85 - 10 i` deg, map column `(8 - i) mod 36`; each sector's distance
/// is its column's nearest cell. `max_distance + 1` means nothing seen; the 36 unused
/// sectors are `u16::MAX` (unknown).
pub fn obstacle_distances(map: &p2m_core::image::DistanceMap) -> [u16; 72] {
    use p2m_core::dims::{D_MAX_M, MAP_W};
    let mut out = [u16::MAX; 72];
    for (i, o) in out.iter_mut().enumerate().take(MAP_W) {
        let col = (8 + MAP_W - i % MAP_W) % MAP_W;
        let v = map.0[col].iter().copied().fold(0.0f32, f32::max);
        let d_cm = (D_MAX_M * (1.0 - v.clamp(0.0, 1.0)) * 100.0).round();
        let max_cm = D_MAX_M * 100.0;
        *o = if d_cm >= max_cm {
            max_cm as u16 + 1
        } else {
            d_cm.max(OBSTACLE_MIN_CM as f32) as u16
        };
    }
    out
}

/// OBSTACLE_DISTANCE's `min_distance`, cm (the Mid-360's blind zone).
pub const OBSTACLE_MIN_CM: u16 = 10;

/// The link: messages to the autopilot go through a bounded queue to a writer thread, so
/// a stalled port (a serial write timing out) never holds up the loop; the reader thread
/// shares the connection (`send` and `recv` take `&self`).
pub struct Link {
    conn: Arc<mavlink::Connection<MavMessage>>,
    tx: std::sync::mpsc::SyncSender<MavMessage>,
    cfg: Px4Config,
    /// Messages dropped because the writer's queue was full.
    pub dropped: Arc<std::sync::atomic::AtomicU64>,
    /// Send errors in the writer.
    pub send_errors: Arc<std::sync::atomic::AtomicU64>,
}

/// Messages queued for the writer at most (a second of setpoints and the rest).
pub const TX_QUEUE: usize = 64;

/// Acceleration + absolute yaw: position, velocity and yaw rate ignored (0x083F).
pub fn accel_yaw_mask() -> c::PositionTargetTypemask {
    use c::PositionTargetTypemask as T;
    T::POSITION_TARGET_TYPEMASK_X_IGNORE
        | T::POSITION_TARGET_TYPEMASK_Y_IGNORE
        | T::POSITION_TARGET_TYPEMASK_Z_IGNORE
        | T::POSITION_TARGET_TYPEMASK_VX_IGNORE
        | T::POSITION_TARGET_TYPEMASK_VY_IGNORE
        | T::POSITION_TARGET_TYPEMASK_VZ_IGNORE
        | T::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
}

impl Link {
    /// Opens the connection.
    ///
    /// # Errors
    /// The address or the port.
    pub fn open(cfg: &Px4Config) -> Result<Self, String> {
        use std::sync::atomic::{AtomicU64, Ordering};
        let conn = Arc::new(connect(&cfg.connection)?);
        let me = MavHeader {
            system_id: u32::from(cfg.system_id),
            component_id: cfg.component_id,
            sequence: 0,
        };
        let (tx, rx) = std::sync::mpsc::sync_channel::<MavMessage>(TX_QUEUE);
        let send_errors = Arc::new(AtomicU64::new(0));
        let (c2, e2) = (conn.clone(), send_errors.clone());
        std::thread::Builder::new()
            .name("px4-writer".into())
            .spawn(move || {
                for m in rx {
                    if let Err(e) = c2.send(&me, &m) {
                        let n = e2.fetch_add(1, Ordering::Relaxed) + 1;
                        if n.is_power_of_two() {
                            tracing::warn!(target: "p2m::px4", "MAVLink send failed (x{n}): {e}");
                        }
                    }
                }
            })
            .map_err(|e| format!("px4 writer: {e}"))?;
        Ok(Link { conn, tx, cfg: cfg.clone(), dropped: Arc::default(), send_errors })
    }

    fn send(&self, m: &MavMessage) {
        if self.tx.try_send(m.clone()).is_err() {
            let n = self.dropped.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            if n.is_power_of_two() {
                tracing::warn!(target: "p2m::px4", "MAVLink output queue full, message dropped (x{n}): is the link down?");
            }
        }
    }

    /// An acceleration-only setpoint (ENU in, NED on the wire, gravity excluded) with a
    /// fixed NED yaw, in MAV_FRAME_LOCAL_NED.
    pub fn send_setpoint(&self, time_boot_ms: u32, accel_enu: [f32; 3], yaw_ned: f32) {
        self.send(&setpoint_message(&self.cfg, time_boot_ms, accel_enu, yaw_ned));
    }

    /// Our 1 Hz heartbeat as an onboard controller.
    pub fn send_heartbeat(&self) {
        self.send(&MavMessage::HEARTBEAT(c::HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: c::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: c::MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: c::MavModeFlag::empty(),
            system_status: c::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }));
    }

    /// A STATUSTEXT for the pilot (truncated to 50 bytes).
    pub fn send_text(&self, severity: c::MavSeverity, text: &str) {
        let mut t = text.to_string();
        while t.len() > 50 {
            t.pop();
        }
        self.send(&MavMessage::STATUSTEXT(c::STATUSTEXT_DATA {
            severity,
            text: t.as_str().into(),
            id: 0,
            chunk_seq: 0,
        }));
    }

    /// The distance map as OBSTACLE_DISTANCE.
    pub fn send_obstacles(&self, time_usec: u64, map: &p2m_core::image::DistanceMap) {
        self.send(&MavMessage::OBSTACLE_DISTANCE(c::OBSTACLE_DISTANCE_DATA {
            time_usec,
            distances: obstacle_distances(map),
            min_distance: OBSTACLE_MIN_CM,
            max_distance: (p2m_core::dims::D_MAX_M * 100.0) as u16,
            sensor_type: c::MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
            increment: 10,
            increment_f: 10.0,
            angle_offset: 5.0,
            frame: c::MavFrame::MAV_FRAME_LOCAL_NED,
        }));
    }

    /// A COMMAND_LONG to the autopilot.
    pub fn command(&self, command: c::MavCmd, p: [f32; 7]) {
        self.send(&MavMessage::COMMAND_LONG(c::COMMAND_LONG_DATA {
            target_system: self.cfg.target_system,
            target_component: self.cfg.target_component,
            command,
            confirmation: 0,
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
        }));
    }

    /// Asks for the state messages at `cfg.state_hz`.
    pub fn request_state_rates(&self) {
        if self.cfg.state_hz <= 0.0 {
            return;
        }
        let us = 1e6 / self.cfg.state_hz;
        let ids: &[u32] = match self.cfg.state {
            StateSource::LocalPosition => &[32, 31],
            StateSource::Odometry => &[331],
        };
        for &id in ids {
            self.command(
                c::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [id as f32, us, 0., 0., 0., 0., 0.],
            );
        }
    }

    /// Asks PX4 to switch to OFFBOARD (only with `--engage`).
    pub fn request_offboard(&self) {
        self.command(
            c::MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, f32::from(PX4_MAIN_OFFBOARD), 0., 0., 0., 0., 0.],
        );
    }

    /// Asks PX4 to arm (only with `--arm`).
    pub fn request_arm(&self) {
        self.command(c::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0., 0., 0., 0., 0., 0.]);
    }

    /// Starts the reader thread: every received message goes through [`Px4State::handle`];
    /// events are logged (and returned through `on_event`).
    pub fn start_reader(
        &self,
        state: Arc<Mutex<Px4State>>,
        epoch: std::time::Instant,
        on_event: impl Fn(&Px4Event) + Send + 'static,
    ) -> std::io::Result<std::thread::JoinHandle<()>> {
        let conn = self.conn.clone();
        let cfg = self.cfg.clone();
        std::thread::Builder::new().name("px4-reader".into()).spawn(move || {
            let mut errors = 0u64;
            loop {
                match conn.recv() {
                    Ok((h, m)) => {
                        let now = epoch.elapsed().as_micros() as i64;
                        let ev = match state.lock() {
                            Ok(mut s) => s.handle(&cfg, &h, &m, now),
                            Err(_) => return,
                        };
                        if let Some(ev) = ev {
                            on_event(&ev);
                        }
                    }
                    Err(mavlink::error::MessageReadError::Io(e))
                        if e.kind() == std::io::ErrorKind::UnexpectedEof =>
                    {
                        tracing::error!(target: "p2m::px4", "MAVLink link closed");
                        return;
                    }
                    Err(e) => {
                        errors += 1;
                        if errors.is_power_of_two() {
                            tracing::warn!(target: "p2m::px4", "MAVLink input rejected (x{errors}): {e}");
                        }
                        if let Ok(mut s) = state.lock() {
                            s.ignored += 1;
                        }
                    }
                }
            }
        })
    }
}

/// The setpoint message (separate for tests).
pub fn setpoint_message(
    cfg: &Px4Config,
    time_boot_ms: u32,
    accel_enu: [f32; 3],
    yaw_ned: f32,
) -> MavMessage {
    let a = ned_from_enu(accel_enu);
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(c::SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        target_system: cfg.target_system,
        target_component: cfg.target_component,
        coordinate_frame: c::MavFrame::MAV_FRAME_LOCAL_NED,
        type_mask: accel_yaw_mask(),
        x: 0.0,
        y: 0.0,
        z: 0.0,
        vx: 0.0,
        vy: 0.0,
        vz: 0.0,
        afx: a[0],
        afy: a[1],
        afz: a[2],
        yaw: yaw_ned,
        yaw_rate: 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yaw_enu_quat(deg: f32) -> [f32; 4] {
        let h = deg.to_radians() / 2.0;
        [h.cos(), 0.0, 0.0, h.sin()]
    }

    fn enu_yaw(q: [f32; 4]) -> f32 {
        yaw_of_ned_quat(q) // the same formula: rotation about the vertical axis
    }

    #[test]
    fn vectors_swap_and_negate() {
        assert_eq!(ned_from_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0]);
        assert_eq!(enu_from_ned(ned_from_enu([1.0, -2.0, 0.5])), [1.0, -2.0, 0.5]);
        // "Up at 1 m/s^2" is afz = -1.
        assert_eq!(ned_from_enu([0.0, 0.0, 1.0])[2], -1.0);
    }

    /// The spec's checked cases: ENU yaw 90 -> NED 0, 0 -> 90, 30 -> 60, -45 -> 135.
    #[test]
    fn headings_and_quaternions_convert() {
        for (enu, ned) in [(90.0f32, 0.0f32), (0.0, 90.0), (30.0, 60.0), (-45.0, 135.0)] {
            assert!((yaw_ned_from_enu(enu.to_radians()).to_degrees() - ned).abs() < 1e-4);
            let q = quat_ned_frd_from_enu_flu(yaw_enu_quat(enu));
            assert!((yaw_of_ned_quat(q).to_degrees() - ned).abs() < 1e-3, "{enu} -> {q:?}");
            let back = quat_enu_flu_from_ned_frd(q);
            assert!((enu_yaw(back).to_degrees() - enu).abs() < 1e-3);
        }
        assert!((yaw_ned_from_enu((-100.0f32).to_radians()).to_degrees() + 170.0).abs() < 1e-4);
        // Level FRD body in NED (identity): FLU body in ENU faces north, z up.
        let q = quat_enu_flu_from_ned_frd([1.0, 0.0, 0.0, 0.0]);
        let r = p2m_core::frame::Quat::from_wxyz(q).to_matrix().unwrap();
        let fwd = r * nalgebra::Vector3::new(1.0, 0.0, 0.0);
        let up = r * nalgebra::Vector3::new(0.0, 0.0, 1.0);
        assert!((fwd - nalgebra::Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-6, "{fwd}");
        assert!((up - nalgebra::Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-6, "{up}");
    }

    #[test]
    fn setpoint_is_acceleration_only_in_local_ned() {
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(m) =
            setpoint_message(&Px4Config::default(), 7, [0.5, -0.25, 1.0], 0.3)
        else {
            panic!("wrong message")
        };
        assert_eq!(m.type_mask.bits(), 0x083F);
        assert_eq!(m.coordinate_frame, c::MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!((m.afx, m.afy, m.afz, m.yaw), (-0.25, 0.5, -1.0, 0.3));
        assert_eq!((m.target_system, m.target_component), (1, 1));
    }

    #[test]
    fn obstacle_sectors_follow_the_map_columns() {
        let mut map = p2m_core::image::DistanceMap([[0.0; 6]; 36]);
        map.0[8][2] = 0.75; // 2.5 m at ENU azimuth 80..90 deg: north-north-east
        map.0[26][0] = 1.0; // touching, at ENU azimuth 260..270 deg: south
        let d = obstacle_distances(&map);
        assert_eq!(d[0], 250, "sector 0 (5 deg from north) is column 8");
        assert_eq!(d[18], OBSTACLE_MIN_CM, "sector 18 (185 deg) is column 26");
        assert_eq!(d[1], 1001, "nothing seen");
        assert!(d[36..].iter().all(|&x| x == u16::MAX));
    }

    #[test]
    fn state_comes_only_from_the_autopilot() {
        let cfg = Px4Config::default();
        let mut s = Px4State::default();
        let ap = MavHeader { system_id: 1, component_id: 1, sequence: 0 };
        let radio = MavHeader { system_id: 51, component_id: 68, sequence: 0 };
        let lp = MavMessage::LOCAL_POSITION_NED(c::LOCAL_POSITION_NED_DATA {
            time_boot_ms: 1000,
            x: 1.0,
            y: 2.0,
            z: -3.0,
            vx: 0.5,
            vy: 0.0,
            vz: 0.0,
        });
        assert!(s.handle(&cfg, &radio, &lp, 5_000).is_none());
        assert!(s.position.is_none());
        s.handle(&cfg, &ap, &lp, 5_000);
        let (t, p, v) = s.position.unwrap();
        assert_eq!((t, p, v), (5_000, [2.0, 1.0, 3.0], [0.0, 0.5, -0.0]));
        let bad = MavMessage::LOCAL_POSITION_NED(c::LOCAL_POSITION_NED_DATA {
            x: f32::NAN,
            ..c::LOCAL_POSITION_NED_DATA::DEFAULT
        });
        s.handle(&cfg, &ap, &bad, 6_000);
        assert_eq!(s.position.unwrap().0, 5_000, "a NaN position is ignored");
        let hb = MavMessage::HEARTBEAT(c::HEARTBEAT_DATA {
            custom_mode: u32::from(PX4_MAIN_OFFBOARD) << 16,
            mavtype: c::MavType::MAV_TYPE_QUADROTOR,
            autopilot: c::MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: c::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                | c::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: c::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        assert_eq!(
            s.handle(&cfg, &ap, &hb, 7_000),
            Some(Px4Event::Mode { main_mode: 6, armed: true })
        );
        assert_eq!(s.handle(&cfg, &ap, &hb, 8_000), None, "no change, no event");
        assert_eq!(s.ignored, 2);
    }

    #[test]
    fn only_accepted_interval_acks_count() {
        let cfg = Px4Config::default();
        let mut s = Px4State::default();
        let ap = MavHeader { system_id: 1, component_id: 1, sequence: 0 };
        let ack = |command, result| {
            MavMessage::COMMAND_ACK(c::COMMAND_ACK_DATA {
                command,
                result,
                ..c::COMMAND_ACK_DATA::DEFAULT
            })
        };
        let interval = c::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL;
        s.handle(&cfg, &ap, &ack(interval, c::MavResult::MAV_RESULT_DENIED), 1_000);
        s.handle(
            &cfg,
            &ap,
            &ack(c::MavCmd::MAV_CMD_DO_SET_MODE, c::MavResult::MAV_RESULT_ACCEPTED),
            2_000,
        );
        assert_eq!(s.intervals_accepted, 0, "a refusal or another command's ack is no answer");
        let ev = s.handle(&cfg, &ap, &ack(interval, c::MavResult::MAV_RESULT_ACCEPTED), 3_000);
        assert_eq!(ev, Some(Px4Event::Ack(interval, c::MavResult::MAV_RESULT_ACCEPTED)));
        assert_eq!(s.intervals_accepted, 1);
    }
}
