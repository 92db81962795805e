//! The data packets (spec 2-4): points and IMU samples, and the packet counter's rule.

use super::field::{self, data as F};
use super::{
    f32_at, i32_at, put, u16_at, u32_at, WireError, CRC32, DATA_HEADER_LEN, G_M_S2,
    POINTS_PER_PACKET,
};

/// A data packet's sample type (`data_type`, spec section 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataType {
    /// 0: IMU, 24 bytes per sample.
    Imu,
    /// 1: Cartesian 32-bit, mm, 14 bytes per point.
    CartesianHigh,
    /// 2: Cartesian 16-bit, 10 mm, 8 bytes per point.
    CartesianLow,
    /// 3: spherical, 10 bytes per point.
    Spherical,
}

impl DataType {
    /// From the wire byte.
    pub fn from_byte(b: u8) -> Option<Self> {
        Some(match b {
            0 => DataType::Imu,
            1 => DataType::CartesianHigh,
            2 => DataType::CartesianLow,
            3 => DataType::Spherical,
            _ => return None,
        })
    }

    /// The wire byte.
    pub fn byte(self) -> u8 {
        match self {
            DataType::Imu => 0,
            DataType::CartesianHigh => 1,
            DataType::CartesianLow => 2,
            DataType::Spherical => 3,
        }
    }

    /// Bytes per sample.
    pub fn sample_len(self) -> usize {
        match self {
            DataType::Imu => 24,
            DataType::CartesianHigh => 14,
            DataType::CartesianLow => 8,
            DataType::Spherical => 10,
        }
    }
}

/// The CRC check of a data packet (spec 2.1: unverified on hardware, some firmware leaves
/// it zero).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataCrc {
    /// Stored and matching.
    Ok,
    /// Stored as zero: absent.
    Absent,
    /// Stored and not matching.
    Mismatch,
}

/// A point or IMU packet, its header checked once by [`DataPacket::new_checked`].
#[derive(Debug, Clone, Copy)]
pub struct DataPacket<'a> {
    b: &'a [u8],
    kind: DataType,
}

impl<'a> DataPacket<'a> {
    /// Checks the header against the datagram: length, version, data type and that
    /// `dot_num` samples fill `length` exactly (96 points for point types, at least one IMU
    /// sample). Trailing bytes after `length` are ignored. The CRC is not checked here
    /// (see [`DataPacket::crc`]).
    ///
    /// # Errors
    /// The [`WireError`] naming the first problem.
    pub fn new_checked(datagram: &'a [u8]) -> Result<Self, WireError> {
        if datagram.len() < DATA_HEADER_LEN {
            return Err(WireError::Truncated);
        }
        if datagram[F::VERSION] != 0 {
            return Err(WireError::BadVersion);
        }
        let length = usize::from(u16_at(datagram, F::LENGTH));
        if length > datagram.len() {
            return Err(WireError::Truncated);
        }
        let kind = DataType::from_byte(datagram[F::DATA_TYPE]).ok_or(WireError::UnknownDataType)?;
        let n = usize::from(u16_at(datagram, F::DOT_NUM));
        let count_ok = match kind {
            DataType::Imu => n >= 1,
            _ => n == POINTS_PER_PACKET,
        };
        if !count_ok || DATA_HEADER_LEN + n * kind.sample_len() != length {
            return Err(WireError::BadLength);
        }
        Ok(DataPacket { b: &datagram[..length], kind })
    }

    /// The sample type.
    pub fn data_type(&self) -> DataType {
        self.kind
    }

    /// Samples in the packet.
    pub fn dot_num(&self) -> usize {
        usize::from(u16_at(self.b, F::DOT_NUM))
    }

    /// Last sample time minus the first, ns (the wire unit is 0.1 us).
    pub fn time_interval_ns(&self) -> u64 {
        u64::from(u16_at(self.b, F::TIME_INTERVAL)) * 100
    }

    /// The packet counter.
    pub fn udp_cnt(&self) -> u16 {
        u16_at(self.b, F::UDP_CNT)
    }

    /// Time source: 0 none (since power-on), 1 PTP, 2 GPS.
    pub fn time_type(&self) -> u8 {
        self.b[F::TIME_TYPE]
    }

    /// Time of the first sample, ns.
    pub fn timestamp_ns(&self) -> u64 {
        u64::from_le_bytes(self.b[F::TIMESTAMP].try_into().unwrap_or([0; 8]))
    }

    /// Time of sample `i`: samples are equally spaced over the interval (spec 2.3,
    /// divided by `dot_num - 1`; a single sample has the packet time).
    pub fn sample_time_ns(&self, i: usize) -> u64 {
        let n = self.dot_num();
        if n <= 1 {
            return self.timestamp_ns();
        }
        self.timestamp_ns() + self.time_interval_ns() * i as u64 / (n as u64 - 1)
    }

    /// Checks the CRC-32 over timestamp and data.
    pub fn crc(&self) -> DataCrc {
        let stored = u32_at(self.b, F::CRC32);
        if stored == 0 {
            DataCrc::Absent
        } else if CRC32.checksum(&self.b[F::TIMESTAMP.start..]) == stored {
            DataCrc::Ok
        } else {
            DataCrc::Mismatch
        }
    }

    fn sample(&self, i: usize) -> &'a [u8] {
        let l = self.kind.sample_len();
        &self.b[F::SAMPLES + i * l..F::SAMPLES + (i + 1) * l]
    }

    /// Point `i` in the sensor frame, m, with its reflectivity; `None` for IMU packets and
    /// for `i` out of range. A point at the origin is "no return" (spec section 7.7).
    pub fn point(&self, i: usize) -> Option<([f32; 3], u8)> {
        if i >= self.dot_num() {
            return None;
        }
        let s = self.sample(i);
        match self.kind {
            DataType::Imu => None,
            DataType::CartesianHigh => {
                use field::cartesian_high as P;
                Some((P::XYZ.map(|f| i32_at(s, f) as f32 / 1000.0), s[P::REFLECTIVITY]))
            }
            DataType::CartesianLow => {
                use field::cartesian_low as P;
                Some((P::XYZ.map(|f| f32::from(u16_at(s, f) as i16) / 100.0), s[P::REFLECTIVITY]))
            }
            DataType::Spherical => {
                use field::spherical as P;
                let r = u32_at(s, P::DEPTH) as f32 / 1000.0;
                let theta = (f32::from(u16_at(s, P::THETA)) * 0.01).to_radians();
                let phi = (f32::from(u16_at(s, P::PHI)) * 0.01).to_radians();
                let (st, ct) = theta.sin_cos();
                let (sp, cp) = phi.sin_cos();
                Some(([r * st * cp, r * st * sp, r * ct], s[P::REFLECTIVITY]))
            }
        }
    }

    /// IMU sample `i`: gyro rad/s and acceleration m/s^2 (converted from g); `None` for
    /// point packets.
    pub fn imu(&self, i: usize) -> Option<ImuSample> {
        if self.kind != DataType::Imu || i >= self.dot_num() {
            return None;
        }
        let s = self.sample(i);
        Some(ImuSample {
            gyro_rad_s: field::imu::GYRO.map(|f| f32_at(s, f)),
            accel_m_s2: field::imu::ACC.map(|f| f32_at(s, f) * G_M_S2),
        })
    }
}

/// One IMU sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// Angular rate, rad/s, sensor frame.
    pub gyro_rad_s: [f32; 3],
    /// Specific force, m/s^2, sensor frame.
    pub accel_m_s2: [f32; 3],
}

/// Writes a Cartesian-high point packet (what the emulated sensor sends): points in m
/// (rounded to mm), the CRC filled in. Returns the packet's length (1380).
pub fn write_point_packet(
    out: &mut [u8; DATA_HEADER_LEN + POINTS_PER_PACKET * 14],
    udp_cnt: u16,
    timestamp_ns: u64,
    time_interval_ns: u64,
    points: &[[f32; 3]; POINTS_PER_PACKET],
    reflectivity: &[u8; POINTS_PER_PACKET],
) -> usize {
    use field::cartesian_high as P;
    let len = out.len();
    out.fill(0);
    put(out, F::LENGTH, &(len as u16).to_le_bytes());
    let ti = (time_interval_ns / 100).min(u64::from(u16::MAX)) as u16;
    put(out, F::TIME_INTERVAL, &ti.to_le_bytes());
    put(out, F::DOT_NUM, &(POINTS_PER_PACKET as u16).to_le_bytes());
    put(out, F::UDP_CNT, &udp_cnt.to_le_bytes());
    out[F::DATA_TYPE] = DataType::CartesianHigh.byte();
    put(out, F::TIMESTAMP, &timestamp_ns.to_le_bytes());
    let size = DataType::CartesianHigh.sample_len();
    for (i, (p, r)) in points.iter().zip(reflectivity).enumerate() {
        let s = &mut out[F::SAMPLES + size * i..][..size];
        for (f, c) in P::XYZ.into_iter().zip(p) {
            let mm = (f64::from(*c) * 1e3).round().clamp(f64::from(i32::MIN), f64::from(i32::MAX));
            put(s, f, &(mm as i32).to_le_bytes());
        }
        s[P::REFLECTIVITY] = *r;
    }
    let crc = CRC32.checksum(&out[F::TIMESTAMP.start..]);
    put(out, F::CRC32, &crc.to_le_bytes());
    len
}

/// Writes a one-sample IMU packet (60 bytes); `accel` in m/s^2 (sent in g).
pub fn write_imu_packet(
    out: &mut [u8; DATA_HEADER_LEN + 24],
    udp_cnt: u16,
    timestamp_ns: u64,
    s: &ImuSample,
) -> usize {
    use field::imu as I;
    let len = out.len();
    out.fill(0);
    put(out, F::LENGTH, &(len as u16).to_le_bytes());
    put(out, F::DOT_NUM, &1u16.to_le_bytes());
    put(out, F::UDP_CNT, &udp_cnt.to_le_bytes());
    out[F::DATA_TYPE] = DataType::Imu.byte();
    put(out, F::TIMESTAMP, &timestamp_ns.to_le_bytes());
    let sample = &mut out[F::SAMPLES..];
    for k in 0..3 {
        put(sample, I::GYRO[k].clone(), &s.gyro_rad_s[k].to_le_bytes());
        put(sample, I::ACC[k].clone(), &(s.accel_m_s2[k] / G_M_S2).to_le_bytes());
    }
    let crc = CRC32.checksum(&out[F::TIMESTAMP.start..]);
    put(out, F::CRC32, &crc.to_le_bytes());
    len
}

/// What a packet counter says about a stream (spec 2.2, the rule that works whether the
/// counter is free-running or reset per frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqEvent {
    /// The first packet seen.
    First,
    /// The next one.
    InOrder,
    /// The same counter again: a duplicate or a stalled sender.
    Duplicate,
    /// `n` packets were lost before this one.
    Lost(u16),
    /// A jump backwards or far forwards: a reset or a reordering (not counted as loss).
    Reordered,
}

/// Tracks one stream's `udp_cnt` with wrapping arithmetic.
#[derive(Debug, Clone, Copy, Default)]
pub struct SeqTracker {
    prev: Option<u16>,
}

/// Gaps below this are loss; larger forward jumps are resets or reorders.
pub const SEQ_LOSS_WINDOW: u16 = 1024;

impl SeqTracker {
    /// Whether `cnt` repeats the last counter seen (checked before the CRC, so a flood of
    /// duplicates costs no checksum).
    pub fn is_duplicate(&self, cnt: u16) -> bool {
        self.prev == Some(cnt)
    }

    /// Classifies the next counter and remembers it (a duplicate leaves the state as is).
    pub fn observe(&mut self, cnt: u16) -> SeqEvent {
        let Some(prev) = self.prev else {
            self.prev = Some(cnt);
            return SeqEvent::First;
        };
        let d = cnt.wrapping_sub(prev);
        match d {
            0 => SeqEvent::Duplicate,
            1 => {
                self.prev = Some(cnt);
                SeqEvent::InOrder
            }
            d if d < SEQ_LOSS_WINDOW => {
                self.prev = Some(cnt);
                SeqEvent::Lost(d - 1)
            }
            _ => {
                // A reorder is a small step back: keep the newest counter then.
                if prev.wrapping_sub(cnt) >= SEQ_LOSS_WINDOW {
                    self.prev = Some(cnt);
                }
                SeqEvent::Reordered
            }
        }
    }
}
