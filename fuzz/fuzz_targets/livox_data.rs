//! Mid-360 point and IMU packets: the checked view and every accessor, then the receiver's
//! whole acceptance path (source, header, duplicate, CRC, counters, clock map, points) on
//! the input cut into datagrams. Nothing may panic; an accepted batch holds finite points.
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2m_proto::livox::client::{LivoxConfig, LivoxCounters, PointStream};
use p2m_proto::livox::wire::DataPacket;

fuzz_target!(|data: &[u8]| {
    if let Ok(p) = DataPacket::new_checked(data) {
        for i in 0..=p.dot_num() {
            let _ = p.point(i);
            let _ = p.imu(i);
            let _ = p.sample_time_ns(i);
        }
        let _ = (p.crc(), p.udp_cnt(), p.time_type(), p.timestamp_ns(), p.time_interval_ns());
    }
    let cfg =
        LivoxConfig { sensor_ip: std::net::Ipv4Addr::new(127, 0, 0, 2), ..LivoxConfig::default() };
    let from = std::net::SocketAddr::from(([127, 0, 0, 2], 56300));
    let stray = std::net::SocketAddr::from(([127, 0, 0, 3], 56300));
    let c = LivoxCounters::default();
    let mut s = PointStream::default();
    // Datagrams: a 2-byte length, then that many bytes, repeated.
    let mut rest = data;
    let mut t = 0i64;
    while rest.len() >= 2 {
        let n = usize::from(u16::from_le_bytes([rest[0], rest[1]])).min(rest.len() - 2);
        let (d, r) = rest[2..].split_at(n);
        rest = r;
        t += 480;
        let src = if n % 7 == 3 { stray } else { from };
        if let Some(b) = s.accept(d, src, &cfg, t, &c) {
            assert!(b.len <= b.points.len());
            assert!(b.points[..b.len].iter().flatten().all(|x| x.is_finite()));
        }
    }
});
