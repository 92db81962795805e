//! Fitting the policy to the aggregated data.

use super::*;

/// Tensors of a dataset on `device`.
pub(crate) struct Tensors {
    pub(crate) lidar: Tensor,
    pub(crate) state: Tensor,
    pub(crate) action: Tensor,
}

pub(crate) fn tensors(d: &Dataset, device: Device) -> Tensors {
    let n = d.len() as i64;
    Tensors {
        lidar: Tensor::from_slice(&d.lidar).view(LIDAR_SHAPE).to_device(device),
        state: Tensor::from_slice(&d.state).view([n, STATE_WIDTH]).to_device(device),
        action: Tensor::from_slice(&d.action).view([n, ACTION_WIDTH]).to_device(device),
    }
}

/// The loss of the samples `idx`, turned by `k` bins ([`rotate`]) and with avoidance ticks
/// weighted by `avoid_weight` ([`avoidance`]); `k = 0` and `avoid_weight = 0` give the plain
/// mean squared error the held-out loss is.
pub(crate) fn loss(
    net: &PolicyNet,
    t: &Tensors,
    idx: &Tensor,
    zw: &Tensor,
    k: i64,
    avoid_weight: f64,
) -> Tensor {
    let (mut lidar, mut state, mut action) =
        (t.lidar.index_select(0, idx), t.state.index_select(0, idx), t.action.index_select(0, idx));
    if k != 0 {
        (lidar, state, action) = rotate(&lidar, &state, &action, k);
    }
    let pred = net.forward(&lidar, &state);
    // In units of 10 m/s^2 (the state input's scale of actions), so the loss is O(1).
    let d = (pred - &action) / f64::from(A_REF_M_S2);
    let per = (&d * &d * zw).mean_dim(1, false, Kind::Float);
    if avoid_weight > 0.0 {
        let w = avoidance(&state, &action) * avoid_weight + 1.0;
        (per * &w).sum(Kind::Float) / w.sum(Kind::Float)
    } else {
        per.mean(Kind::Float)
    }
}

pub(crate) fn eval_loss(net: &PolicyNet, t: &Tensors, zw: &Tensor) -> f64 {
    let n = t.action.size()[0];
    if n == 0 {
        return f64::NAN;
    }
    tch::no_grad(|| {
        let mut sum = 0.0;
        let mut at = 0;
        while at < n {
            let m = (n - at).min(4096);
            let idx = Tensor::arange_start(at, at + m, (Kind::Int64, t.action.device()));
            sum += f64::try_from(loss(net, t, &idx, zw, 0, 0.0)).unwrap_or(f64::NAN) * m as f64;
            at += m;
        }
        sum / n as f64
    })
}

/// Fits `net` to `train` for `epochs`; returns the last epoch's training loss and the
/// loss on `val` (held-out flights) after it. The last epoch is kept, not the one with the
/// lowest validation loss: that one is the first, a policy of the state alone that has not
/// yet learnt to react to the map (the mean squared error over all ticks is dominated by
/// the many ticks with nothing to avoid), and it flies into everything.
#[allow(clippy::too_many_arguments)]
pub(crate) fn fit(
    net: &PolicyNet,
    cfg: &Fit,
    train: &Tensors,
    val: &Tensors,
    epochs: usize,
    seed: u64,
    bar: &ProgressBar,
    say: &mut dyn FnMut(&str),
) -> Result<(f64, f64), String> {
    let device = train.action.device();
    let zw = Tensor::from_slice(&[1.0f32, 1.0, cfg.z_weight as f32]).to_device(device);
    let mut opt = tch::nn::AdamW { wd: cfg.weight_decay, ..tch::nn::AdamW::default() }
        .build(&net.vs, cfg.lr)
        .map_err(|e| e.to_string())?;
    let n = train.action.size()[0];
    let b = cfg.batch as i64;
    let steps_per = (n / b).max(1);
    let total = steps_per * epochs as i64;
    tch::manual_seed(seed as i64);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed);
    let r = i64::from(cfg.rotate_bins);
    let mut step = 0i64;
    let mut last = (f64::NAN, f64::NAN);
    for epoch in 0..epochs {
        let perm = Tensor::randperm(n, (Kind::Int64, device));
        let mut sum = 0.0;
        for s in 0..steps_per {
            let lr = cfg.lr_final
                + (cfg.lr - cfg.lr_final)
                    * 0.5
                    * (1.0 + (std::f64::consts::PI * step as f64 / total as f64).cos());
            opt.set_lr(lr);
            let idx = perm.narrow(0, s * b, b.min(n - s * b));
            let k = if r > 0 { rand::Rng::gen_range(&mut rng, -r..=r) } else { 0 };
            let l = loss(net, train, &idx, &zw, k, cfg.avoid_weight);
            opt.backward_step_clip_norm(&l, 5.0);
            sum += f64::try_from(&l).unwrap_or(f64::NAN);
            step += 1;
        }
        let tl = sum / steps_per as f64;
        let vl = eval_loss(net, val, &zw);
        say(&format!("  epoch {epoch}: loss {tl:.4} val {vl:.4}"));
        bar.set_message(format!("loss {tl:.4} val {vl:.4}"));
        bar.inc(1);
        last = (tl, vl);
    }
    Ok(last)
}
