//! C ABI of p2m: the whole point-to-motion tick behind four functions.
//!
//! The header is `include/p2m.h` (hand-written, committed). Every `#[repr(C)]` type here
//! has its size and the pipeline its size and alignment asserted at compile time against
//! the numbers the header states, and the C test program asserts the same numbers on its
//! side, so the two cannot drift apart silently.
//!
//! The state lives in caller-provided memory (`p2m_pipeline`, sized and aligned by the
//! header); nothing allocates. Functions check their pointers and return a negative code
//! instead of trusting them.

#![no_std]
// FFI needs raw pointers; every unsafe block states what it relies on.
#![allow(unsafe_code)]

use core::mem::{align_of, size_of};

use p2m_core::geometry::GeometryConfig;
use p2m_core::{BlockMatcher, Mount, Pipeline, PointBatch, Pose, Quat, VehicleState};

type P = Pipeline<BlockMatcher>;

/// `P2M_PIPELINE_SIZE` in the header.
pub const PIPELINE_SIZE: usize = 1_572_864;
/// `P2M_PIPELINE_ALIGN` in the header.
pub const PIPELINE_ALIGN: usize = 16;
/// `P2M_MAX_BATCHES` in the header.
pub const MAX_BATCHES: usize = 64;

const _: () = {
    assert!(size_of::<P>() <= PIPELINE_SIZE, "grow P2M_PIPELINE_SIZE in p2m.h");
    assert!(align_of::<P>() <= PIPELINE_ALIGN, "raise P2M_PIPELINE_ALIGN in p2m.h");
    assert!(size_of::<P2mBatch>() == 40 + 2 * size_of::<usize>());
    assert!(size_of::<P2mState>() == 48);
    assert!(size_of::<P2mCommand>() == 16);
};

/// Caller-provided storage for one pipeline.
#[repr(C, align(16))]
pub struct P2mPipeline {
    opaque: [u8; PIPELINE_SIZE],
}

/// A batch of sensor-frame points with the vehicle pose at its capture.
#[repr(C)]
pub struct P2mBatch {
    /// Capture time, microseconds.
    pub time_us: i64,
    /// World position, m.
    pub position_m: [f32; 3],
    /// Body-to-world quaternion w, x, y, z.
    pub attitude_wxyz: [f32; 4],
    /// `3 * n_points` floats: x, y, z per point, sensor frame, m.
    pub points_xyz: *const f32,
    /// Points in the batch.
    pub n_points: u32,
}

/// The vehicle state.
#[repr(C)]
pub struct P2mState {
    /// When the estimate is valid, microseconds.
    pub time_us: i64,
    /// World position, m.
    pub position_m: [f32; 3],
    /// Velocity, m/s.
    pub velocity_m_s: [f32; 3],
    /// Body-to-world quaternion w, x, y, z.
    pub attitude_wxyz: [f32; 4],
}

/// A tick's command.
#[repr(C)]
pub struct P2mCommand {
    /// World-frame acceleration, gravity excluded, m/s^2.
    pub accel_m_s2: [f32; 3],
    /// `P2M_FLAG_*` bits.
    pub flags: u32,
}

/// The pointers must be valid.
pub const ERR_NULL: i32 = -1;
/// The pipeline storage is not aligned to `P2M_PIPELINE_ALIGN`.
pub const ERR_ALIGN: i32 = -2;
/// The window length is out of range.
pub const ERR_CONFIG: i32 = -3;
/// The model file was refused.
pub const ERR_MODEL: i32 = -4;
/// More than `P2M_MAX_BATCHES` batches in one tick.
pub const ERR_BATCHES: i32 = -5;
/// The pipeline was not initialised.
pub const ERR_UNINIT: i32 = -6;

const MAGIC_READY: u64 = 0x5032_4d5f_5245_4144; // "P2M_READ"

/// The storage: the pipeline and a marker saying it was initialised.
#[repr(C)]
struct Slot {
    ready: u64,
    pipeline: P,
}

const _: () = assert!(size_of::<Slot>() <= PIPELINE_SIZE && align_of::<Slot>() <= PIPELINE_ALIGN);

#[cfg(not(test))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    // The core does not panic once built; this exists because a no_std library must name one.
    loop {}
}

/// The prebuilt `core` of hosted targets is compiled for unwinding and names this symbol;
/// with `panic = "abort"` nothing ever unwinds, so it is never called. Bare-metal targets
/// (built with `-Zbuild-std=core`, abort by default) do not need it.
#[cfg(all(not(test), target_os = "linux"))]
#[no_mangle]
pub extern "C" fn rust_eh_personality() {}

/// `sizeof(p2m_pipeline)` as Rust sees it.
#[no_mangle]
pub extern "C" fn p2m_pipeline_size() -> usize {
    size_of::<P2mPipeline>()
}

/// `_Alignof(p2m_pipeline)` as Rust sees it.
#[no_mangle]
pub extern "C" fn p2m_pipeline_align() -> usize {
    align_of::<P2mPipeline>()
}

fn slot_ptr(p: *mut P2mPipeline) -> Result<*mut Slot, i32> {
    if p.is_null() {
        return Err(ERR_NULL);
    }
    if !(p as usize).is_multiple_of(PIPELINE_ALIGN) {
        return Err(ERR_ALIGN);
    }
    Ok(p.cast::<Slot>())
}

/// Builds a pipeline in `p` from a core policy model file; 0 on success, else `P2M_ERR_*`.
///
/// # Safety
/// `p` must point to a writable `p2m_pipeline`; `model` to `model_len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn p2m_pipeline_init(
    p: *mut P2mPipeline,
    model: *const u8,
    model_len: usize,
    window_ms: u32,
) -> i32 {
    let s = match slot_ptr(p) {
        Ok(s) => s,
        Err(e) => return e,
    };
    if model.is_null() {
        return ERR_NULL;
    }
    // SAFETY: `s` is non-null, aligned and points to PIPELINE_SIZE writable bytes (the
    // caller's contract; the header sizes the storage), which holds a `Slot` (asserted).
    unsafe {
        core::ptr::addr_of_mut!((*s).ready).write(0);
        core::ptr::addr_of_mut!((*s).pipeline).write(Pipeline::blank(BlockMatcher::new()));
    }
    // SAFETY: the caller guarantees `model_len` readable bytes at `model`.
    let bytes = unsafe { core::slice::from_raw_parts(model, model_len) };
    // SAFETY: initialised just above.
    let slot = unsafe { &mut *s };
    let cfg = GeometryConfig { window_ms, mount: Mount::IDENTITY };
    match slot.pipeline.configure(&cfg, bytes) {
        Ok(()) => {
            slot.ready = MAGIC_READY;
            0
        }
        Err(p2m_core::PipelineError::Geometry(_)) => ERR_CONFIG,
        Err(_) => ERR_MODEL,
    }
}

/// Runs one tick; writes the command to `out`. 0 on success, else `P2M_ERR_*` (then `out`
/// holds zero acceleration and no flags).
///
/// # Safety
/// `p` must have been initialised by `p2m_pipeline_init`; `batches` must point to
/// `n_batches` batches whose `points_xyz` hold `3 * n_points` floats; `state`, `goal_m` (3
/// floats) and `out` must be valid.
#[no_mangle]
pub unsafe extern "C" fn p2m_pipeline_tick(
    p: *mut P2mPipeline,
    now_us: i64,
    batches: *const P2mBatch,
    n_batches: usize,
    state: *const P2mState,
    goal_m: *const f32,
    out: *mut P2mCommand,
) -> i32 {
    if out.is_null() {
        return ERR_NULL;
    }
    // SAFETY: `out` is non-null and the caller guarantees it is writable.
    unsafe { out.write(P2mCommand { accel_m_s2: [0.0; 3], flags: 0 }) };
    let s = match slot_ptr(p) {
        Ok(s) => s,
        Err(e) => return e,
    };
    if state.is_null() || goal_m.is_null() || (batches.is_null() && n_batches > 0) {
        return ERR_NULL;
    }
    if n_batches > MAX_BATCHES {
        return ERR_BATCHES;
    }
    // SAFETY: aligned, non-null storage of a `Slot`; `ready` is read before trusting the rest.
    let slot = unsafe { &mut *s };
    if slot.ready != MAGIC_READY {
        return ERR_UNINIT;
    }
    let mut list = [PointBatch { time_us: 0, pose: Pose::IDENTITY, points: &[] }; MAX_BATCHES];
    for (i, item) in list.iter_mut().enumerate().take(n_batches) {
        // SAFETY: `batches` holds `n_batches` batches (caller's contract).
        let b = unsafe { &*batches.add(i) };
        let pts: &[[f32; 3]] = if b.points_xyz.is_null() || b.n_points == 0 {
            &[]
        } else {
            // SAFETY: `points_xyz` holds `3 * n_points` floats; [f32; 3] has f32's alignment.
            unsafe {
                core::slice::from_raw_parts(b.points_xyz.cast::<[f32; 3]>(), b.n_points as usize)
            }
        };
        *item = PointBatch {
            time_us: b.time_us,
            pose: Pose { position_m: b.position_m, attitude: Quat::from_wxyz(b.attitude_wxyz) },
            points: pts,
        };
    }
    // SAFETY: valid pointers (caller's contract).
    let (st, goal) = unsafe { (&*state, *(goal_m.cast::<[f32; 3]>())) };
    let vs = VehicleState {
        time_us: st.time_us,
        position_m: st.position_m,
        velocity_m_s: st.velocity_m_s,
        attitude: Quat::from_wxyz(st.attitude_wxyz),
    };
    let c = slot.pipeline.tick(now_us, &list[..n_batches], &vs, goal);
    let flags = c.status.flags();
    // SAFETY: checked non-null above.
    unsafe { out.write(P2mCommand { accel_m_s2: c.accel_m_s2, flags }) };
    0
}
