//! The Mid-360's wire formats, as views over bytes checked once (smoltcp style): the data
//! packets (points, IMU) and the control frames (discovery, configuration, inquiry, push),
//! with builders for what the host and the emulated sensor send.
//!
//! Every offset, size and code is from ../shared/spec/livox-mid360.md (sections 2-5). All
//! fields are little-endian and read byte-wise (the control payloads are not aligned).

use core::fmt;

use crc::{Crc, CRC_16_IBM_3740, CRC_32_ISO_HDLC};

/// The control header's CRC (CRC-16/CCITT-FALSE, over bytes 0..18).
pub const CRC16: Crc<u16> = Crc::<u16>::new(&CRC_16_IBM_3740);
/// The control payload's and the data packet's CRC (zlib's CRC-32).
pub const CRC32: Crc<u32> = Crc::<u32>::new(&CRC_32_ISO_HDLC);

/// Data packet header length.
pub const DATA_HEADER_LEN: usize = 36;
/// Points per point packet (all three point types).
pub const POINTS_PER_PACKET: usize = 96;
/// Control frame header length.
pub const CONTROL_HEADER_LEN: usize = 24;
/// Largest control frame.
pub const CONTROL_MAX_LEN: usize = 1400;
/// Start of a control frame.
pub const SOF: u8 = 0xAA;
/// `dev_type` of a Mid-360 in the discovery answer.
pub const DEV_TYPE_MID360: u8 = 9;

/// Standard g, m/s^2: IMU accelerations arrive in g.
pub const G_M_S2: f32 = 9.806_65;

/// Why a datagram was not accepted. Each has a counter in the client.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WireError {
    /// Shorter than its header or than its `length` field.
    Truncated,
    /// `version` is not 0 (or `sof` is not 0xAA).
    BadVersion,
    /// `length` disagrees with the datagram or the sample count.
    BadLength,
    /// An unknown `data_type`.
    UnknownDataType,
    /// A header or payload CRC does not match.
    BadCrc,
    /// A control payload too short for its command, or a key-value list that overruns.
    BadPayload,
}

impl fmt::Display for WireError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            WireError::Truncated => "truncated",
            WireError::BadVersion => "bad version or start byte",
            WireError::BadLength => "length field disagrees with the datagram",
            WireError::UnknownDataType => "unknown data type",
            WireError::BadCrc => "CRC mismatch",
            WireError::BadPayload => "malformed payload",
        })
    }
}

impl std::error::Error for WireError {}

fn u16_at(b: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([b[i], b[i + 1]])
}

fn u32_at(b: &[u8], i: usize) -> u32 {
    u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]])
}

fn i32_at(b: &[u8], i: usize) -> i32 {
    u32_at(b, i) as i32
}

fn f32_at(b: &[u8], i: usize) -> f32 {
    f32::from_bits(u32_at(b, i))
}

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
        if datagram[0] != 0 {
            return Err(WireError::BadVersion);
        }
        let length = usize::from(u16_at(datagram, 1));
        if length > datagram.len() {
            return Err(WireError::Truncated);
        }
        let kind = DataType::from_byte(datagram[10]).ok_or(WireError::UnknownDataType)?;
        let n = usize::from(u16_at(datagram, 5));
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
        usize::from(u16_at(self.b, 5))
    }

    /// Last sample time minus the first, ns (the wire unit is 0.1 us).
    pub fn time_interval_ns(&self) -> u64 {
        u64::from(u16_at(self.b, 3)) * 100
    }

    /// The packet counter.
    pub fn udp_cnt(&self) -> u16 {
        u16_at(self.b, 7)
    }

    /// Time source: 0 none (since power-on), 1 PTP, 2 GPS.
    pub fn time_type(&self) -> u8 {
        self.b[11]
    }

    /// Time of the first sample, ns.
    pub fn timestamp_ns(&self) -> u64 {
        u64::from_le_bytes(self.b[28..36].try_into().unwrap_or([0; 8]))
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
        let stored = u32_at(self.b, 24);
        if stored == 0 {
            DataCrc::Absent
        } else if CRC32.checksum(&self.b[28..]) == stored {
            DataCrc::Ok
        } else {
            DataCrc::Mismatch
        }
    }

    fn sample(&self, i: usize) -> &'a [u8] {
        let l = self.kind.sample_len();
        &self.b[DATA_HEADER_LEN + i * l..DATA_HEADER_LEN + (i + 1) * l]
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
                Some(([0, 4, 8].map(|o| i32_at(s, o) as f32 / 1000.0), s[12]))
            }
            DataType::CartesianLow => {
                Some(([0, 2, 4].map(|o| f32::from(u16_at(s, o) as i16) / 100.0), s[6]))
            }
            DataType::Spherical => {
                let r = u32_at(s, 0) as f32 / 1000.0;
                let theta = (f32::from(u16_at(s, 4)) * 0.01).to_radians();
                let phi = (f32::from(u16_at(s, 6)) * 0.01).to_radians();
                let (st, ct) = theta.sin_cos();
                let (sp, cp) = phi.sin_cos();
                Some(([r * st * cp, r * st * sp, r * ct], s[8]))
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
            gyro_rad_s: [0, 4, 8].map(|o| f32_at(s, o)),
            accel_m_s2: [12, 16, 20].map(|o| f32_at(s, o) * G_M_S2),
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
    let len = out.len();
    out.fill(0);
    out[1..3].copy_from_slice(&(len as u16).to_le_bytes());
    let ti = (time_interval_ns / 100).min(u64::from(u16::MAX)) as u16;
    out[3..5].copy_from_slice(&ti.to_le_bytes());
    out[5..7].copy_from_slice(&(POINTS_PER_PACKET as u16).to_le_bytes());
    out[7..9].copy_from_slice(&udp_cnt.to_le_bytes());
    out[10] = DataType::CartesianHigh.byte();
    out[28..36].copy_from_slice(&timestamp_ns.to_le_bytes());
    for (i, (p, r)) in points.iter().zip(reflectivity).enumerate() {
        let o = DATA_HEADER_LEN + 14 * i;
        for (k, c) in p.iter().enumerate() {
            let mm = (f64::from(*c) * 1e3).round().clamp(f64::from(i32::MIN), f64::from(i32::MAX));
            out[o + 4 * k..o + 4 * k + 4].copy_from_slice(&(mm as i32).to_le_bytes());
        }
        out[o + 12] = *r;
    }
    let crc = CRC32.checksum(&out[28..]);
    out[24..28].copy_from_slice(&crc.to_le_bytes());
    len
}

/// Writes a one-sample IMU packet (60 bytes); `accel` in m/s^2 (sent in g).
pub fn write_imu_packet(
    out: &mut [u8; DATA_HEADER_LEN + 24],
    udp_cnt: u16,
    timestamp_ns: u64,
    s: &ImuSample,
) -> usize {
    out.fill(0);
    out[1..3].copy_from_slice(&60u16.to_le_bytes());
    out[5..7].copy_from_slice(&1u16.to_le_bytes());
    out[7..9].copy_from_slice(&udp_cnt.to_le_bytes());
    out[10] = DataType::Imu.byte();
    out[28..36].copy_from_slice(&timestamp_ns.to_le_bytes());
    for k in 0..3 {
        out[36 + 4 * k..40 + 4 * k].copy_from_slice(&s.gyro_rad_s[k].to_le_bytes());
        let g = s.accel_m_s2[k] / G_M_S2;
        out[48 + 4 * k..52 + 4 * k].copy_from_slice(&g.to_le_bytes());
    }
    let crc = CRC32.checksum(&out[28..]);
    out[24..28].copy_from_slice(&crc.to_le_bytes());
    60
}

/// Control command ids (spec 5.3) that p2m sends or answers.
pub mod cmd {
    /// Discovery by broadcast.
    pub const DISCOVERY: u16 = 0x0000;
    /// Write key-values.
    pub const CONFIGURE: u16 = 0x0100;
    /// Read keys.
    pub const INQUIRE: u16 = 0x0101;
    /// Periodic state push (sensor to host, not acknowledged).
    pub const PUSH: u16 = 0x0102;
    /// Reboot.
    pub const REBOOT: u16 = 0x0200;
}

/// Parameter keys (spec 5.5) that p2m writes or reads.
pub mod key {
    /// u8: 1 Cartesian high, 2 low, 3 spherical.
    pub const PCL_DATA_TYPE: u16 = 0x0000;
    /// u8: 0 non-repetitive.
    pub const PATTERN_MODE: u16 = 0x0001;
    /// Push stream destination: IP, host port, sensor port.
    pub const STATE_INFO_HOST: u16 = 0x0005;
    /// Point stream destination.
    pub const POINTCLOUD_HOST: u16 = 0x0006;
    /// IMU stream destination.
    pub const IMU_HOST: u16 = 0x0007;
    /// u8 target working state: 1 sampling, 2 idle, 9 ready.
    pub const WORK_TGT_MODE: u16 = 0x001A;
    /// u8: IMU on.
    pub const IMU_DATA_EN: u16 = 0x001C;
    /// 16 ASCII bytes.
    pub const SN: u16 = 0x8000;
    /// u8 current working state.
    pub const CUR_WORK_STATE: u16 = 0x8006;
    /// u8: 1 application firmware.
    pub const FW_TYPE: u16 = 0x8010;
}

/// Whether a frame asks or answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameKind {
    /// `cmd_type` 0.
    Request,
    /// `cmd_type` 1.
    Ack,
}

/// A control frame, checked once by [`ControlFrame::new_checked`] (start byte, version,
/// length against the datagram, both CRCs).
#[derive(Debug, Clone, Copy)]
pub struct ControlFrame<'a> {
    b: &'a [u8],
}

impl<'a> ControlFrame<'a> {
    /// Checks a datagram.
    ///
    /// # Errors
    /// The [`WireError`] naming the first problem.
    pub fn new_checked(datagram: &'a [u8]) -> Result<Self, WireError> {
        if datagram.len() < CONTROL_HEADER_LEN {
            return Err(WireError::Truncated);
        }
        if datagram[0] != SOF || datagram[1] != 0 {
            return Err(WireError::BadVersion);
        }
        let length = usize::from(u16_at(datagram, 2));
        if length < CONTROL_HEADER_LEN || length > CONTROL_MAX_LEN {
            return Err(WireError::BadLength);
        }
        if length > datagram.len() {
            return Err(WireError::Truncated);
        }
        if datagram[10] > 1 {
            return Err(WireError::BadPayload);
        }
        let b = &datagram[..length];
        if CRC16.checksum(&b[..18]) != u16_at(b, 18) {
            return Err(WireError::BadCrc);
        }
        let data = &b[CONTROL_HEADER_LEN..];
        let want = if data.is_empty() { 0 } else { CRC32.checksum(data) };
        if want != u32_at(b, 20) {
            return Err(WireError::BadCrc);
        }
        Ok(ControlFrame { b })
    }

    /// The sequence number (matched against requests).
    pub fn seq(&self) -> u32 {
        u32_at(self.b, 4)
    }

    /// The command id.
    pub fn cmd_id(&self) -> u16 {
        u16_at(self.b, 8)
    }

    /// Request or acknowledgement.
    pub fn kind(&self) -> FrameKind {
        if self.b[10] == 0 {
            FrameKind::Request
        } else {
            FrameKind::Ack
        }
    }

    /// 0 host, 1 sensor.
    pub fn sender_type(&self) -> u8 {
        self.b[11]
    }

    /// The command payload.
    pub fn data(&self) -> &'a [u8] {
        &self.b[CONTROL_HEADER_LEN..]
    }
}

/// Writes a control frame into `out` (header, both CRCs); returns its length.
///
/// # Errors
/// [`WireError::BadLength`] if `data` does not fit in a frame or in `out`.
pub fn write_control(
    out: &mut [u8],
    seq: u32,
    cmd_id: u16,
    kind: FrameKind,
    sender_type: u8,
    data: &[u8],
) -> Result<usize, WireError> {
    let len = CONTROL_HEADER_LEN + data.len();
    if len > CONTROL_MAX_LEN || len > out.len() {
        return Err(WireError::BadLength);
    }
    let f = &mut out[..len];
    f[..CONTROL_HEADER_LEN].fill(0);
    f[0] = SOF;
    f[2..4].copy_from_slice(&(len as u16).to_le_bytes());
    f[4..8].copy_from_slice(&seq.to_le_bytes());
    f[8..10].copy_from_slice(&cmd_id.to_le_bytes());
    f[10] = match kind {
        FrameKind::Request => 0,
        FrameKind::Ack => 1,
    };
    f[11] = sender_type;
    let c16 = CRC16.checksum(&f[..18]);
    f[18..20].copy_from_slice(&c16.to_le_bytes());
    let c32 = if data.is_empty() { 0 } else { CRC32.checksum(data) };
    f[20..24].copy_from_slice(&c32.to_le_bytes());
    f[CONTROL_HEADER_LEN..].copy_from_slice(data);
    Ok(len)
}

/// Iterates a packed `{u16 key, u16 length, value}` list of `count` entries; yields
/// `Err(BadPayload)` once and stops if the list overruns the bytes.
pub struct KeyValues<'a> {
    b: &'a [u8],
    left: u16,
}

impl<'a> KeyValues<'a> {
    /// A list of `count` entries in `b`.
    pub fn new(b: &'a [u8], count: u16) -> Self {
        KeyValues { b, left: count }
    }
}

impl<'a> Iterator for KeyValues<'a> {
    type Item = Result<(u16, &'a [u8]), WireError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.left == 0 {
            return None;
        }
        self.left -= 1;
        if self.b.len() < 4 {
            self.left = 0;
            return Some(Err(WireError::BadPayload));
        }
        let k = u16_at(self.b, 0);
        let l = usize::from(u16_at(self.b, 2));
        if self.b.len() < 4 + l {
            self.left = 0;
            return Some(Err(WireError::BadPayload));
        }
        let v = &self.b[4..4 + l];
        self.b = &self.b[4 + l..];
        Some(Ok((k, v)))
    }
}

/// Appends a key-value entry to a configuration payload under construction.
pub fn push_kv(out: &mut Vec<u8>, key: u16, value: &[u8]) {
    out.extend_from_slice(&key.to_le_bytes());
    out.extend_from_slice(&(value.len() as u16).to_le_bytes());
    out.extend_from_slice(value);
}

/// A configuration (0x0100) or push (0x0102) payload: key count, reserved, the entries.
pub fn kv_payload(entries: &[(u16, &[u8])]) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + entries.iter().map(|e| 4 + e.1.len()).sum::<usize>());
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    out.extend_from_slice(&[0, 0]);
    for (k, v) in entries {
        push_kv(&mut out, *k, v);
    }
    out
}

/// The entries of a configuration request or push payload.
///
/// # Errors
/// [`WireError::BadPayload`] for a payload shorter than its count header.
pub fn kv_entries(data: &[u8]) -> Result<KeyValues<'_>, WireError> {
    if data.len() < 4 {
        return Err(WireError::BadPayload);
    }
    Ok(KeyValues::new(&data[4..], u16_at(data, 0)))
}

/// An inquiry (0x0101) request payload.
pub fn inquire_payload(keys: &[u16]) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + 2 * keys.len());
    out.extend_from_slice(&(keys.len() as u16).to_le_bytes());
    out.extend_from_slice(&[0, 0]);
    for k in keys {
        out.extend_from_slice(&k.to_le_bytes());
    }
    out
}

/// The keys of an inquiry request.
///
/// # Errors
/// [`WireError::BadPayload`] if the count overruns the payload.
pub fn inquire_keys(data: &[u8]) -> Result<Vec<u16>, WireError> {
    if data.len() < 4 {
        return Err(WireError::BadPayload);
    }
    let n = usize::from(u16_at(data, 0));
    if data.len() < 4 + 2 * n {
        return Err(WireError::BadPayload);
    }
    Ok((0..n).map(|i| u16_at(data, 4 + 2 * i)).collect())
}

/// An inquiry acknowledgement: return code, then (at the unaligned offset 1) the count and
/// the entries.
///
/// # Errors
/// [`WireError::BadPayload`] for a payload shorter than 3 bytes.
pub fn inquire_ack_entries(data: &[u8]) -> Result<(u8, KeyValues<'_>), WireError> {
    if data.len() < 3 {
        return Err(WireError::BadPayload);
    }
    Ok((data[0], KeyValues::new(&data[3..], u16_at(data, 1))))
}

/// A configuration acknowledgement: return code and the key it refused.
///
/// # Errors
/// [`WireError::BadPayload`] for a payload shorter than 3 bytes.
pub fn configure_ack(data: &[u8]) -> Result<(u8, u16), WireError> {
    if data.len() < 3 {
        return Err(WireError::BadPayload);
    }
    Ok((data[0], u16_at(data, 1)))
}

/// A stream destination value (keys 0x0005-0x0007): IP, host port, sensor port.
pub fn host_ipcfg(ip: std::net::Ipv4Addr, host_port: u16, sensor_port: u16) -> [u8; 8] {
    let mut v = [0u8; 8];
    v[..4].copy_from_slice(&ip.octets());
    v[4..6].copy_from_slice(&host_port.to_le_bytes());
    v[6..8].copy_from_slice(&sensor_port.to_le_bytes());
    v
}

/// Reads a stream destination value.
pub fn parse_host_ipcfg(v: &[u8]) -> Option<(std::net::Ipv4Addr, u16, u16)> {
    if v.len() != 8 {
        return None;
    }
    Some((std::net::Ipv4Addr::new(v[0], v[1], v[2], v[3]), u16_at(v, 4), u16_at(v, 6)))
}

/// The discovery answer (24 bytes).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Discovery {
    /// 0 = OK.
    pub ret_code: u8,
    /// 9 = Mid-360.
    pub dev_type: u8,
    /// Serial number, NUL padding removed.
    pub serial: String,
    /// The sensor's address.
    pub ip: std::net::Ipv4Addr,
    /// The sensor's command port.
    pub cmd_port: u16,
}

impl Discovery {
    /// Parses a discovery acknowledgement payload.
    ///
    /// # Errors
    /// [`WireError::BadPayload`] if shorter than 24 bytes.
    pub fn parse(data: &[u8]) -> Result<Self, WireError> {
        if data.len() < 24 {
            return Err(WireError::BadPayload);
        }
        let sn = &data[2..18];
        let end = sn.iter().position(|&c| c == 0).unwrap_or(16);
        Ok(Discovery {
            ret_code: data[0],
            dev_type: data[1],
            serial: String::from_utf8_lossy(&sn[..end]).into_owned(),
            ip: std::net::Ipv4Addr::new(data[18], data[19], data[20], data[21]),
            cmd_port: u16_at(data, 22),
        })
    }

    /// The payload.
    pub fn encode(&self) -> [u8; 24] {
        let mut d = [0u8; 24];
        d[0] = self.ret_code;
        d[1] = self.dev_type;
        let sn = self.serial.as_bytes();
        let n = sn.len().min(16);
        d[2..2 + n].copy_from_slice(&sn[..n]);
        d[18..22].copy_from_slice(&self.ip.octets());
        d[22..24].copy_from_slice(&self.cmd_port.to_le_bytes());
        d
    }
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

#[cfg(test)]
mod tests {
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
        assert_eq!(f32_at(&out, 56), 1.0, "acc_z is sent in g");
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
        assert_eq!(
            inquire_keys(&inquire_payload(&[0x8006, 0x8010])).unwrap(),
            vec![0x8006, 0x8010]
        );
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
}
