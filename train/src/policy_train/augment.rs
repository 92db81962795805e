//! Augmentations of the imitation data under the symmetries of the task (rotation about the
//! vertical, the mirror), and the weight of avoidance ticks.

use super::*;

/// The expert's command with nothing to avoid (its default cruise speed, 3.5 m/s, gain,
/// 2.5 /s, and horizontal limit, 8 m/s^2) from the state input, and how far the label's
/// horizontal part is from it, as a fraction of the limit clamped to 1: large where the
/// expert turns or brakes for an obstacle. Near the goal the expert slows down, which this
/// counts as avoidance too (a few ticks per flight).
pub fn avoidance(state: &Tensor, action: &Tensor) -> Tensor {
    let e = p2m_sim::expert::ExpertParams::default();
    let (cruise, gain, amax) = (e.cruise_m_s, e.gain_per_s, e.accel_max_m_s2);
    let goal = state.narrow(1, 0, 2);
    let vel = state.narrow(1, 3, 2) * f64::from(p2m_core::pipeline::V_REF_M_S);
    let nominal = (goal * cruise - vel) * gain;
    let n = nominal.square().sum_dim_intlist(1, true, Kind::Float).sqrt().clamp_min(1e-6);
    let nominal = &nominal * (n.clamp_max(amax) / &n);
    let dev = (action.narrow(1, 0, 2) - nominal).square().sum_dim_intlist(1, false, Kind::Float);
    (dev.sqrt() / amax).clamp_max(1.0)
}

/// Samples rotated about the vertical by `k` distance-map bins (10 k degrees, counter-
/// clockwise): the map's azimuth bins roll by `k` (bin `i` to `i + k`), the flow is
/// unchanged (displacements along azimuth and elevation do not depend on the heading), and
/// the horizontal parts of the goal direction, velocity, last action and label rotate. The
/// vehicle, the physics and the expert are symmetric under it; the emulated Mid-360's scan
/// pattern is not exactly, and bins are 10 degrees, so it holds up to the sensor's detail.
pub(crate) fn rotate(
    lidar: &Tensor,
    state: &Tensor,
    action: &Tensor,
    k: i64,
) -> (Tensor, Tensor, Tensor) {
    let device = action.device();
    let w = p2m_core::dims::MAP_W as f64;
    let (s, c) = (std::f64::consts::TAU * k as f64 / w).sin_cos();
    // Row-vector form: v' = v R^T, three blocks for the state's three vectors.
    let mut r = [0.0f32; 81];
    for b in 0..3 {
        let o = 3 * b;
        r[o * 9 + o] = c as f32;
        r[o * 9 + o + 1] = s as f32;
        r[(o + 1) * 9 + o] = -s as f32;
        r[(o + 1) * 9 + o + 1] = c as f32;
        r[(o + 2) * 9 + o + 2] = 1.0;
    }
    let rs = Tensor::from_slice(&r).view([9, 9]).to_device(device);
    let ra = rs.narrow(0, 0, 3).narrow(1, 0, 3);
    (lidar.roll([k], [2]), state.matmul(&rs), action.matmul(&ra))
}

/// Where the mirror sends distance-map azimuth bin `i`.
pub const fn mirror_bin(i: usize) -> usize {
    let w = p2m_core::dims::MAP_W;
    (w + w / 2 - 1 - i % w) % w
}

/// The mirror image of samples under x -> -x (the corridors and the vehicle are symmetric
/// under it): azimuth bin `i` (from +x, counter-clockwise, 10 degrees each) becomes
/// `17 - i` mod 36, the azimuth flow changes sign, and so do the x components of the goal
/// direction, the velocity, the last action and the label. The flow network is not exactly
/// mirror-equivariant, so the mirrored flow is an approximation of what it would see.
pub(crate) fn mirror(t: &Tensors) -> Tensors {
    let device = t.action.device();
    let w = p2m_core::dims::MAP_W as i64;
    let perm: Vec<i64> = (0..w as usize).map(|i| mirror_bin(i) as i64).collect();
    let perm = Tensor::from_slice(&perm).to_device(device);
    // The range change is the same in the mirror image.
    let ch = Tensor::from_slice(&[1.0f32, 1.0, -1.0, 1.0]).view([1, 4, 1, 1]).to_device(device);
    let st =
        Tensor::from_slice(&[-1.0f32, 1.0, 1.0, -1.0, 1.0, 1.0, -1.0, 1.0, 1.0]).to_device(device);
    let ac = Tensor::from_slice(&[-1.0f32, 1.0, 1.0]).to_device(device);
    Tensors {
        lidar: t.lidar.index_select(2, &perm) * ch,
        state: &t.state * st,
        action: &t.action * ac,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(bin: usize, angle_deg: f64) -> (Tensor, Tensor, Tensor) {
        let w = p2m_core::dims::MAP_W;
        let h = p2m_core::dims::MAP_H;
        let mut lidar = vec![0.0f32; 4 * w * h];
        lidar[bin * h + 2] = 0.9; // distance map, elevation row 2
        lidar[w * h + bin * h + 2] = 0.25; // elevation flow
        lidar[2 * w * h + bin * h + 2] = -0.5; // azimuth flow
        lidar[3 * w * h + bin * h + 2] = -0.3; // range change
        let (s, c) = angle_deg.to_radians().sin_cos();
        let (s, c) = (s as f32, c as f32);
        let state = [c, s, 0.1, 0.5 * c, 0.5 * s, -0.2, -0.3 * s, 0.3 * c, 0.05];
        let action = [2.0 * c, 2.0 * s, 0.7];
        (
            Tensor::from_slice(&lidar).view([1, 4, w as i64, h as i64]),
            Tensor::from_slice(&state).view([1, 9]),
            Tensor::from_slice(&action).view([1, 3]),
        )
    }

    fn close(a: &Tensor, b: &Tensor) -> bool {
        f64::try_from((a - b).abs().max()).unwrap() < 1e-5
    }

    #[test]
    fn rotation_turns_the_map_and_every_vector_together() {
        // An obstacle in bin 3 (30-40 degrees) with the goal, velocity and label towards its
        // centre (35 degrees): rotated by 5 bins, all of it is towards bin 8's centre.
        let (l, s, a) = sample(3, 35.0);
        let (l5, s5, a5) = rotate(&l, &s, &a, 5);
        let (le, se, ae) = sample(8, 85.0);
        assert!(close(&l5, &le) && close(&s5, &se) && close(&a5, &ae));
        // Backwards across bin 0, and a whole turn is the identity.
        let (lm, sm, am) = rotate(&l, &s, &a, -5);
        let (le, se, ae) = sample(34, -15.0);
        assert!(close(&lm, &le) && close(&sm, &se) && close(&am, &ae));
        let (lw, sw, aw) = rotate(&l, &s, &a, 36);
        assert!(close(&lw, &l) && close(&sw, &s) && close(&aw, &a));
        // Heights and vertical components do not turn.
        assert_eq!(
            f64::try_from(s5.get(0).get(2)).unwrap(),
            f64::try_from(s.get(0).get(2)).unwrap()
        );
    }

    #[test]
    fn avoidance_is_the_labels_distance_from_the_obstacle_free_command() {
        // Goal along +y, flying at 2 m/s along +y: the free command is 2.5 (3.5 - 2) = 3.75
        // m/s^2 along +y.
        let state =
            Tensor::from_slice(&[0.0f32, 1.0, 0.0, 0.0, 0.4, 0.0, 0.0, 0.0, 0.0]).view([1, 9]);
        let at = |ax: f32, ay: f32| {
            let a = Tensor::from_slice(&[ax, ay, 0.0]).view([1, 3]);
            f64::try_from(avoidance(&state, &a).get(0)).unwrap()
        };
        assert!(at(0.0, 3.75).abs() < 1e-5);
        assert!((at(4.0, 3.75) - 0.5).abs() < 1e-5);
        assert!((at(0.0, -4.25) - 1.0).abs() < 1e-5);
        assert!((at(-20.0, 0.0) - 1.0).abs() < 1e-5, "clamped at 1");
        // Flying at 5 m/s towards -y: the free command saturates at 8 m/s^2 along +y.
        let state =
            Tensor::from_slice(&[0.0f32, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0]).view([1, 9]);
        let a = Tensor::from_slice(&[0.0f32, 8.0, 0.0]).view([1, 3]);
        assert!(f64::try_from(avoidance(&state, &a).get(0)).unwrap() < 1e-5);
    }
}
