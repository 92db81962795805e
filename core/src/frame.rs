//! Poses, the sensor mount and point batches: moving sensor-frame points into the
//! gravity-aligned, world-heading frame centred on the drone (p2m-reference.md section 2,
//! "frame", ours).
//!
//! A sensor point `p` of a batch taken at vehicle pose `(P_b, q_b)` lies, relative to the
//! drone's current position `P`, at `R(q_b) (R_m p + t_m) + (P_b - P)`, with `(R_m, t_m)` the
//! fixed mount. Each batch is deskewed by its own pose.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

use crate::dims::ABSURD_COORD_M;

/// A rotation quaternion `(w, x, y, z)`, Hamilton convention as in ROS: it rotates
/// coordinates of the rotated frame (body, or sensor for a mount) into the reference frame
/// (world, or body).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quat {
    /// Scalar part.
    pub w: f32,
    /// Vector part, x.
    pub x: f32,
    /// Vector part, y.
    pub y: f32,
    /// Vector part, z.
    pub z: f32,
}

/// Why a pose or mount was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum PoseError {
    /// A quaternion component is NaN or infinite.
    NonFiniteAttitude,
    /// The quaternion's norm is outside `[0.9, 1.1]`: not a rotation, even allowing for
    /// rounding in the producer.
    NotUnit,
    /// A position or offset is NaN, infinite, or beyond [`MAX_POSITION_M`] in some axis.
    BadPosition,
}

impl core::fmt::Display for PoseError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            PoseError::NonFiniteAttitude => "attitude quaternion is not finite",
            PoseError::NotUnit => "attitude quaternion norm is outside [0.9, 1.1]",
            PoseError::BadPosition => "position is not finite or absurdly large",
        })
    }
}

impl core::error::Error for PoseError {}

impl Quat {
    /// No rotation.
    pub const IDENTITY: Quat = Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 };

    /// From `[w, x, y, z]`.
    pub const fn from_wxyz(q: [f32; 4]) -> Self {
        Quat { w: q[0], x: q[1], y: q[2], z: q[3] }
    }

    /// The rotation matrix, after checking and normalising the quaternion.
    ///
    /// # Errors
    /// [`PoseError::NonFiniteAttitude`] or [`PoseError::NotUnit`].
    pub fn to_matrix(&self) -> Result<Matrix3<f32>, PoseError> {
        let Quat { w, x, y, z } = *self;
        if !(w.is_finite() && x.is_finite() && y.is_finite() && z.is_finite()) {
            return Err(PoseError::NonFiniteAttitude);
        }
        let n2 = w * w + x * x + y * y + z * z;
        if !(0.81..=1.21).contains(&n2) {
            return Err(PoseError::NotUnit);
        }
        let n = libm::sqrtf(n2);
        let q = Quaternion::new(w / n, x / n, y / n, z / n);
        Ok(UnitQuaternion::new_unchecked(q).to_rotation_matrix().into_inner())
    }
}

/// Largest accepted position magnitude per axis, metres.
pub const MAX_POSITION_M: f32 = ABSURD_COORD_M * 1000.0;

/// Checks a position: finite and within [`MAX_POSITION_M`] per axis.
///
/// # Errors
/// [`PoseError::BadPosition`].
pub fn check_position(p: [f32; 3]) -> Result<Vector3<f32>, PoseError> {
    if p.iter().all(|v| v.is_finite() && v.abs() <= MAX_POSITION_M) {
        Ok(Vector3::new(p[0], p[1], p[2]))
    } else {
        Err(PoseError::BadPosition)
    }
}

/// The vehicle pose for a batch: world position (metres, z up) and body-to-world attitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// World position, metres.
    pub position_m: [f32; 3],
    /// Body-to-world rotation.
    pub attitude: Quat,
}

impl Pose {
    /// At the origin, level, heading along world x.
    pub const IDENTITY: Pose = Pose { position_m: [0.0; 3], attitude: Quat::IDENTITY };
}

/// The fixed sensor mount: sensor-to-body rotation and the sensor origin in the body frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    /// Sensor-to-body rotation.
    pub rotation: Quat,
    /// Sensor origin in body coordinates, metres.
    pub offset_m: [f32; 3],
}

impl Mount {
    /// Sensor at the body origin, axes aligned (x forward, y left, z up).
    pub const IDENTITY: Mount = Mount { rotation: Quat::IDENTITY, offset_m: [0.0; 3] };
}

/// A batch of sensor-frame points sharing one timestamp and one vehicle pose (a Livox packet
/// holds 96 points, 0.48 ms apart).
#[derive(Debug, Clone, Copy)]
pub struct PointBatch<'a> {
    /// Capture time, microseconds, on the same clock as the tick times.
    pub time_us: i64,
    /// Vehicle pose at capture.
    pub pose: Pose,
    /// Points in the sensor frame, metres.
    pub points: &'a [[f32; 3]],
}

/// A batch's sensor-to-drone-relative transform: `p -> r p + t`.
#[derive(Debug, Clone, Copy)]
pub struct BatchTransform {
    /// Sensor-to-world rotation.
    pub r: Matrix3<f32>,
    /// Sensor origin relative to the drone's current position, world axes.
    pub t: Vector3<f32>,
}

impl BatchTransform {
    /// Composes the mount, the batch pose and the current position.
    ///
    /// # Errors
    /// A [`PoseError`] for a bad attitude or position.
    pub fn new(
        mount_r: &Matrix3<f32>,
        mount_t: &Vector3<f32>,
        pose: &Pose,
        now: &Vector3<f32>,
    ) -> Result<Self, PoseError> {
        let rb = pose.attitude.to_matrix()?;
        let pb = check_position(pose.position_m)?;
        Ok(BatchTransform { r: rb * mount_r, t: rb * mount_t + (pb - now) })
    }

    /// Applies the transform to one point: each coordinate is `((r0 x + r1 y) + r2 z) + t`,
    /// the order [`BatchTransform::apply_lanes`] uses too.
    #[inline(always)]
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let r = &self.r;
        let row = |i: usize| r[(i, 0)] * p[0] + r[(i, 1)] * p[1] + r[(i, 2)] * p[2] + self.t[i];
        [row(0), row(1), row(2)]
    }

    /// Applies the transform to every lane of structure-of-arrays coordinates, in place, in
    /// the same order as [`BatchTransform::apply`] (so the same bits); vectorises.
    #[inline(always)]
    pub fn apply_lanes<const N: usize>(
        &self,
        x: &mut [f32; N],
        y: &mut [f32; N],
        z: &mut [f32; N],
    ) {
        let r = &self.r;
        let (r00, r01, r02) = (r[(0, 0)], r[(0, 1)], r[(0, 2)]);
        let (r10, r11, r12) = (r[(1, 0)], r[(1, 1)], r[(1, 2)]);
        let (r20, r21, r22) = (r[(2, 0)], r[(2, 1)], r[(2, 2)]);
        let (t0, t1, t2) = (self.t[0], self.t[1], self.t[2]);
        for i in 0..N {
            let (a, b, c) = (x[i], y[i], z[i]);
            x[i] = r00 * a + r01 * b + r02 * c + t0;
            y[i] = r10 * a + r11 * b + r12 * c + t1;
            z[i] = r20 * a + r21 * b + r22 * c + t2;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_90_maps_forward_to_world_y() {
        let s = core::f32::consts::FRAC_1_SQRT_2;
        let pose =
            Pose { position_m: [1.0, 2.0, 3.0], attitude: Quat { w: s, x: 0.0, y: 0.0, z: s } };
        let t = BatchTransform::new(
            &Matrix3::identity(),
            &Vector3::zeros(),
            &pose,
            &Vector3::new(1.0, 2.0, 3.0),
        )
        .unwrap();
        let p = t.apply([2.0, 0.0, 0.5]);
        assert!((p[0]).abs() < 1e-6 && (p[1] - 2.0).abs() < 1e-6 && (p[2] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn bad_quaternions_are_refused() {
        assert_eq!(
            Quat::from_wxyz([f32::NAN, 0.0, 0.0, 0.0]).to_matrix(),
            Err(PoseError::NonFiniteAttitude)
        );
        assert_eq!(Quat::from_wxyz([0.0; 4]).to_matrix(), Err(PoseError::NotUnit));
        assert_eq!(Quat::from_wxyz([2.0, 0.0, 0.0, 0.0]).to_matrix(), Err(PoseError::NotUnit));
        assert!(Quat::from_wxyz([1.05, 0.0, 0.0, 0.0]).to_matrix().is_ok());
        assert_eq!(check_position([0.0, f32::INFINITY, 0.0]), Err(PoseError::BadPosition));
    }
}
