//! The PX4 link's input side on real autopilot traffic: the MAVLink 2 frames of
//! fixtures/captures/px4_fc_mavlink2_tcp_judep90.pcapng (a flight controller bridged to
//! TCP, see that folder's README) through the `mavlink` reader into `Px4State`.

use std::path::Path;

use mavlink::dialects::common::MavMessage;
use p2m_proto::px4::{Px4Config, Px4State};
use pcap_file::pcapng::{Block, PcapNgReader};

/// The TCP payloads of a DLT_NULL / IPv4 / TCP capture, in order.
fn tcp_payloads(path: &Path) -> Vec<Vec<u8>> {
    let mut r = PcapNgReader::new(std::fs::File::open(path).expect("capture")).expect("pcapng");
    let mut out = Vec::new();
    while let Some(b) = r.next_block() {
        if let Block::EnhancedPacket(p) = b.expect("block") {
            let d = &p.data[4..]; // DLT_NULL: 4-byte address family
            assert_eq!(d[0] >> 4, 4, "IPv4");
            let ihl = usize::from(d[0] & 15) * 4;
            assert_eq!(d[9], 6, "TCP");
            let tcp = &d[ihl..];
            let off = usize::from(tcp[12] >> 4) * 4;
            out.push(tcp[off..].to_vec());
        }
    }
    out
}

#[test]
fn real_px4_frames_decode_and_only_the_autopilot_is_used() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fixtures/captures/px4_fc_mavlink2_tcp_judep90.pcapng");
    let bytes = std::fs::read(&path).expect("capture");
    assert_eq!(bytes.len(), 1164, "the capture is the one its README describes");
    let stream: Vec<u8> = tcp_payloads(&path).concat();
    let mut reader = mavlink::MavlinkReader::new(&stream[..]);
    let cfg = Px4Config::default();
    let mut state = Px4State::default();
    let mut ids = Vec::new();
    loop {
        match reader.read_message::<MavMessage>(mavlink::MavlinkVersion::V2) {
            Ok((h, m)) => {
                ids.push((h.system_id, h.component_id, mavlink::Message::message_id(&m)));
                state.handle(&cfg, &h, &m, 1_000_000);
            }
            Err(mavlink::error::MessageReadError::Io(e))
                if e.kind() == std::io::ErrorKind::UnexpectedEof =>
            {
                break
            }
            Err(e) => panic!("a real frame failed to decode: {e}"),
        }
    }
    // 7 frames: ATTITUDE x3, ATTITUDE_QUATERNION, VFR_HUD (zero-truncated), HIGHRES_IMU
    // (zero-truncated), RADIO_STATUS from the radio (51/68).
    let mut sorted: Vec<u32> = ids.iter().map(|x| x.2).collect();
    sorted.sort_unstable();
    assert_eq!(sorted, vec![30, 30, 30, 31, 74, 105, 109]);
    assert!(ids.contains(&(51, 68, 109)));
    let (_, q) = state.attitude.expect("ATTITUDE_QUATERNION from 1/1 was used");
    let n: f32 = q.iter().map(|x| x * x).sum();
    assert!((n - 1.0).abs() < 1e-3, "a unit attitude: {q:?}");
    assert_eq!(state.used, 1, "only ATTITUDE_QUATERNION carries state here");
    assert_eq!(state.ignored, 6, "the others are counted as ignored");
    assert!(state.yaw_ned.is_some_and(f32::is_finite));
}
