//! The wire formats against the spec's vectors, round trips and refusals.

use super::*;

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace().map(|h| u8::from_str_radix(h, 16).unwrap()).collect()
}

#[test]
fn crc_check_values() {
    assert_eq!(CRC16.checksum(b"123456789"), 0x29B1);
    assert_eq!(CRC32.checksum(b"123456789"), 0xCBF4_3926);
}

/// The spec's four computed control frames (section 5.2), built and parsed.
#[test]
fn control_frames_match_the_spec_vectors() {
    let cases: [(&str, u32, u16, Vec<u8>); 4] = [
        ("AA 00 18 00 01 00 00 00 00 00 00 00 00 00 00 00 00 00 A9 1F 00 00 00 00", 1, 0, vec![]),
        (
            "AA 00 21 00 02 00 00 00 00 01 00 00 00 00 00 00 00 00 96 A5 6F D5 E7 AD 01 00 00 00 1A 00 01 00 01",
            2,
            cmd::CONFIGURE,
            kv_payload(&[(key::WORK_TGT_MODE, &[1])]),
        ),
        (
            "AA 00 1E 00 03 00 00 00 01 01 00 00 00 00 00 00 00 00 B6 AD A0 56 7C C1 01 00 00 00 06 80",
            3,
            cmd::INQUIRE,
            inquire_payload(&[key::CUR_WORK_STATE]),
        ),
        (
            "AA 00 28 00 04 00 00 00 00 01 00 00 00 00 00 00 00 00 50 17 25 29 65 E6 01 00 00 00 06 00 08 00 C0 A8 01 32 ED DB EC DB",
            4,
            cmd::CONFIGURE,
            kv_payload(&[(
                key::POINTCLOUD_HOST,
                &host_ipcfg(std::net::Ipv4Addr::new(192, 168, 1, 50), 56301, 56300),
            )]),
        ),
    ];
    for (want, seq, id, data) in cases {
        let want = hex(want);
        let mut out = [0u8; CONTROL_MAX_LEN];
        let n = write_control(&mut out, seq, id, FrameKind::Request, 0, &data).unwrap();
        assert_eq!(&out[..n], &want[..], "frame seq {seq}");
        let f = ControlFrame::new_checked(&want).unwrap();
        assert_eq!(
            (f.seq(), f.cmd_id(), f.kind(), f.data()),
            (seq, id, FrameKind::Request, &data[..])
        );
    }
}

#[test]
fn control_frames_refuse_every_corruption() {
    let mut out = [0u8; 64];
    let data = kv_payload(&[(key::WORK_TGT_MODE, &[1])]);
    let n = write_control(&mut out, 7, cmd::CONFIGURE, FrameKind::Request, 0, &data).unwrap();
    let good = out[..n].to_vec();
    for i in 0..n {
        for bit in 0..8 {
            let mut b = good.clone();
            b[i] ^= 1 << bit;
            assert!(ControlFrame::new_checked(&b).is_err(), "byte {i} bit {bit} accepted");
        }
    }
    for cut in 0..n {
        assert!(ControlFrame::new_checked(&good[..cut]).is_err(), "cut at {cut} accepted");
    }
    assert!(write_control(&mut [0u8; 2000], 1, 0, FrameKind::Ack, 1, &[0; 1377]).is_err());
}

#[test]
fn point_packets_round_trip_and_time_their_points() {
    let mut pts = [[0.0f32; 3]; POINTS_PER_PACKET];
    let mut refl = [0u8; POINTS_PER_PACKET];
    for i in 0..POINTS_PER_PACKET {
        pts[i] = [i as f32 * 0.25 - 3.0, -(i as f32) * 0.125, 1.5];
        refl[i] = i as u8;
    }
    let mut out = [0u8; 1380];
    let n = write_point_packet(&mut out, 65535, 1_000_000, 475_000, &pts, &refl);
    assert_eq!(n, 1380);
    let p = DataPacket::new_checked(&out).unwrap();
    assert_eq!(p.data_type(), DataType::CartesianHigh);
    assert_eq!((p.udp_cnt(), p.timestamp_ns(), p.crc()), (65535, 1_000_000, DataCrc::Ok));
    assert_eq!(p.sample_time_ns(0), 1_000_000);
    assert_eq!(p.sample_time_ns(95), 1_475_000);
    for i in 0..POINTS_PER_PACKET {
        let (q, r) = p.point(i).unwrap();
        assert_eq!(r, i as u8);
        for k in 0..3 {
            assert!((q[k] - pts[i][k]).abs() <= 0.0005 + 1e-6, "{i} {k}");
        }
    }
    assert!(p.point(96).is_none() && p.imu(0).is_none());
    let mut bad = out;
    bad[100] ^= 4;
    assert_eq!(DataPacket::new_checked(&bad).unwrap().crc(), DataCrc::Mismatch);
    bad[24..28].fill(0);
    assert_eq!(DataPacket::new_checked(&bad).unwrap().crc(), DataCrc::Absent);
}

#[test]
fn data_packet_header_checks() {
    let mut out = [0u8; 1380];
    write_point_packet(&mut out, 1, 0, 0, &[[1.0; 3]; 96], &[0; 96]);
    for cut in 0..1380 {
        assert!(DataPacket::new_checked(&out[..cut]).is_err(), "cut at {cut}");
    }
    let mut longer = out.to_vec();
    longer.extend_from_slice(&[9; 20]);
    assert!(DataPacket::new_checked(&longer).is_ok(), "trailing bytes are ignored");
    let mut b = out;
    b[0] = 1;
    assert_eq!(DataPacket::new_checked(&b).unwrap_err(), WireError::BadVersion);
    let mut b = out;
    b[10] = 7;
    assert_eq!(DataPacket::new_checked(&b).unwrap_err(), WireError::UnknownDataType);
    let mut b = out;
    b[5] = 95;
    assert_eq!(DataPacket::new_checked(&b).unwrap_err(), WireError::BadLength);
    let mut b = out;
    b[10] = 2; // low-resolution points need 804 bytes
    assert_eq!(DataPacket::new_checked(&b).unwrap_err(), WireError::BadLength);
}

#[test]
fn other_point_types_decode() {
    // Cartesian low: cm; spherical: mm, 0.01 degrees (zenith, azimuth).
    let mut low = vec![0u8; 36 + 96 * 8];
    let n = low.len() as u16;
    low[1..3].copy_from_slice(&n.to_le_bytes());
    low[5] = 96;
    low[10] = 2;
    low[36..38].copy_from_slice(&(-150i16).to_le_bytes());
    low[38..40].copy_from_slice(&250i16.to_le_bytes());
    low[40..42].copy_from_slice(&5i16.to_le_bytes());
    let p = DataPacket::new_checked(&low).unwrap();
    assert_eq!(p.point(0).unwrap().0, [-1.5, 2.5, 0.05]);
    let mut sph = vec![0u8; 36 + 96 * 10];
    let n = sph.len() as u16;
    sph[1..3].copy_from_slice(&n.to_le_bytes());
    sph[5] = 96;
    sph[10] = 3;
    sph[36..40].copy_from_slice(&2000u32.to_le_bytes());
    sph[40..42].copy_from_slice(&9000u16.to_le_bytes());
    sph[42..44].copy_from_slice(&9000u16.to_le_bytes());
    let q = DataPacket::new_checked(&sph).unwrap().point(0).unwrap().0;
    assert!(q[0].abs() < 1e-5 && (q[1] - 2.0).abs() < 1e-5 && q[2].abs() < 1e-5, "{q:?}");
}

#[test]
fn imu_packets_round_trip_in_g() {
    let s = ImuSample { gyro_rad_s: [0.1, -0.2, 0.3], accel_m_s2: [0.0, 0.0, G_M_S2] };
    let mut out = [0u8; 60];
    write_imu_packet(&mut out, 3, 5_000_000, &s);
    let p = DataPacket::new_checked(&out).unwrap();
    assert_eq!(p.data_type(), DataType::Imu);
    assert_eq!(f32_at(&out, 56..60), 1.0, "acc_z is sent in g");
    let r = p.imu(0).unwrap();
    assert_eq!(r.gyro_rad_s, s.gyro_rad_s);
    assert!((r.accel_m_s2[2] - G_M_S2).abs() < 1e-5);
    assert!(p.point(0).is_none());
}

#[test]
fn key_values_stop_at_an_overrun() {
    let data = kv_payload(&[(1, &[5]), (2, &[6, 7])]);
    let kv: Vec<_> = kv_entries(&data).unwrap().collect();
    assert_eq!(kv, vec![Ok((1, &[5u8][..])), Ok((2, &[6u8, 7][..]))]);
    let mut lying = data.clone();
    lying[0] = 3; // three entries claimed, two present
    let kv: Vec<_> = kv_entries(&lying).unwrap().collect();
    assert_eq!(kv.last(), Some(&Err(WireError::BadPayload)));
    let cut = &data[..data.len() - 1];
    assert!(kv_entries(cut).unwrap().any(|e| e.is_err()));
    assert!(kv_entries(&data[..3]).is_err());
    assert_eq!(inquire_keys(&inquire_payload(&[0x8006, 0x8010])).unwrap(), vec![0x8006, 0x8010]);
    assert!(inquire_keys(&inquire_payload(&[1, 2])[..7]).is_err());
}

#[test]
fn discovery_round_trips() {
    let d = Discovery {
        ret_code: 0,
        dev_type: DEV_TYPE_MID360,
        serial: "47MDL9T0020193".into(),
        ip: std::net::Ipv4Addr::new(192, 168, 1, 193),
        cmd_port: 56100,
    };
    assert_eq!(Discovery::parse(&d.encode()).unwrap(), d);
    assert!(Discovery::parse(&d.encode()[..23]).is_err());
}

#[test]
fn counters_classify_loss_duplicates_and_resets() {
    let mut t = SeqTracker::default();
    let seen: Vec<SeqEvent> =
        [65534u16, 65535, 0, 0, 3, 2, 5000, 5001].into_iter().map(|c| t.observe(c)).collect();
    use SeqEvent::*;
    assert_eq!(
        seen,
        vec![First, InOrder, InOrder, Duplicate, Lost(2), Reordered, Reordered, InOrder]
    );
}
