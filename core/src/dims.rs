//! Every size and constant of the geometry stages, named once.
//!
//! Values come from `p2m-reference.md` sections 2-4. Relations between sizes are checked at
//! compile time at the bottom of this file, so a change that breaks one fails the build.

/// LiDAR truncation range `d_max`, metres. Empty partitions read this distance.
pub const D_MAX_M: f32 = 10.0;
/// `d_max` squared, for range checks on squared distances (f64: see `raycast`).
pub const D_MAX2_M2: f64 = (D_MAX_M as f64) * (D_MAX_M as f64);

/// Fine grid partitions along azimuth (the 360 degree axis).
pub const FINE_W: usize = 108;
/// Fine grid partitions along elevation.
pub const FINE_H: usize = 18;
/// Fine grid cells; flat id = `h * FINE_H + v` (azimuth-major, as the reference).
pub const FINE_LEN: usize = FINE_W * FINE_H;

/// Min-pool factor from the fine grid to the distance map, per axis.
pub const POOL: usize = 3;
/// Distance map width (azimuth).
pub const MAP_W: usize = FINE_W / POOL;
/// Distance map height (elevation).
pub const MAP_H: usize = FINE_H / POOL;

/// Flow frame width (azimuth), after the bilinear resize.
pub const FRAME_W: usize = 96;
/// Flow frame height (elevation).
pub const FRAME_H: usize = 16;
/// Flow frame pixels.
pub const FRAME_LEN: usize = FRAME_W * FRAME_H;

/// Lower edge of the vertical field of view, degrees (exclusive).
pub const FOV_EL_MIN_DEG: f64 = -7.0;
/// Upper edge of the vertical field of view, degrees (exclusive).
pub const FOV_EL_MAX_DEG: f64 = 52.0;
/// Azimuth bins per quadrant: 90 degrees is a whole number of bins, which the exact
/// azimuth binning relies on.
pub const QUAD_BINS: usize = FINE_W / 4;

/// Height filter half-band `b`, metres: a partition's nearest hit counts only if its height
/// relative to the drone lies in `[-b, 2b]`.
pub const HEIGHT_BAND_M: f32 = 1.0;
/// Lower edge of the height filter, relative to the drone, metres (inclusive).
pub const HEIGHT_LO_M: f32 = -HEIGHT_BAND_M;
/// Upper edge of the height filter, relative to the drone, metres (inclusive).
pub const HEIGHT_HI_M: f32 = 2.0 * HEIGHT_BAND_M;

/// Grey value of a touching obstacle in a flow frame (`(d_max - d)/d_max * GREY_SCALE`).
pub const GREY_SCALE: f32 = 255.0;

/// Ticks between the two frame stacks fed to the flow estimator (0.5 s at 50 Hz).
pub const FLOW_GAP: usize = 25;
/// Frames per stack (stacked as channels).
pub const STACK: usize = 3;
/// Frame queue length `flow_gap + 3`.
pub const FRAME_QUEUE_LEN: usize = FLOW_GAP + STACK;
/// Flows averaged by the flow stage.
pub const FLOW_AVG_LEN: usize = 5;
/// Divisor of the elevation-axis flow channel (channel 0 of the point flow).
pub const FLOW_SCALE_EL: f32 = 3.6;
/// Divisor of the azimuth-axis flow channel (channel 1 of the point flow).
pub const FLOW_SCALE_AZ: f32 = 0.6;
/// Divisor of the range-change channel (channel 2 of the point flow), m over the pair: a
/// point nearing at 5 m/s reads -1 (beyond the paper; see `crate::rangeflow`).
pub const FLOW_SCALE_RANGE_M: f32 = 2.5;
/// Channels of the flow stage's output: elevation and azimuth (the paper's), then range
/// change (zero from an estimator that does not estimate it).
pub const FLOW_CHANNELS: usize = 3;

/// Nominal control rate, Hz. The core reads no clock; this only sizes the window.
pub const TICK_HZ: u32 = 50;
/// Nominal tick period, microseconds.
pub const TICK_US: i64 = 1_000_000 / TICK_HZ as i64;
/// Window slots: one per tick inside the point window, plus the tick being built.
pub const WINDOW_SLOTS: usize = 8;
/// Default point window `W`, milliseconds.
pub const DEFAULT_WINDOW_MS: u32 = 100;
/// Longest configurable point window, milliseconds: every tick of it fits a slot at the
/// nominal rate, with one slot spare for jitter.
pub const MAX_WINDOW_MS: u32 = ((WINDOW_SLOTS as i64 - 2) * TICK_US / 1000) as u32;

/// Quantum of stored hit offsets, metres (the Mid-360's own Cartesian-high resolution).
pub const HIT_QUANTUM_M: f32 = 0.001;
/// Coordinates beyond this magnitude, metres, are treated as garbage ("absurd").
pub const ABSURD_COORD_M: f32 = 1000.0;

const _: () = {
    assert!(
        FINE_W.is_multiple_of(POOL) && FINE_H.is_multiple_of(POOL),
        "pool factor must divide the fine grid"
    );
    assert!(MAP_W == 36 && MAP_H == 6, "policy input is 36 x 6");
    assert!(FINE_W.is_multiple_of(4), "azimuth binning works per quadrant");
    assert!(FINE_LEN <= u16::MAX as usize, "cell ids are stored as u16");
    assert!(FRAME_QUEUE_LEN == 28, "reference queue length");
    assert!(FLOW_GAP >= STACK, "the two stacks must not overlap");
    // Stored hits are within d_max of their anchor; they must fit an i16 of quanta.
    assert!((D_MAX_M / HIT_QUANTUM_M) < i16::MAX as f32);
    assert!(MAX_WINDOW_MS >= DEFAULT_WINDOW_MS);
    assert!(FRAME_W <= 255 && FRAME_H <= 255);
};
