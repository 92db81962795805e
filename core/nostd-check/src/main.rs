//! A bare-metal binary that runs one geometry tick and one flow tick.
#![no_std]
#![no_main]

use core::hint::black_box;
use core::panic::PanicInfo;

use p2m_core::{BlockMatcher, FlowStage, Geometry, GeometryConfig, PointBatch, Pose};

#[panic_handler]
fn panic(_: &PanicInfo) -> ! {
    loop {}
}

#[no_mangle]
pub extern "C" fn _start() -> ! {
    let pts = [[1.0f32, 0.5, 0.2], [4.0, -2.0, 0.5], [f32::NAN, 0.0, 0.0]];
    let batch = PointBatch { time_us: 0, pose: Pose::IDENTITY, points: black_box(&pts) };
    if let Ok(mut geo) = Geometry::new(black_box(&GeometryConfig::DEFAULT)) {
        let report = geo.tick(0, [0.0; 3], &[batch]);
        black_box(report);
        let mut flow = FlowStage::new(BlockMatcher::new());
        black_box(flow.tick(geo.flow_frame()));
    }
    loop {}
}
