//! `p2m replay` on a capture: a pcap of Ethernet/IPv4/UDP frames carrying the emulated
//! Mid-360's SDK2 packets (a vehicle hovering at a benchmark start), with a corrupted
//! packet, a forged one from another address and traffic to another port mixed in, and a
//! MAVLink telemetry log of the same hover. The replay is deterministic (two runs, the same
//! bytes), counts every rejection, sees the obstacles, and writes MCAP.

use std::path::{Path, PathBuf};
use std::process::Command;

use mavlink::dialects::common::{self as c, MavMessage};
use p2m_proto::livox::wire;
use p2m_sim::episode::Episode;
use p2m_sim::scenario;
use pcap_file::pcap::{PcapHeader, PcapPacket, PcapWriter};
use pcap_file::DataLink;

fn udp_frame(src: [u8; 4], sport: u16, dst: [u8; 4], dport: u16, payload: &[u8]) -> Vec<u8> {
    let mut f = vec![0u8; 14 + 20 + 8 + payload.len()];
    f[0..6].copy_from_slice(&[0x02, 0, 0, 0, 0, 1]);
    f[6..12].copy_from_slice(&[0x02, 0, 0, 0, 0, 2]);
    f[12..14].copy_from_slice(&0x0800u16.to_be_bytes());
    let ip = &mut f[14..34];
    ip[0] = 0x45;
    ip[2..4].copy_from_slice(&((20 + 8 + payload.len()) as u16).to_be_bytes());
    ip[8] = 64;
    ip[9] = 17;
    ip[12..16].copy_from_slice(&src);
    ip[16..20].copy_from_slice(&dst);
    let u = &mut f[34..42];
    u[0..2].copy_from_slice(&sport.to_be_bytes());
    u[2..4].copy_from_slice(&dport.to_be_bytes());
    u[4..6].copy_from_slice(&((8 + payload.len()) as u16).to_be_bytes());
    f[42..].copy_from_slice(payload);
    f
}

/// Writes the capture and the tlog; returns how many genuine point packets went in.
fn make_capture(dir: &Path) -> usize {
    let scn = scenario::builtin("t1-44s").expect("row");
    let mut ep = Episode::new(&scn, 3, true, false);
    let start = ep.start();
    let file = std::fs::File::create(dir.join("hover.pcap")).expect("pcap");
    let header = PcapHeader { datalink: DataLink::ETHERNET, ..Default::default() };
    let mut w = PcapWriter::with_header(file, header).expect("pcap header");
    let mut tlog = Vec::new();
    let mut cnt = 0u16;
    let mut genuine = 0;
    let base_us = 1_700_000_000_000_000u64;
    let (sensor, host) = ([192, 168, 1, 193], [192, 168, 1, 50]);
    for step in 0..50u64 {
        let obs = ep.observation();
        let (p, v) = (obs.position, obs.velocity);
        let ms = (step * 20) as u32;
        for m in [
            MavMessage::LOCAL_POSITION_NED(c::LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                x: p[1] as f32,
                y: p[0] as f32,
                z: -p[2] as f32,
                vx: v[1] as f32,
                vy: v[0] as f32,
                vz: -v[2] as f32,
            }),
            MavMessage::ATTITUDE_QUATERNION(c::ATTITUDE_QUATERNION_DATA {
                time_boot_ms: ms,
                q1: 1.0,
                ..c::ATTITUDE_QUATERNION_DATA::DEFAULT
            }),
        ] {
            tlog.extend_from_slice(&(base_us + step * 20_000).to_be_bytes());
            let h = mavlink::MavHeader { system_id: 1, component_id: 1, sequence: step as u8 };
            mavlink::write_versioned_msg(&mut tlog, mavlink::MavlinkVersion::V2, h, &m)
                .expect("frame");
        }
        let hold = v.map(|x| -2.0 * x);
        ep.advance(hold);
        for (k, (pk, _)) in ep.packets().iter().enumerate() {
            let mut buf = [0u8; 1380];
            wire::write_point_packet(
                &mut buf,
                cnt,
                pk.time_ns,
                pk.interval_ns,
                &pk.points,
                &pk.reflectivity,
            );
            cnt = cnt.wrapping_add(1);
            // The packet is captured when its last point is taken.
            let t_us = base_us + (pk.time_ns + pk.interval_ns) / 1000;
            let ts = std::time::Duration::from_micros(t_us);
            let mut emit = |data: Vec<u8>| {
                w.write_packet(&PcapPacket::new(ts, data.len() as u32, &data)).expect("packet");
            };
            if step == 20 && k == 0 {
                let mut bad = buf;
                bad[500] ^= 0x40;
                emit(udp_frame(sensor, 56300, host, 56301, &bad));
                continue;
            }
            emit(udp_frame(sensor, 56300, host, 56301, &buf));
            genuine += 1;
            if step == 30 && k == 0 {
                emit(udp_frame([192, 168, 1, 77], 56300, host, 56301, &buf));
                emit(udp_frame(sensor, 56400, host, 56401, &[0u8; 60]));
            }
        }
    }
    std::fs::write(dir.join("hover.tlog"), tlog).expect("tlog");
    std::fs::write(
        dir.join("fly.toml"),
        format!(
            "[lidar]\nsensor_ip = \"192.168.1.193\"\n[flight]\ngoal_m = [{}, {}, {}]\n",
            start[0],
            start[1] + 30.0,
            start[2]
        ),
    )
    .expect("config");
    genuine
}

fn replay(dir: &Path, out: &str, tlog: bool) -> PathBuf {
    let o = dir.join(out);
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_p2m"));
    cmd.current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."))
        .arg("replay")
        .arg(dir.join("hover.pcap"))
        .arg("--config")
        .arg(dir.join("fly.toml"))
        .arg("--out")
        .arg(&o);
    if tlog {
        cmd.arg("--mavlink").arg(dir.join("hover.tlog"));
    }
    let r = cmd.output().expect("p2m replay");
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    o
}

fn counter(s: &serde_json::Value, name: &str) -> u64 {
    s["lidar"]
        .as_array()
        .and_then(|a| a.iter().find(|c| c[0] == name))
        .and_then(|c| c[1].as_u64())
        .unwrap_or(u64::MAX)
}

#[test]
fn replay_is_deterministic_counts_rejections_and_sees_the_obstacles() {
    let dir = std::env::temp_dir().join(format!("p2m-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let genuine = make_capture(&dir);
    let a = replay(&dir, "a", true);
    let b = replay(&dir, "b", true);
    for f in [
        "distance_map.npy",
        "flow.npy",
        "command.npy",
        "flags.npy",
        "time_us.npy",
        "replay.mcap",
        "summary.json",
    ] {
        let (x, y) = (std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap());
        assert!(!x.is_empty() && x == y, "{f} differs between two replays");
    }
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["batches"].as_u64(), Some(genuine as u64), "{s}");
    assert_eq!(counter(&s, "crc_mismatch"), 1);
    assert_eq!(counter(&s, "wrong_source"), 1);
    assert_eq!(s["other_ports"].as_u64(), Some(1));
    assert!(s["ticks"].as_u64().unwrap_or(0) >= 50);
    // With the telemetry log the state is fresh: the policy flew every tick once the
    // LiDAR was there.
    assert!(s["policy_ticks"].as_u64().unwrap_or(0) >= 40, "{s}");
    let map = std::fs::read(a.join("distance_map.npy")).unwrap();
    let vals: Vec<f32> = map[map.len() - 4 * 216..]
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert!(vals.iter().any(|&v| v > 0.2), "the columns of t1-44s are seen within 8 m");
    let mcap = std::fs::read(a.join("replay.mcap")).unwrap();
    assert_eq!(&mcap[..8], b"\x89MCAP0\r\n", "an MCAP file");
    assert!(
        mcap.windows(9).any(|w| w == b"/p2m/tick")
            && mcap.windows(17).any(|w| w == b"/p2m/distance_map")
    );
    // Without the log the vehicle is at the origin, level: the same scene, seen from the
    // sensor, and no state failsafe.
    let c = replay(&dir, "c", false);
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(c.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["batches"].as_u64(), Some(genuine as u64));
    let _ = std::fs::remove_dir_all(&dir);
}
