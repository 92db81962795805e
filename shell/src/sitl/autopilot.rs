//! An emulated PX4 on a MAVLink connection (a pty pair in the tests): it streams
//! HEARTBEAT, LOCAL_POSITION_NED and ATTITUDE_QUATERNION, acknowledges commands (mode
//! switches, arming, message intervals), and records every setpoint and text it receives.
//! In OFFBOARD it flies the newest acceleration setpoint while one arrived within
//! [`OFFBOARD_LOSS_S`] (PX4's COM_OF_LOSS_T); otherwise it holds (brakes to a hover, as
//! PX4's position mode does).

use std::sync::{Arc, Mutex};

use mavlink::dialects::common::{self as c, MavMessage};
use mavlink::{MavConnection, MavHeader};
use serde::Serialize;

use p2m_proto::px4::{self, enu_from_ned, ned_from_enu, quat_ned_frd_from_enu_flu};

/// Offboard loss timeout, s.
pub const OFFBOARD_LOSS_S: f64 = 0.5;

/// A setpoint as received.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Received {
    /// Simulation time of arrival, s.
    pub t_s: f64,
    /// Acceleration, ENU, m/s^2.
    pub accel_enu: [f32; 3],
    /// The velocity last reported to the runtime, ENU, m/s.
    pub reported_velocity: [f32; 3],
    /// The autopilot was in OFFBOARD.
    pub offboard: bool,
    /// The message was well-formed for PX4 (LOCAL_NED, mask 0x083F, target 1/1, finite).
    pub valid: bool,
}

/// What the emulated autopilot saw and did.
#[derive(Debug, Default, Serialize)]
pub struct AutopilotLog {
    /// Every setpoint.
    pub setpoints: Vec<Received>,
    /// STATUSTEXTs (time, text).
    pub texts: Vec<(f64, String)>,
    /// Heartbeats from the onboard computer.
    pub onboard_heartbeats: u64,
    /// OBSTACLE_DISTANCE messages.
    pub obstacle_messages: u64,
    /// Commands (id, accepted).
    pub commands: Vec<(String, bool)>,
}

/// The shared state of the emulated autopilot.
#[derive(Debug)]
pub struct Shared {
    /// PX4 main mode.
    pub main_mode: u8,
    /// Armed.
    pub armed: bool,
    /// Simulation time, s (set by the loop).
    pub t_s: f64,
    /// The last reported velocity, ENU.
    pub reported_velocity: [f32; 3],
    /// The newest valid setpoint and its arrival time.
    pub setpoint: Option<(f64, [f32; 3])>,
    /// The record.
    pub log: AutopilotLog,
    /// A command changed the mode: send a heartbeat now.
    pub beat_now: bool,
}

/// The emulated autopilot.
pub struct Autopilot {
    conn: Arc<mavlink::Connection<MavMessage>>,
    /// Its state.
    pub shared: Arc<Mutex<Shared>>,
    me: MavHeader,
}

/// The emulated PX4's hold when it does not fly setpoints (position mode, or offboard
/// lost): decelerate, -2 v per axis, at most 5 m/s^2.
pub fn hold(velocity_enu: [f64; 3]) -> [f64; 3] {
    velocity_enu.map(|v| (-2.0 * v).clamp(-5.0, 5.0))
}

fn valid_setpoint(m: &c::SET_POSITION_TARGET_LOCAL_NED_DATA) -> bool {
    m.coordinate_frame == c::MavFrame::MAV_FRAME_LOCAL_NED
        && m.type_mask == px4::accel_yaw_mask()
        && m.target_system == 1
        && m.target_component == 1
        && [m.afx, m.afy, m.afz, m.yaw].iter().all(|x| x.is_finite())
}

impl Autopilot {
    /// Opens `address` (`serial:PATH:BAUD`, ...) and starts the reader thread; the vehicle
    /// starts armed, in POSCTL.
    ///
    /// # Errors
    /// The connection.
    pub fn start(address: &str) -> Result<Self, String> {
        let conn = Arc::new(px4::connect(address)?);
        let shared = Arc::new(Mutex::new(Shared {
            main_mode: px4::PX4_MAIN_POSCTL,
            armed: true,
            t_s: 0.0,
            reported_velocity: [0.0; 3],
            setpoint: None,
            log: AutopilotLog::default(),
            beat_now: false,
        }));
        let me = MavHeader { system_id: 1, component_id: 1, sequence: 0 };
        let (c2, s2) = (conn.clone(), shared.clone());
        std::thread::Builder::new()
            .name("sitl-px4".into())
            .spawn(move || reader(&c2, &s2, me))
            .map_err(|e| e.to_string())?;
        Ok(Autopilot { conn, shared, me })
    }

    /// The command to fly now: the setpoint in OFFBOARD while fresh, else a hover hold.
    pub fn command(&self, velocity_enu: [f64; 3]) -> [f64; 3] {
        let hold = hold(velocity_enu);
        let Ok(s) = self.shared.lock() else { return hold };
        match s.setpoint {
            Some((t, a))
                if s.main_mode == px4::PX4_MAIN_OFFBOARD && s.t_s - t <= OFFBOARD_LOSS_S =>
            {
                a.map(f64::from)
            }
            _ => hold,
        }
    }

    /// Streams the state: position, velocity (ENU) and attitude (FLU to ENU) at time `t_s`.
    pub fn send_state(&self, t_s: f64, p: [f64; 3], v: [f64; 3], q: [f64; 4]) {
        let ms = (t_s * 1e3) as u32;
        let pn = ned_from_enu(p.map(|x| x as f32));
        let vn = ned_from_enu(v.map(|x| x as f32));
        let qn = quat_ned_frd_from_enu_flu(q.map(|x| x as f32));
        if let Ok(mut s) = self.shared.lock() {
            s.reported_velocity = v.map(|x| x as f32);
        }
        let _ = self.conn.send(
            &self.me,
            &MavMessage::LOCAL_POSITION_NED(c::LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                x: pn[0],
                y: pn[1],
                z: pn[2],
                vx: vn[0],
                vy: vn[1],
                vz: vn[2],
            }),
        );
        let _ = self.conn.send(
            &self.me,
            &MavMessage::ATTITUDE_QUATERNION(c::ATTITUDE_QUATERNION_DATA {
                time_boot_ms: ms,
                q1: qn[0],
                q2: qn[1],
                q3: qn[2],
                q4: qn[3],
                ..c::ATTITUDE_QUATERNION_DATA::DEFAULT
            }),
        );
    }

    /// The simulation time, for stamping what arrives.
    pub fn set_time(&self, t_s: f64) {
        if let Ok(mut s) = self.shared.lock() {
            s.t_s = t_s;
        }
    }

    /// The 1 Hz heartbeat with the mode and armed state.
    pub fn send_heartbeat(&self) {
        let (main, armed) =
            self.shared.lock().map(|s| (s.main_mode, s.armed)).unwrap_or((0, false));
        let mut base = c::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if armed {
            base |= c::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let _ = self.conn.send(
            &self.me,
            &MavMessage::HEARTBEAT(c::HEARTBEAT_DATA {
                custom_mode: u32::from(main) << 16,
                mavtype: c::MavType::MAV_TYPE_QUADROTOR,
                autopilot: c::MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: base,
                system_status: c::MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }),
        );
    }

    /// Switches the mode as a pilot (or a PX4 failsafe) would (the caller sends a heartbeat
    /// at once, so the runtime hears of it within a tick rather than PX4's up to 1 s).
    pub fn set_mode(&self, main: u8) {
        if let Ok(mut s) = self.shared.lock() {
            s.main_mode = main;
        }
    }
}

fn reader(conn: &mavlink::Connection<MavMessage>, shared: &Mutex<Shared>, me: MavHeader) {
    loop {
        let (h, m) = match conn.recv() {
            Ok(x) => x,
            Err(mavlink::error::MessageReadError::Io(e))
                if e.kind() == std::io::ErrorKind::UnexpectedEof =>
            {
                return
            }
            Err(_) => continue,
        };
        if h.system_id != 1 || h.component_id == 1 {
            continue;
        }
        let Ok(mut s) = shared.lock() else { return };
        let t = s.t_s;
        match m {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                let valid = valid_setpoint(&sp);
                let a = enu_from_ned([sp.afx, sp.afy, sp.afz]);
                let offboard = s.main_mode == px4::PX4_MAIN_OFFBOARD;
                let rv = s.reported_velocity;
                s.log.setpoints.push(Received {
                    t_s: t,
                    accel_enu: a,
                    reported_velocity: rv,
                    offboard,
                    valid,
                });
                if valid {
                    s.setpoint = Some((t, a));
                }
            }
            MavMessage::HEARTBEAT(hb) if hb.mavtype == c::MavType::MAV_TYPE_ONBOARD_CONTROLLER => {
                s.log.onboard_heartbeats += 1;
            }
            MavMessage::STATUSTEXT(st) => {
                let text = st.text.to_str().unwrap_or("").to_string();
                s.log.texts.push((t, text));
            }
            MavMessage::OBSTACLE_DISTANCE(_) => s.log.obstacle_messages += 1,
            MavMessage::COMMAND_LONG(cl) => {
                let ok = match cl.command {
                    c::MavCmd::MAV_CMD_DO_SET_MODE => {
                        let has_signal =
                            s.setpoint.is_some_and(|(ts, _)| t - ts <= OFFBOARD_LOSS_S);
                        let ok = cl.param1 == 1.0
                            && (cl.param2 as u8 != px4::PX4_MAIN_OFFBOARD || has_signal);
                        if ok {
                            s.main_mode = cl.param2 as u8;
                            s.beat_now = true;
                        }
                        ok
                    }
                    c::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                        s.armed = cl.param1 == 1.0;
                        true
                    }
                    c::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => true,
                    _ => false,
                };
                s.log.commands.push((format!("{:?}", cl.command), ok));
                drop(s);
                let result = if ok {
                    c::MavResult::MAV_RESULT_ACCEPTED
                } else {
                    c::MavResult::MAV_RESULT_TEMPORARILY_REJECTED
                };
                let _ = conn.send(
                    &me,
                    &MavMessage::COMMAND_ACK(c::COMMAND_ACK_DATA {
                        command: cl.command,
                        result,
                        target_system: h.system_id as u8,
                        target_component: h.component_id,
                        ..c::COMMAND_ACK_DATA::DEFAULT
                    }),
                );
            }
            _ => {}
        }
    }
}
