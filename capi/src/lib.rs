//! C ABI of p2m: the whole point-to-motion tick behind a few functions, in two forms:
//! `p2m_pipeline_*` with block matching as the flow stage, and `p2m_pipeline_int8_*` with
//! the int8 flow network (its kernels chosen for the CPU when it loads), which also serves
//! a range-flow policy (4 x 36 x 6) behind the range-flow network, and `p2m_pipeline_assoc_*`
//! with motion by association ([`p2m_core::assoc`]: no flow model, all three flow channels
//! from the fine grids and the drone's positions), for either layout.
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

use p2m_core::assoc::Associator;
use p2m_core::geometry::GeometryConfig;
use p2m_core::model::ModelView;
use p2m_core::qflow::QFlow;
use p2m_core::{
    BlockMatcher, FlowEstimator, Mount, Pipeline, PipelineError, PointBatch, Pose, Quat,
    VehicleState,
};

type P = Pipeline<BlockMatcher>;
type PInt8 = Pipeline<QFlow>;
type PAssoc = Pipeline<Associator>;

/// `P2M_PIPELINE_SIZE` in the header.
pub const PIPELINE_SIZE: usize = 1_572_864;
/// `P2M_PIPELINE_INT8_SIZE` in the header.
pub const PIPELINE_INT8_SIZE: usize = 2_097_152;
/// `P2M_PIPELINE_ASSOC_SIZE` in the header.
pub const PIPELINE_ASSOC_SIZE: usize = 2_097_152;
/// `P2M_PIPELINE_ALIGN` in the header.
pub const PIPELINE_ALIGN: usize = 16;
/// `P2M_MAX_BATCHES` in the header.
pub const MAX_BATCHES: usize = 64;

const _: () = {
    assert!(size_of::<P>() <= PIPELINE_SIZE, "grow P2M_PIPELINE_SIZE in p2m.h");
    assert!(align_of::<P>() <= PIPELINE_ALIGN, "raise P2M_PIPELINE_ALIGN in p2m.h");
    assert!(size_of::<PInt8>() <= PIPELINE_INT8_SIZE, "grow P2M_PIPELINE_INT8_SIZE in p2m.h");
    assert!(align_of::<PInt8>() <= PIPELINE_ALIGN, "raise P2M_PIPELINE_ALIGN in p2m.h");
    assert!(size_of::<PAssoc>() <= PIPELINE_ASSOC_SIZE, "grow P2M_PIPELINE_ASSOC_SIZE in p2m.h");
    assert!(align_of::<PAssoc>() <= PIPELINE_ALIGN, "raise P2M_PIPELINE_ALIGN in p2m.h");
    assert!(size_of::<P2mBatch>() == 40 + 2 * size_of::<usize>());
    assert!(size_of::<P2mState>() == 48);
    assert!(size_of::<P2mCommand>() == 16);
};

/// Caller-provided storage for one pipeline.
#[repr(C, align(16))]
pub struct P2mPipeline {
    opaque: [u8; PIPELINE_SIZE],
}

/// Caller-provided storage for one pipeline with the int8 flow network.
#[repr(C, align(16))]
pub struct P2mPipelineInt8 {
    opaque: [u8; PIPELINE_INT8_SIZE],
}

/// Caller-provided storage for one pipeline with motion by association.
#[repr(C, align(16))]
pub struct P2mPipelineAssoc {
    opaque: [u8; PIPELINE_ASSOC_SIZE],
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
/// The window length is out of range, `p2m_pipeline_assoc_init_motion`'s `motion` is
/// none of `P2M_MOTION_*`, or `p2m_pipeline_assoc_init_named`'s name is no flow stage.
pub const ERR_CONFIG: i32 = -3;
/// The model file was refused.
pub const ERR_MODEL: i32 = -4;
/// More than `P2M_MAX_BATCHES` batches in one tick.
pub const ERR_BATCHES: i32 = -5;
/// The pipeline was not initialised.
pub const ERR_UNINIT: i32 = -6;
/// The policy reads the range-flow observation (4 x 36 x 6), which the flow stage cannot
/// give (block matching, or a flow network without the range channel).
pub const ERR_LAYOUT: i32 = -7;
/// The flow model file was refused.
pub const ERR_FLOW_MODEL: i32 = -8;

/// Marks an initialised slot, one value per storage type: an initialised `p2m_pipeline`
/// passed as a `p2m_pipeline_int8` (or the other way) reads as uninitialised, not as a
/// slot of the wrong size.
trait Ready: FlowEstimator {
    const READY: u64;
}

impl Ready for BlockMatcher {
    const READY: u64 = 0x5032_4d5f_5245_4144; // "P2M_READ"
}

impl Ready for QFlow {
    const READY: u64 = 0x5032_4d5f_4938_5244; // "P2M_I8RD"
}

impl Ready for Associator {
    const READY: u64 = 0x5032_4d5f_4153_5244; // "P2M_ASRD"
}

/// The storage: the pipeline and a marker saying it was initialised.
#[repr(C)]
struct Slot<E: FlowEstimator> {
    ready: u64,
    pipeline: Pipeline<E>,
}

const _: () = {
    assert!(size_of::<Slot<BlockMatcher>>() <= PIPELINE_SIZE);
    assert!(size_of::<Slot<QFlow>>() <= PIPELINE_INT8_SIZE);
    assert!(size_of::<Slot<Associator>>() <= PIPELINE_ASSOC_SIZE);
    assert!(align_of::<Slot<BlockMatcher>>() <= PIPELINE_ALIGN);
    assert!(align_of::<Slot<QFlow>>() <= PIPELINE_ALIGN);
    assert!(align_of::<Slot<Associator>>() <= PIPELINE_ALIGN);
};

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

/// The slot in caller storage `p` (of some `P2mPipeline*` type), checked for null and
/// alignment.
fn slot_ptr<T, E: FlowEstimator>(p: *mut T) -> Result<*mut Slot<E>, i32> {
    if p.is_null() {
        return Err(ERR_NULL);
    }
    if !(p as usize).is_multiple_of(PIPELINE_ALIGN) {
        return Err(ERR_ALIGN);
    }
    Ok(p.cast::<Slot<E>>())
}

/// The pipeline error as a `P2M_ERR_*` code.
fn code(e: PipelineError) -> i32 {
    match e {
        PipelineError::Geometry(_) => ERR_CONFIG,
        PipelineError::NoRangeChange => ERR_LAYOUT,
        _ => ERR_MODEL,
    }
}

/// Builds `blank` in the slot, lets `prepare` fill its estimator, then configures it with the
/// policy model file `model`.
///
/// # Safety
/// `s` is non-null, aligned and points to enough writable bytes for a `Slot<E>`; `model`
/// points to `model_len` readable bytes (or is null).
unsafe fn init_in<E: Ready>(
    s: *mut Slot<E>,
    blank: Pipeline<E>,
    prepare: impl FnOnce(&mut Pipeline<E>) -> Result<(), i32>,
    model: *const u8,
    model_len: usize,
    window_ms: u32,
) -> i32 {
    if model.is_null() {
        return ERR_NULL;
    }
    // SAFETY: the caller's contract on `s`.
    unsafe {
        core::ptr::addr_of_mut!((*s).ready).write(0);
        core::ptr::addr_of_mut!((*s).pipeline).write(blank);
    }
    // SAFETY: the caller guarantees `model_len` readable bytes at `model`.
    let bytes = unsafe { core::slice::from_raw_parts(model, model_len) };
    // SAFETY: initialised just above.
    let slot = unsafe { &mut *s };
    if let Err(e) = prepare(&mut slot.pipeline) {
        return e;
    }
    let cfg = GeometryConfig { window_ms, mount: Mount::IDENTITY };
    match slot.pipeline.configure(&cfg, bytes) {
        Ok(()) => {
            slot.ready = E::READY;
            0
        }
        Err(e) => code(e),
    }
}

/// Builds `blank`, whose estimator needs no model, in caller storage `p` (of some
/// `P2mPipeline*` type) and configures it with the policy model file `model`.
///
/// # Safety
/// `p` points to writable storage of a `Slot<E>` (or is null); `model` to `model_len`
/// readable bytes (or is null).
unsafe fn init_at<T, E: Ready>(
    p: *mut T,
    blank: Pipeline<E>,
    model: *const u8,
    model_len: usize,
    window_ms: u32,
) -> i32 {
    match slot_ptr::<T, E>(p) {
        // SAFETY: non-null and aligned (checked), writable storage of a `Slot<E>` (the
        // caller's contract, as is `model`).
        Ok(s) => unsafe { init_in(s, blank, |_| Ok(()), model, model_len, window_ms) },
        Err(e) => e,
    }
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
    // SAFETY: the caller's contract, and a `p2m_pipeline` holds a `Slot<BlockMatcher>`.
    unsafe { init_at(p, Pipeline::blank(BlockMatcher::new()), model, model_len, window_ms) }
}

/// Tells the library that the CPU has the aarch64 dot-product instructions, so that a
/// `p2m_pipeline_int8` built afterwards runs the `neon-dotprod` kernels
/// ([`p2m_core::qflow::declare_dotprod`]); nothing on other targets.
///
/// # Safety
/// The CPU has FEAT_DotProd.
#[no_mangle]
pub unsafe extern "C" fn p2m_declare_dotprod() {
    // SAFETY: the caller's promise, passed on.
    unsafe { p2m_core::qflow::declare_dotprod() }
}

/// `sizeof(p2m_pipeline_int8)` as Rust sees it.
#[no_mangle]
pub extern "C" fn p2m_pipeline_int8_size() -> usize {
    size_of::<P2mPipelineInt8>()
}

/// Builds a pipeline with the int8 flow network in `p`: the flow model file `flow` (the
/// paper's network or the range-flow one), then the policy model file `model`; 0 on
/// success, else `P2M_ERR_*` (`P2M_ERR_FLOW_MODEL` for a refused flow file,
/// `P2M_ERR_LAYOUT` for a range-flow policy behind the paper's network).
///
/// # Safety
/// `p` must point to a writable `p2m_pipeline_int8`; `model` and `flow` to `model_len` and
/// `flow_len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn p2m_pipeline_int8_init(
    p: *mut P2mPipelineInt8,
    model: *const u8,
    model_len: usize,
    flow: *const u8,
    flow_len: usize,
    window_ms: u32,
) -> i32 {
    let s = match slot_ptr::<_, QFlow>(p) {
        Ok(s) => s,
        Err(e) => return e,
    };
    if flow.is_null() {
        return ERR_NULL;
    }
    // SAFETY: the caller guarantees `flow_len` readable bytes at `flow`.
    let flow = unsafe { core::slice::from_raw_parts(flow, flow_len) };
    let load = |p: &mut PInt8| p.estimator_mut().load(flow).map_err(|_| ERR_FLOW_MODEL);
    // SAFETY: non-null and aligned, and a `p2m_pipeline_int8` holds a `Slot<QFlow>`
    // (asserted); the caller's contract on `model`.
    unsafe { init_in(s, Pipeline::blank(QFlow::ZERO), load, model, model_len, window_ms) }
}

/// `sizeof(p2m_pipeline_assoc)` as Rust sees it.
#[no_mangle]
pub extern "C" fn p2m_pipeline_assoc_size() -> usize {
    size_of::<P2mPipelineAssoc>()
}

/// Builds a pipeline with motion by association as its flow stage in `p`
/// ([`p2m_core::assoc::AssocConfig::DEFAULT`]: the nearest matches, 0.2 s between the
/// grids, the window, gate and median the shell flies; models/policy-nearest.p2mm's), then
/// configures it with the policy model file `model`,
/// paper layout or range-flow; 0 on success, else `P2M_ERR_*`. The shipped policy
/// (models/policy.p2mm) was trained on rigid bodies over 7 ticks: build its pipeline with
/// [`p2m_pipeline_assoc_init_named`] and `"association-rigid-7"`.
///
/// # Safety
/// `p` must point to a writable `p2m_pipeline_assoc`; `model` to `model_len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn p2m_pipeline_assoc_init(
    p: *mut P2mPipelineAssoc,
    model: *const u8,
    model_len: usize,
    window_ms: u32,
) -> i32 {
    // SAFETY: the caller's contract, and a `p2m_pipeline_assoc` holds a `Slot<Associator>`.
    unsafe { init_at(p, Pipeline::blank(Associator::DEFAULT), model, model_len, window_ms) }
}

/// `motion` of [`p2m_pipeline_assoc_init_motion`]: the nearest matches
/// ([`p2m_core::assoc::Motion::Nearest`], what [`p2m_pipeline_assoc_init`] builds).
pub const MOTION_NEAREST: u32 = 0;
/// Each compact surface moved as one body ([`p2m_core::assoc::Motion::Rigid`]).
pub const MOTION_RIGID: u32 = 1;

/// As [`p2m_pipeline_assoc_init`] with the way matches become motion named by `motion`
/// (`P2M_MOTION_*`, as `p2m bench --flow association` and `association-rigid`): with rigid
/// bodies a column or a walker sliding across the line of sight reads its motion where the
/// nearest matches read it near zero; models/policy-rigid10.p2mm flies on
/// `P2M_MOTION_RIGID`. The same storage and `p2m_pipeline_assoc_tick`;
/// `P2M_ERR_CONFIG` for another `motion` (checked after the pointers; like a bad
/// `window_ms`, it leaves the storage uninitialised). Both motions keep 10 ticks between
/// the grids; [`p2m_pipeline_assoc_init_named`] takes another interval.
///
/// # Safety
/// As [`p2m_pipeline_assoc_init`].
#[no_mangle]
pub unsafe extern "C" fn p2m_pipeline_assoc_init_motion(
    p: *mut P2mPipelineAssoc,
    model: *const u8,
    model_len: usize,
    window_ms: u32,
    motion: u32,
) -> i32 {
    use p2m_core::assoc::AssocConfig;
    let cfg = || match motion {
        MOTION_NEAREST => Ok(Some(AssocConfig::DEFAULT)),
        MOTION_RIGID => Ok(Some(AssocConfig::RIGID)),
        _ => Ok(None),
    };
    // SAFETY: the caller's contract.
    unsafe { init_assoc(p, model, model_len, window_ms, cfg) }
}

/// `P2M_MAX_FLOW_NAME` in the header: the most bytes of a flow stage's name, its NUL
/// included, that [`p2m_pipeline_assoc_init_named`] reads; a longer name is refused.
pub const MAX_FLOW_NAME: usize = 32;
const _: () = assert!("association-rigid-25".len() < MAX_FLOW_NAME, "every name fits");

/// As [`p2m_pipeline_assoc_init`] with the flow stage named by `flow`, a NUL-terminated
/// name of an association flow stage as `p2m bench --flow`, `p2m fly`'s `models.flow` and
/// the trainer take it ([`p2m_core::assoc::AssocConfig::named`]): `"association"` or
/// `"association-rigid"` (what `P2M_MOTION_NEAREST` and `P2M_MOTION_RIGID` build), either
/// with `-TICKS` for another interval between the grids (1 to 25 ticks, no leading zero):
/// `"association-rigid-7"`, the shipped policy's (models/policy.p2mm). The pointers are
/// checked first (`p`, then `flow`: NULL is `P2M_ERR_NULL`, then `model`); a name that is
/// none of these, or has no NUL in its first `P2M_MAX_FLOW_NAME` bytes, is
/// `P2M_ERR_CONFIG` and leaves the storage uninitialised.
///
/// # Safety
/// As [`p2m_pipeline_assoc_init`], and `flow`, if not NULL, points to a NUL-terminated
/// string or to at least `P2M_MAX_FLOW_NAME` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn p2m_pipeline_assoc_init_named(
    p: *mut P2mPipelineAssoc,
    model: *const u8,
    model_len: usize,
    window_ms: u32,
    flow: *const core::ffi::c_char,
) -> i32 {
    use p2m_core::assoc::AssocConfig;
    let cfg = || {
        if flow.is_null() {
            return Err(ERR_NULL);
        }
        let mut name = [0u8; MAX_FLOW_NAME];
        for (i, b) in name.iter_mut().enumerate() {
            // SAFETY: the caller's contract: every byte up to the NUL, and at most
            // `MAX_FLOW_NAME` of them, is readable; the loop stops at the NUL.
            *b = unsafe { flow.add(i).cast::<u8>().read() };
            if *b == 0 {
                break;
            }
        }
        Ok(core::ffi::CStr::from_bytes_until_nul(&name)
            .ok()
            .and_then(|n| n.to_str().ok())
            .and_then(AssocConfig::named))
    };
    // SAFETY: the caller's contract.
    unsafe { init_assoc(p, model, model_len, window_ms, cfg) }
}

const _: () = assert!(p2m_core::model::FLOW_STAGE_MAX < MAX_FLOW_NAME, "a declaration fits");

/// The flow stage the policy model file `model` declares it was trained behind
/// ([`p2m_core::model::ModelView::flow_stage`], `p2m model flow-stage`), NUL-terminated into
/// `out` (`P2M_MAX_FLOW_NAME` bytes): its length, 0 (and `out[0]` NUL) where the file
/// declares none, `P2M_ERR_NULL` for a NULL `model` or `out`, `P2M_ERR_MODEL` for a file
/// refused (damaged, not a policy, or a declaration that is not a name). An association
/// stage's name is what [`p2m_pipeline_assoc_init_named`] takes; `"network"` is an int8
/// flow network ([`p2m_pipeline_int8_init`]); `"block"` block matching
/// ([`p2m_pipeline_init`]); `"none"` (the ablations') has no pipeline in this ABI.
///
/// # Safety
/// `model` points to `model_len` readable bytes, `out` to `P2M_MAX_FLOW_NAME` writable ones.
#[no_mangle]
pub unsafe extern "C" fn p2m_model_flow_stage(
    model: *const u8,
    model_len: usize,
    out: *mut core::ffi::c_char,
) -> i32 {
    if model.is_null() || out.is_null() {
        return ERR_NULL;
    }
    // SAFETY: the caller's contract.
    let bytes = unsafe { core::slice::from_raw_parts(model, model_len) };
    // SAFETY: the caller's contract: `P2M_MAX_FLOW_NAME` writable bytes.
    let dst = unsafe { core::slice::from_raw_parts_mut(out.cast::<u8>(), MAX_FLOW_NAME) };
    dst[0] = 0;
    let policy = p2m_core::model::ModelKind::Policy.code();
    let view = ModelView::parse(bytes).ok().filter(|v| v.kind() == policy);
    match view.map(|v| v.flow_stage()) {
        None | Some(Err(_)) => ERR_MODEL,
        Some(Ok(stage)) => match stage {
            None => 0,
            Some(name) => {
                let n = name.len().min(MAX_FLOW_NAME - 1);
                dst[..n].copy_from_slice(&name.as_bytes()[..n]);
                dst[n] = 0;
                n as i32
            }
        },
    }
}

/// Builds a pipeline with motion by association in `p`, configured by what `cfg` gives
/// once `p` is checked: its error at once, `None` as `P2M_ERR_CONFIG` once `model` is.
///
/// # Safety
/// As [`p2m_pipeline_assoc_init`].
unsafe fn init_assoc(
    p: *mut P2mPipelineAssoc,
    model: *const u8,
    model_len: usize,
    window_ms: u32,
    cfg: impl FnOnce() -> Result<Option<p2m_core::assoc::AssocConfig>, i32>,
) -> i32 {
    let s = match slot_ptr::<_, Associator>(p) {
        Ok(s) => s,
        Err(e) => return e,
    };
    let cfg = match cfg() {
        Ok(c) => c,
        Err(e) => return e,
    };
    // The config set in place (no copy of the associator on the stack), as the int8
    // pipeline loads its network.
    let prepare = |q: &mut Pipeline<Associator>| match cfg {
        Some(c) if q.estimator_mut().set_config(c) => Ok(()),
        _ => Err(ERR_CONFIG),
    };
    // SAFETY: non-null and aligned (checked), and a `p2m_pipeline_assoc` holds a
    // `Slot<Associator>`; the caller's contract on `model`.
    unsafe {
        init_in(s, Pipeline::blank(Associator::DEFAULT), prepare, model, model_len, window_ms)
    }
}

/// One tick of the pipeline in `s`.
///
/// # Safety
/// As [`p2m_pipeline_tick`], with `s` non-null, aligned storage of a `Slot<E>`.
unsafe fn tick_in<E: Ready>(
    s: *mut Slot<E>,
    now_us: i64,
    batches: *const P2mBatch,
    n_batches: usize,
    state: *const P2mState,
    goal_m: *const f32,
    out: *mut P2mCommand,
) -> i32 {
    if state.is_null() || goal_m.is_null() || (batches.is_null() && n_batches > 0) {
        return ERR_NULL;
    }
    if n_batches > MAX_BATCHES {
        return ERR_BATCHES;
    }
    // SAFETY: aligned, non-null storage of a `Slot`; `ready` is read before trusting the rest.
    let slot = unsafe { &mut *s };
    if slot.ready != E::READY {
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
    // SAFETY: checked non-null by the caller (`tick_at`).
    unsafe { out.write(P2mCommand { accel_m_s2: c.accel_m_s2, flags }) };
    0
}

/// One tick of the pipeline in caller storage `p`: `out` zeroed first, then the slot
/// checked and ticked.
///
/// # Safety
/// As [`p2m_pipeline_tick`], with `p` storage of a `Slot<E>`.
unsafe fn tick_at<T, E: Ready>(
    p: *mut T,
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
    match slot_ptr::<T, E>(p) {
        // SAFETY: the caller's contract; the slot is checked for null, alignment and `ready`.
        Ok(s) => unsafe { tick_in(s, now_us, batches, n_batches, state, goal_m, out) },
        Err(e) => e,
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
    // SAFETY: the caller's contract, and a `p2m_pipeline` holds a `Slot<BlockMatcher>`.
    unsafe { tick_at::<_, BlockMatcher>(p, now_us, batches, n_batches, state, goal_m, out) }
}

/// As [`p2m_pipeline_tick`], for a pipeline built by `p2m_pipeline_int8_init`.
///
/// # Safety
/// As [`p2m_pipeline_tick`], with `p` initialised by `p2m_pipeline_int8_init`.
#[no_mangle]
pub unsafe extern "C" fn p2m_pipeline_int8_tick(
    p: *mut P2mPipelineInt8,
    now_us: i64,
    batches: *const P2mBatch,
    n_batches: usize,
    state: *const P2mState,
    goal_m: *const f32,
    out: *mut P2mCommand,
) -> i32 {
    // SAFETY: the caller's contract, and a `p2m_pipeline_int8` holds a `Slot<QFlow>`.
    unsafe { tick_at::<_, QFlow>(p, now_us, batches, n_batches, state, goal_m, out) }
}

/// As [`p2m_pipeline_tick`], for a pipeline built by `p2m_pipeline_assoc_init`.
///
/// # Safety
/// As [`p2m_pipeline_tick`], with `p` initialised by `p2m_pipeline_assoc_init`.
#[no_mangle]
pub unsafe extern "C" fn p2m_pipeline_assoc_tick(
    p: *mut P2mPipelineAssoc,
    now_us: i64,
    batches: *const P2mBatch,
    n_batches: usize,
    state: *const P2mState,
    goal_m: *const f32,
    out: *mut P2mCommand,
) -> i32 {
    // SAFETY: the caller's contract, and a `p2m_pipeline_assoc` holds a `Slot<Associator>`.
    unsafe { tick_at::<_, Associator>(p, now_us, batches, n_batches, state, goal_m, out) }
}
