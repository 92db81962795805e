//! The PX4 link's input: arbitrary bytes on the serial port through the `mavlink` crate's
//! reader (MAVLink 1 and 2, any message of the common dialect) into the link's state.
//! Nothing may panic, and the state never holds a non-finite position, velocity or attitude.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mavlink::dialects::common::MavMessage;
use p2m_proto::px4::{Px4Config, Px4State, StateSource};

fuzz_target!(|data: &[u8]| {
    let mut cfg = Px4Config::default();
    if data.first().is_some_and(|b| b & 1 == 1) {
        cfg.state = StateSource::Odometry;
    }
    let mut r = mavlink::MavlinkReader::new(data);
    let mut s = Px4State::default();
    for k in 0..64i64 {
        match r.read_any_message::<MavMessage>() {
            Ok((h, m)) => {
                s.handle(&cfg, &h, &m, k * 1000);
            }
            Err(mavlink::error::MessageReadError::Io(_)) => break,
            Err(_) => {}
        }
    }
    if let Some((_, p, v)) = s.position {
        assert!(p.iter().chain(&v).all(|x| x.is_finite()));
    }
    if let Some((_, q)) = s.attitude {
        assert!(q.iter().all(|x| x.is_finite()));
    }
});
