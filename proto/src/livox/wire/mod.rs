//! The Mid-360's wire formats, as views over bytes checked once (smoltcp style): the data
//! packets (points, IMU) and the control frames (discovery, configuration, inquiry, push),
//! with builders for what the host and the emulated sensor send.
//!
//! Every offset, size and code is from ../shared/spec/livox-mid360.md (sections 2-5), each
//! named once in [`field`]. All fields are little-endian and read byte-wise (the control
//! payloads are not aligned).

use core::fmt;

use crc::{Crc, CRC_16_IBM_3740, CRC_32_ISO_HDLC};

/// The control header's CRC (CRC-16/CCITT-FALSE, over bytes 0..18).
pub const CRC16: Crc<u16> = Crc::<u16>::new(&CRC_16_IBM_3740);
/// The control payload's and the data packet's CRC (zlib's CRC-32).
pub const CRC32: Crc<u32> = Crc::<u32>::new(&CRC_32_ISO_HDLC);

/// Data packet header length.
pub const DATA_HEADER_LEN: usize = field::data::SAMPLES;
/// Points per point packet (all three point types).
pub const POINTS_PER_PACKET: usize = 96;
/// Control frame header length.
pub const CONTROL_HEADER_LEN: usize = field::control::DATA;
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

/// Byte positions of every field, from ../shared/spec/livox-mid360.md; the parsers and the
/// writers both read them from here (smoltcp's `mod field`).
pub mod field {
    /// A multi-byte field: its byte range.
    pub type Field = core::ops::Range<usize>;

    /// The data packet header (spec 2.1), then the samples from [`data::SAMPLES`].
    pub mod data {
        use super::Field;
        /// u8, 0.
        pub const VERSION: usize = 0;
        /// u16: the whole packet's length.
        pub const LENGTH: Field = 1..3;
        /// u16: last sample time minus the first, 0.1 us.
        pub const TIME_INTERVAL: Field = 3..5;
        /// u16: samples in the packet.
        pub const DOT_NUM: Field = 5..7;
        /// u16: the packet counter.
        pub const UDP_CNT: Field = 7..9;
        /// u8: the frame counter.
        pub const FRAME_CNT: usize = 9;
        /// u8: the sample type.
        pub const DATA_TYPE: usize = 10;
        /// u8: the time source.
        pub const TIME_TYPE: usize = 11;
        /// u32: CRC-32 of everything from [`TIMESTAMP`] to the end (0: absent).
        pub const CRC32: Field = 24..28;
        /// u64: time of the first sample, ns.
        pub const TIMESTAMP: Field = 28..36;
        /// The first sample.
        pub const SAMPLES: usize = 36;
    }

    /// A Cartesian-high point (14 bytes): i32 mm.
    pub mod cartesian_high {
        use super::Field;
        /// x, y, z.
        pub const XYZ: [Field; 3] = [0..4, 4..8, 8..12];
        /// u8.
        pub const REFLECTIVITY: usize = 12;
    }

    /// A Cartesian-low point (8 bytes): i16 10 mm.
    pub mod cartesian_low {
        use super::Field;
        /// x, y, z.
        pub const XYZ: [Field; 3] = [0..2, 2..4, 4..6];
        /// u8.
        pub const REFLECTIVITY: usize = 6;
    }

    /// A spherical point (10 bytes).
    pub mod spherical {
        use super::Field;
        /// u32 range, mm.
        pub const DEPTH: Field = 0..4;
        /// u16 zenith, 0.01 deg.
        pub const THETA: Field = 4..6;
        /// u16 azimuth, 0.01 deg.
        pub const PHI: Field = 6..8;
        /// u8.
        pub const REFLECTIVITY: usize = 8;
    }

    /// An IMU sample (24 bytes): f32 rad/s and g.
    pub mod imu {
        use super::Field;
        /// Angular rate x, y, z.
        pub const GYRO: [Field; 3] = [0..4, 4..8, 8..12];
        /// Acceleration x, y, z, g.
        pub const ACC: [Field; 3] = [12..16, 16..20, 20..24];
    }

    /// The control frame header (spec 5.1), then the payload from [`control::DATA`].
    pub mod control {
        use super::Field;
        /// u8 0xAA.
        pub const SOF: usize = 0;
        /// u8 0.
        pub const VERSION: usize = 1;
        /// u16: the whole frame's length.
        pub const LENGTH: Field = 2..4;
        /// u32: the sequence number.
        pub const SEQ: Field = 4..8;
        /// u16: the command id.
        pub const CMD_ID: Field = 8..10;
        /// u8: 0 request, 1 acknowledgement.
        pub const CMD_TYPE: usize = 10;
        /// u8: 0 host, 1 sensor.
        pub const SENDER_TYPE: usize = 11;
        /// u16: CRC-16 of the header before it.
        pub const CRC16: Field = 18..20;
        /// u32: CRC-32 of the payload (0 with none).
        pub const CRC32: Field = 20..24;
        /// The payload.
        pub const DATA: usize = 24;
    }

    /// A key-value entry (spec 5.4): key, value length, the value.
    pub mod kv {
        use super::Field;
        /// u16.
        pub const KEY: Field = 0..2;
        /// u16.
        pub const LEN: Field = 2..4;
        /// The value.
        pub const VALUE: usize = 4;
    }

    /// A key list's header (configuration, push, inquiry payloads): u16 count, 2 reserved.
    pub mod list {
        use super::Field;
        /// u16.
        pub const COUNT: Field = 0..2;
        /// The entries.
        pub const ENTRIES: usize = 4;
    }

    /// An inquiry or configuration acknowledgement: return code, then an unaligned u16.
    pub mod ack {
        use super::Field;
        /// u8, 0 = OK.
        pub const RET_CODE: usize = 0;
        /// u16: the count (inquiry) or the refused key (configuration).
        pub const COUNT_OR_KEY: Field = 1..3;
        /// The inquiry's entries.
        pub const ENTRIES: usize = 3;
    }

    /// A stream destination value (keys 0x0005-0x0007).
    pub mod ipcfg {
        use super::Field;
        /// The IPv4 address.
        pub const IP: Field = 0..4;
        /// u16.
        pub const HOST_PORT: Field = 4..6;
        /// u16.
        pub const SENSOR_PORT: Field = 6..8;
        /// The value's length.
        pub const LEN: usize = 8;
    }

    /// The discovery answer's payload.
    pub mod discovery {
        use super::Field;
        /// u8.
        pub const RET_CODE: usize = 0;
        /// u8.
        pub const DEV_TYPE: usize = 1;
        /// 16 ASCII bytes, NUL-padded.
        pub const SERIAL: Field = 2..18;
        /// The IPv4 address.
        pub const IP: Field = 18..22;
        /// u16.
        pub const CMD_PORT: Field = 22..24;
        /// The payload's length.
        pub const LEN: usize = 24;
    }
}

use field::Field;

fn u16_at(b: &[u8], f: Field) -> u16 {
    u16::from_le_bytes([b[f.start], b[f.start + 1]])
}

fn u32_at(b: &[u8], f: Field) -> u32 {
    u32::from_le_bytes([b[f.start], b[f.start + 1], b[f.start + 2], b[f.start + 3]])
}

fn i32_at(b: &[u8], f: Field) -> i32 {
    u32_at(b, f) as i32
}

fn f32_at(b: &[u8], f: Field) -> f32 {
    f32::from_bits(u32_at(b, f))
}

fn put(b: &mut [u8], f: Field, v: &[u8]) {
    b[f].copy_from_slice(v);
}

mod control;
mod data;

pub use control::*;
pub use data::*;

#[cfg(test)]
mod tests;
