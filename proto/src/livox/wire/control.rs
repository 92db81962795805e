//! The control frames (spec 5): the header and its CRCs, key-value lists, inquiries, stream
//! destinations and discovery.

use super::field::{self, ack as A, control as C, discovery as D, list as L};
use super::{put, u16_at, u32_at, WireError, CONTROL_MAX_LEN, CRC16, CRC32, SOF};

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
        if datagram.len() < C::DATA {
            return Err(WireError::Truncated);
        }
        if datagram[C::SOF] != SOF || datagram[C::VERSION] != 0 {
            return Err(WireError::BadVersion);
        }
        let length = usize::from(u16_at(datagram, C::LENGTH));
        if length < C::DATA || length > CONTROL_MAX_LEN {
            return Err(WireError::BadLength);
        }
        if length > datagram.len() {
            return Err(WireError::Truncated);
        }
        if datagram[C::CMD_TYPE] > 1 {
            return Err(WireError::BadPayload);
        }
        let b = &datagram[..length];
        if CRC16.checksum(&b[..C::CRC16.start]) != u16_at(b, C::CRC16) {
            return Err(WireError::BadCrc);
        }
        let data = &b[C::DATA..];
        let want = if data.is_empty() { 0 } else { CRC32.checksum(data) };
        if want != u32_at(b, C::CRC32) {
            return Err(WireError::BadCrc);
        }
        Ok(ControlFrame { b })
    }

    /// The sequence number (matched against requests).
    pub fn seq(&self) -> u32 {
        u32_at(self.b, C::SEQ)
    }

    /// The command id.
    pub fn cmd_id(&self) -> u16 {
        u16_at(self.b, C::CMD_ID)
    }

    /// Request or acknowledgement.
    pub fn kind(&self) -> FrameKind {
        if self.b[C::CMD_TYPE] == 0 {
            FrameKind::Request
        } else {
            FrameKind::Ack
        }
    }

    /// 0 host, 1 sensor.
    pub fn sender_type(&self) -> u8 {
        self.b[C::SENDER_TYPE]
    }

    /// The command payload.
    pub fn data(&self) -> &'a [u8] {
        &self.b[C::DATA..]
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
    let len = C::DATA + data.len();
    if len > CONTROL_MAX_LEN || len > out.len() {
        return Err(WireError::BadLength);
    }
    let f = &mut out[..len];
    f[..C::DATA].fill(0);
    f[C::SOF] = SOF;
    put(f, C::LENGTH, &(len as u16).to_le_bytes());
    put(f, C::SEQ, &seq.to_le_bytes());
    put(f, C::CMD_ID, &cmd_id.to_le_bytes());
    f[C::CMD_TYPE] = match kind {
        FrameKind::Request => 0,
        FrameKind::Ack => 1,
    };
    f[C::SENDER_TYPE] = sender_type;
    let c16 = CRC16.checksum(&f[..C::CRC16.start]);
    put(f, C::CRC16, &c16.to_le_bytes());
    let c32 = if data.is_empty() { 0 } else { CRC32.checksum(data) };
    put(f, C::CRC32, &c32.to_le_bytes());
    f[C::DATA..].copy_from_slice(data);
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
        if self.b.len() < field::kv::VALUE {
            self.left = 0;
            return Some(Err(WireError::BadPayload));
        }
        let k = u16_at(self.b, field::kv::KEY);
        let l = usize::from(u16_at(self.b, field::kv::LEN));
        let end = field::kv::VALUE + l;
        if self.b.len() < end {
            self.left = 0;
            return Some(Err(WireError::BadPayload));
        }
        let v = &self.b[field::kv::VALUE..end];
        self.b = &self.b[end..];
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
    if data.len() < L::ENTRIES {
        return Err(WireError::BadPayload);
    }
    Ok(KeyValues::new(&data[L::ENTRIES..], u16_at(data, L::COUNT)))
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
    if data.len() < L::ENTRIES {
        return Err(WireError::BadPayload);
    }
    let n = usize::from(u16_at(data, L::COUNT));
    if data.len() < L::ENTRIES + 2 * n {
        return Err(WireError::BadPayload);
    }
    Ok((0..n).map(|i| L::ENTRIES + 2 * i).map(|o| u16_at(data, o..o + 2)).collect())
}

/// An inquiry acknowledgement: return code, then (at the unaligned offset 1) the count and
/// the entries.
///
/// # Errors
/// [`WireError::BadPayload`] for a payload shorter than 3 bytes.
pub fn inquire_ack_entries(data: &[u8]) -> Result<(u8, KeyValues<'_>), WireError> {
    if data.len() < A::ENTRIES {
        return Err(WireError::BadPayload);
    }
    Ok((data[A::RET_CODE], KeyValues::new(&data[A::ENTRIES..], u16_at(data, A::COUNT_OR_KEY))))
}

/// A configuration acknowledgement: return code and the key it refused.
///
/// # Errors
/// [`WireError::BadPayload`] for a payload shorter than 3 bytes.
pub fn configure_ack(data: &[u8]) -> Result<(u8, u16), WireError> {
    if data.len() < A::COUNT_OR_KEY.end {
        return Err(WireError::BadPayload);
    }
    Ok((data[A::RET_CODE], u16_at(data, A::COUNT_OR_KEY)))
}

/// A stream destination value (keys 0x0005-0x0007): IP, host port, sensor port.
pub fn host_ipcfg(ip: std::net::Ipv4Addr, host_port: u16, sensor_port: u16) -> [u8; 8] {
    use field::ipcfg as I;
    let mut v = [0u8; I::LEN];
    put(&mut v, I::IP, &ip.octets());
    put(&mut v, I::HOST_PORT, &host_port.to_le_bytes());
    put(&mut v, I::SENSOR_PORT, &sensor_port.to_le_bytes());
    v
}

/// Reads a stream destination value.
pub fn parse_host_ipcfg(v: &[u8]) -> Option<(std::net::Ipv4Addr, u16, u16)> {
    use field::ipcfg as I;
    if v.len() != I::LEN {
        return None;
    }
    let ip: [u8; 4] = v[I::IP].try_into().ok()?;
    Some((ip.into(), u16_at(v, I::HOST_PORT), u16_at(v, I::SENSOR_PORT)))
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
        if data.len() < D::LEN {
            return Err(WireError::BadPayload);
        }
        let sn = &data[D::SERIAL];
        let end = sn.iter().position(|&c| c == 0).unwrap_or(sn.len());
        let ip: [u8; 4] = data[D::IP].try_into().map_err(|_| WireError::BadPayload)?;
        Ok(Discovery {
            ret_code: data[D::RET_CODE],
            dev_type: data[D::DEV_TYPE],
            serial: String::from_utf8_lossy(&sn[..end]).into_owned(),
            ip: ip.into(),
            cmd_port: u16_at(data, D::CMD_PORT),
        })
    }

    /// The payload.
    pub fn encode(&self) -> [u8; 24] {
        let mut d = [0u8; D::LEN];
        d[D::RET_CODE] = self.ret_code;
        d[D::DEV_TYPE] = self.dev_type;
        let sn = self.serial.as_bytes();
        let n = sn.len().min(D::SERIAL.len());
        d[D::SERIAL][..n].copy_from_slice(&sn[..n]);
        put(&mut d, D::IP, &self.ip.octets());
        put(&mut d, D::CMD_PORT, &self.cmd_port.to_le_bytes());
        d
    }
}
