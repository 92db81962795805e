//! `p2m inspect`: one point cloud through the geometry stages, every output as `.npy`.

use std::path::{Path, PathBuf};

use p2m_core::dims::*;
use p2m_core::{Geometry, GeometryConfig, Mount, PointBatch, Pose, Quat};

use crate::{args, npy, pcd};

/// Run the geometry stages on one point cloud and write each stage's output as .npy:
/// fine_distances.npy (108 x 18, metres), distance_map.npy (36 x 6, (d_max - d)/d_max) and
/// flow_frame.npy (96 x 16, grey 0..255). Arrays are azimuth-major: [azimuth][elevation].
#[derive(clap::Args)]
pub struct Args {
    /// PCD file (ASCII or binary, fields x y z, sensor frame: x forward, y left, z up).
    #[arg(long, value_name = "PCD")]
    pub cloud: PathBuf,
    /// Vehicle position in the world frame (z up), metres.
    #[arg(long, value_name = "X,Y,Z", value_parser = args::vec3, default_value = "0,0,0", allow_hyphen_values = true)]
    pub position: [f32; 3],
    /// Vehicle attitude, body to world, Hamilton (as ROS): w,x,y,z.
    #[arg(long, value_name = "W,X,Y,Z", value_parser = args::quat, default_value = "1,0,0,0", allow_hyphen_values = true)]
    pub attitude: [f32; 4],
    /// Sensor-to-body rotation of the LiDAR mount: w,x,y,z.
    #[arg(long, value_name = "W,X,Y,Z", value_parser = args::quat, default_value = "1,0,0,0", allow_hyphen_values = true)]
    pub mount_rotation: [f32; 4],
    /// Sensor origin in the body frame, metres.
    #[arg(long, value_name = "X,Y,Z", value_parser = args::vec3, default_value = "0,0,0", allow_hyphen_values = true)]
    pub mount_offset: [f32; 3],
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Also write stages.png: the fine grid, the distance map and the flow frame as
    /// pictures (azimuth 0..360 deg left to right, elevation up; yellow = near).
    #[arg(long)]
    pub png: bool,
}

/// Runs the command.
pub fn run(a: &Args) -> Result<(), String> {
    let bytes = std::fs::read(&a.cloud).map_err(|e| format!("{}: {e}", a.cloud.display()))?;
    let points = pcd::parse(&bytes).map_err(|e| format!("{}: {e}", a.cloud.display()))?;
    let cfg = GeometryConfig {
        window_ms: DEFAULT_WINDOW_MS,
        mount: Mount { rotation: Quat::from_wxyz(a.mount_rotation), offset_m: a.mount_offset },
    };
    let mut geo = Geometry::new(&cfg).map_err(|e| format!("mount: {e}"))?;
    let pose = Pose { position_m: a.position, attitude: Quat::from_wxyz(a.attitude) };
    let batch = PointBatch { time_us: 0, pose, points: &points };
    let rep = geo.tick(0, a.position, &[batch]);
    if rep.bad_pose_batches > 0 {
        return Err("attitude or position refused by the core".into());
    }
    std::fs::create_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let fine: Vec<f32> = geo.fine().0.iter().flatten().copied().collect();
    let map: Vec<f32> = geo.distance_map().0.iter().flatten().copied().collect();
    let frame: Vec<f32> = geo.flow_frame().0.iter().flatten().copied().collect();
    let out = |n: &str| -> PathBuf { Path::new(&a.out).join(n) };
    npy::write_f32(&out("fine_distances.npy"), &[FINE_W as u64, FINE_H as u64], &fine)?;
    npy::write_f32(&out("distance_map.npy"), &[MAP_W as u64, MAP_H as u64], &map)?;
    npy::write_f32(&out("flow_frame.npy"), &[FRAME_W as u64, FRAME_H as u64], &frame)?;

    let occupied = fine.iter().filter(|d| **d < D_MAX_M).count();
    println!("{}: {} points, {} kept", a.cloud.display(), rep.points_in, rep.points_kept);
    let drops: Vec<String> = p2m_core::DropReason::ALL
        .iter()
        .zip(rep.drops.as_array())
        .filter(|(_, n)| *n > 0)
        .map(|(r, n)| format!("{r} {n}"))
        .collect();
    println!("dropped: {}", if drops.is_empty() { "none".to_string() } else { drops.join(", ") });
    if let Some((i, d)) = fine.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)) {
        if *d < D_MAX_M {
            let (h, v) = (i / FINE_H, i % FINE_H);
            println!(
                "partitions within {D_MAX_M} m: {occupied} of {FINE_LEN}; nearest {d:.2} m at azimuth {:.1} deg, elevation {:.1} deg",
                (h as f64 + 0.5) * 360.0 / FINE_W as f64,
                FOV_EL_MIN_DEG + (v as f64 + 0.5) * (FOV_EL_MAX_DEG - FOV_EL_MIN_DEG) / FINE_H as f64
            );
        } else {
            println!("partitions within {D_MAX_M} m: none");
        }
    }
    println!("wrote fine_distances.npy, distance_map.npy, flow_frame.npy to {}", a.out.display());
    if a.png {
        crate::picture::geometry(
            &out("stages.png"),
            geo.fine(),
            geo.distance_map(),
            geo.flow_frame(),
        )?;
        println!("wrote {}", out("stages.png").display());
    }
    Ok(())
}
