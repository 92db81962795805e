//! Flying a trained policy on benchmark rows, and checking the core's forward pass agrees
//! with libtorch's.

use super::*;

/// The policy `model` with flow `flow` on `rows` (`trials` each).
///
/// # Errors
/// A row or the models do not load.
pub fn evaluate(
    model: &[u8],
    flow: &FlowSpec,
    rows: &[String],
    trials: usize,
    seed: u64,
    threads: usize,
    bar: &ProgressBar,
) -> Result<Vec<RowReport>, String> {
    let mut out = Vec::new();
    for r in rows {
        let scn = scenario::builtin(r).map_err(|e| e.to_string())?;
        let lidar = scn.lidar;
        StudentFlow::load(flow)?;
        let (model, flow) = (model.to_vec(), flow.clone());
        let make = move || -> Box<dyn Controller> {
            match StudentFlow::load(&flow).and_then(|f| {
                PolicyController::with_estimator("student", &model, &lidar, f)
                    .map_err(|e| e.to_string())
            }) {
                Ok(c) => Box::new(c),
                Err(e) => {
                    eprintln!(
                        "p2m-train: error: student failed to load in a worker ({e}); it hovers"
                    );
                    Box::new(p2m_sim::episode::Hover)
                }
            }
        };
        let opts = RunOptions { trials, seed, threads, traced: 0 };
        let flights = run_row(&scn, &opts, &make, &|| bar.inc(1));
        out.push(report(&scn.name, "student", seed, &flights, false));
    }
    Ok(out)
}

/// Largest difference between the tch network and the core's forward pass on the first
/// `n` samples of `d`, m/s^2.
///
/// # Errors
/// The model file does not load.
pub fn core_agreement(net: &PolicyNet, model: &[u8], d: &Dataset, n: usize) -> Result<f64, String> {
    let view = p2m_core::model::ModelView::parse(model).map_err(|e| e.to_string())?;
    let mut p = Box::new(Policy::ZERO);
    p.load(&view).map_err(|e| e.to_string())?;
    let n = n.min(d.len());
    let sub = Dataset {
        lidar: d.lidar[..n * LIDAR_LEN].to_vec(),
        state: d.state[..n * STATE_LEN].to_vec(),
        action: d.action[..n * ACTION_LEN].to_vec(),
    };
    let t = tensors(&sub, Device::Cpu);
    let ours = tch::no_grad(|| {
        net.forward(&t.lidar.to_device(net.vs.device()), &t.state.to_device(net.vs.device()))
    });
    let ours = Vec::<f32>::try_from(ours.to_device(Device::Cpu).flatten(0, -1))
        .map_err(|e| e.to_string())?;
    let mut worst = 0.0f64;
    for i in 0..n {
        let mut lidar = [[[0.0f32; 6]; 36]; p2m_core::nn::OBS_C_MAX];
        lidar
            .as_flattened_mut()
            .as_flattened_mut()
            .copy_from_slice(&sub.lidar[i * LIDAR_LEN..(i + 1) * LIDAR_LEN]);
        let mut state = [0.0f32; STATE_LEN];
        state.copy_from_slice(&sub.state[i * STATE_LEN..(i + 1) * STATE_LEN]);
        let a = p.forward(&lidar, &state);
        for k in 0..ACTION_LEN {
            worst = worst.max(f64::from((a[k] - ours[i * ACTION_LEN + k]).abs()));
        }
    }
    Ok(worst)
}

/// Writes `net`'s model file to `model_path`, flies it on the evaluation rows and records
/// the success and speed per row in `rep`.
pub(crate) fn evaluate_stage(
    net: &PolicyNet,
    cfg: &Config,
    flow: &FlowSpec,
    threads: usize,
    model_path: &Path,
    rep: &mut StageReport,
) -> Result<(), String> {
    let t = Instant::now();
    let model = net.model_file(cfg.flow_stage())?;
    write(model_path, &model)?;
    let b = bar(cfg.eval.rows.len() * cfg.eval.trials, "trials");
    b.set_prefix("eval".to_string());
    let e = &cfg.eval;
    let rows = evaluate(&model, flow, &e.rows, e.trials, e.seed, threads, &b)?;
    b.finish_and_clear();
    for r in &rows {
        rep.eval.insert(r.row.clone(), r.success_rate);
        rep.eval_speed.insert(r.row.clone(), r.avg_speed.unwrap_or(0.0));
    }
    rep.eval_s = t.elapsed().as_secs_f64();
    Ok(())
}
