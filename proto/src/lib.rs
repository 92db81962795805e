//! p2m's wire protocols, the parts of the flight runtime that face other machines:
//!
//! * [`livox`]: the Livox Mid-360 without the vendor SDK, its SDK2 wire formats
//!   ([`livox::wire`]: parsers and writers, CRCs) and the host side ([`livox::client`]:
//!   bring-up over the control port and the receiver threads);
//! * [`px4`]: the PX4 link over MAVLink (state in; acceleration setpoints, heartbeats,
//!   obstacle distances and failsafe texts out) with every ENU/NED conversion;
//! * [`clock`]: the map from a remote clock (device time, `time_boot_ms`) onto the runtime's
//!   monotonic clock.
//!
//! The flight runtime (`p2m fly`), the SITL's emulated peers and the fuzz targets all use
//! these same sources. Every input is untrusted: a malformed datagram or message is a typed
//! error, counted and logged by the caller, never a panic.

pub mod clock;
pub mod livox;
pub mod px4;
