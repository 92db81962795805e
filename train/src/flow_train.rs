//! `p2m-train flow`: the point-flow network, trained in float then quantisation-aware, exported
//! as the core's int8 model file with its float twin (ONNX) and its model card. With
//! `--range` the network has a third output, the change of range of each cell's point over
//! the pair, trained on the simulator's exact change (range flow, beyond the paper).

use std::io::Write as _;
use std::path::PathBuf;
use std::sync::mpsc::sync_channel;
use std::time::Instant;

use p2m_core::qflow::{QFlow, QFlowWeights};
use p2m_sim::scenario::builtin;
use tch::nn::OptimizerConfig;
use tch::{Kind, Tensor};

use p2m_core::rangeflow::PAIR_S;

use crate::data::{collect, estimate_all, generate, Sample, CELLS, EMPTY_WEIGHT};
use crate::flownet::{stacks, FlowNet};

/// The options of `p2m-train flow`.
#[derive(clap::Args)]
pub struct FlowArgs {
    /// Optimiser steps.
    #[arg(long, default_value_t = 6000)]
    steps: usize,
    /// Samples per step.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Seed (initialisation and data).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Fraction of the steps after which training is quantisation-aware (scales frozen).
    #[arg(long, default_value_t = 0.7)]
    qat_from: f64,
    /// Peak learning rate (Adam, cosine decay to a twentieth).
    #[arg(long, default_value_t = 2e-3)]
    lr: f64,
    /// Data generator threads.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Validation samples (held-out world t1-13d13s: benchmark motion, never trained on).
    #[arg(long, default_value_t = 512)]
    val: usize,
    /// The int8 model file to write.
    #[arg(long, default_value = "models/flow.p2mm")]
    out: PathBuf,
    /// The model card to write.
    #[arg(long, default_value = "models/flow.md")]
    card: PathBuf,
    /// Training log (appended); checkpoints and the final float weights go beside it.
    #[arg(long, default_value = "out/train/flow.log")]
    log: PathBuf,
    /// The float network as ONNX (for the tract backend).
    #[arg(long, default_value = "models/flow.onnx")]
    onnx: PathBuf,
    /// Range flow: a third output, the change of range over the pair (m), trained on the
    /// exact change with the flow (write the model elsewhere than the paper-form default).
    #[arg(long)]
    range: bool,
}

/// The range-change error, m, that weighs in the loss as one pixel of flow error does.
pub const RANGE_LOSS_M: f64 = 0.2;

/// The float ONNX model's flows on the validation set, through tract.
fn onnx_flows(bytes: &[u8], val: &[Sample]) -> Result<Vec<f32>, String> {
    let mut t = p2m_tract::flow::TractFlow::load(bytes).map_err(|e| e.to_string())?;
    let out = estimate_all(&mut t, val);
    if t.failures > 0 {
        return Err(format!("tract failed on {} validation pairs", t.failures));
    }
    Ok(out)
}

struct Batch {
    s0: Tensor,
    s1: Tensor,
    /// The truth `[N, 3, 36, 6]`: flow (pixels) and change of range (m).
    flow: Tensor,
    weight: Tensor,
}

fn batch(samples: &[Sample]) -> Batch {
    let n = samples.len();
    let cat = |f: &dyn Fn(&Sample) -> &[u8]| {
        samples.iter().flat_map(|s| f(s).iter().copied()).collect::<Vec<u8>>()
    };
    let s0 = stacks(&cat(&|s| &s.s0), n).to_kind(Kind::Float) / 255.0;
    let s1 = stacks(&cat(&|s| &s.s1), n).to_kind(Kind::Float) / 255.0;
    let flow: Vec<f32> = samples.iter().flat_map(|s| s.flow.iter().copied()).collect();
    let weight: Vec<f32> = samples
        .iter()
        .flat_map(|s| s.class.iter().map(|&c| if c == 0 { EMPTY_WEIGHT } else { 1.0 }))
        .collect();
    Batch {
        s0,
        s1,
        flow: Tensor::from_slice(&flow).view([n as i64, CH as i64, 36, 6]),
        weight: Tensor::from_slice(&weight).view([n as i64, 1, 36, 6]),
    }
}

fn loss(pred: &Tensor, b: &Batch) -> Tensor {
    // Charbonnier on the flow vector, weighted per cell; with range flow, plus Charbonnier
    // on the change of range in units of RANGE_LOSS_M.
    let d = (pred.narrow(1, 0, 2) - b.flow.narrow(1, 0, 2)).square().sum_dim_intlist(
        1,
        true,
        Kind::Float,
    );
    let flow = (d + 1e-3).sqrt();
    // (Out of place: sqrt's backward reads its output.)
    let l = if pred.size()[1] == 3 {
        let r = ((pred.narrow(1, 2, 1) - b.flow.narrow(1, 2, 1)) / RANGE_LOSS_M).square();
        flow + (r + 1e-3).sqrt()
    } else {
        flow
    };
    (l * &b.weight).mean(Kind::Float)
}

/// Channels of every flow vector here: the truth's and the estimators' three, a paper-form
/// network's third as zero.
const CH: usize = 3;

/// Mean end-point error per class (static, moving) of `flows` (`[N, 3, 36, 6]` flattened).
fn epe(flows: &[f32], val: &[Sample]) -> (f64, f64) {
    let (mut s, mut m) = ((0.0, 0u64), (0.0, 0u64));
    for (k, v) in val.iter().enumerate() {
        for c in 0..CELLS {
            let p = &flows[k * CH * CELLS..(k + 1) * CH * CELLS];
            let e = f64::from(p[c] - v.flow[c]).hypot(f64::from(p[CELLS + c] - v.flow[CELLS + c]));
            match v.class[c] {
                1 => {
                    s.0 += e;
                    s.1 += 1;
                }
                2 => {
                    m.0 += e;
                    m.1 += 1;
                }
                _ => {}
            }
        }
    }
    (s.0 / s.1.max(1) as f64, m.0 / m.1.max(1) as f64)
}

/// Range-rate error (m/s over the pair) of `flows`' channel 2, rms per class (static,
/// moving).
fn rate_rms(flows: &[f32], val: &[Sample]) -> (f64, f64) {
    let (mut s, mut m) = ((0.0, 0u64), (0.0, 0u64));
    for (k, v) in val.iter().enumerate() {
        let p = &flows[k * CH * CELLS..(k + 1) * CH * CELLS];
        for c in 0..CELLS {
            let e =
                (f64::from(p[2 * CELLS + c] - v.flow[2 * CELLS + c]) / f64::from(PAIR_S)).powi(2);
            match v.class[c] {
                1 => s = (s.0 + e, s.1 + 1),
                2 => m = (m.0 + e, m.1 + 1),
                _ => {}
            }
        }
    }
    ((s.0 / s.1.max(1) as f64).sqrt(), (m.0 / m.1.max(1) as f64).sqrt())
}

fn float_flows(net: &mut FlowNet, val: &[Sample]) -> Vec<f32> {
    let _guard = tch::no_grad_guard();
    let mut out = Vec::new();
    for chunk in val.chunks(128) {
        let b = batch(chunk);
        let mut p = net.forward(&b.s0, &b.s1, false);
        if net.outputs() < CH {
            let z = p.narrow(1, 0, 1).zeros_like();
            p = Tensor::cat(&[p, z], 1);
        }
        out.extend(Vec::<f32>::try_from(p.flatten(0, -1)).unwrap_or_default());
    }
    out
}

/// The int8 network's flows on the validation set, through the core (its cache reuses
/// features only for identical frames, so one network serves every sample).
fn int8_flows(w: &QFlowWeights, val: &[Sample]) -> Result<Vec<f32>, String> {
    let mut buf = vec![0u8; QFlowWeights::FILE_LEN];
    let n = w.encode(&mut buf).map_err(|e| e.to_string())?;
    let mut q = Box::new(QFlow::ZERO);
    q.load(&buf[..n]).map_err(|e| e.to_string())?;
    Ok(estimate_all(q.as_mut(), val))
}

/// Trains the flow network as `a` says; writes the model, its float twin and the card.
///
/// # Errors
/// A file, the data or an export.
pub fn train_flow(a: &FlowArgs) -> Result<(), String> {
    let started = Instant::now();
    tch::set_num_threads(2);
    if let Some(d) = a.log.parent() {
        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
    }
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&a.log)
        .map_err(|e| format!("{}: {e}", a.log.display()))?;
    let mut say = |s: String| {
        eprintln!("{s}");
        let _ = writeln!(log, "{s}");
    };
    say(format!(
        "flow: steps {} batch {} seed {} qat_from {} lr {} range {}",
        a.steps, a.batch, a.seed, a.qat_from, a.lr, a.range
    ));
    let train = builtin("training").map_err(|e| e.to_string())?;
    let held = builtin("t1-13d13s").map_err(|e| e.to_string())?;
    let val = collect(&held, a.seed ^ 0xfeed, 7, a.val);
    say(format!("validation: {} samples from {} (held out)", val.len(), held.name));
    let zeros = vec![0f32; val.len() * CH * CELLS];
    let (z_s, z_m) = epe(&zeros, &val);
    let (zr_s, zr_m) = rate_rms(&zeros, &val);
    say(format!(
        "zero flow EPE: static {z_s:.3} moving {z_m:.3}; zero change range-rate rms static {zr_s:.3} moving {zr_m:.3} m/s"
    ));

    let (tx, rx) = sync_channel::<Sample>(4 * a.batch);
    for k in 0..a.workers.max(1) {
        let tx = tx.clone();
        let train = train.clone();
        let seed = a.seed.wrapping_mul(1000).wrapping_add(k as u64);
        std::thread::spawn(move || generate(&train, seed, 2, &mut |s| tx.send(s).is_ok()));
    }
    drop(tx);

    let mut net = FlowNet::with_outputs(a.seed as i64, a.range);
    let mut opt = tch::nn::Adam::default().build(&net.vs, a.lr).map_err(|e| e.to_string())?;
    let qat_step = (a.qat_from * a.steps as f64) as usize;
    let mut seen = 0usize;
    let mut running = 0.0;
    for step in 0..a.steps {
        if step == qat_step {
            net.qat = true;
            say(format!(
                "step {step}: quantisation-aware from here, activation maxima {:?}",
                net.amax
            ));
        }
        let lr = a.lr
            * (0.05
                + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * step as f64 / a.steps as f64).cos()));
        opt.set_lr(lr);
        let samples: Vec<Sample> = rx.iter().take(a.batch).collect();
        if samples.len() < a.batch {
            return Err("the data generator stopped".into());
        }
        seen += samples.len();
        let b = batch(&samples);
        let pred = net.forward(&b.s0, &b.s1, true);
        let l = loss(&pred, &b);
        opt.backward_step_clip_norm(&l, 5.0);
        running = 0.98 * running + 0.02 * f64::try_from(&l).unwrap_or(f64::NAN);
        if step > 0 && step.is_multiple_of(2000) {
            // A checkpoint: the weights and the activation maxima beside the log.
            let ck = a.log.with_extension("ckpt.ot");
            if let Err(e) = net.vs.save(&ck) {
                say(format!("checkpoint {}: {e}", ck.display()));
            }
            let _ = std::fs::write(a.log.with_extension("ckpt.amax"), format!("{:?}\n", net.amax));
        }
        if step.is_multiple_of(250) || step + 1 == a.steps {
            let f = float_flows(&mut net, &val);
            let (s, m) = epe(&f, &val);
            let range = if a.range {
                let (rs, rm) = rate_rms(&f, &val);
                format!(" range-rate rms static {rs:.3} moving {rm:.3} m/s")
            } else {
                String::new()
            };
            say(format!(
                "step {step}: loss {running:.4} lr {lr:.2e} val EPE static {s:.3} moving {m:.3}{range} ({} samples, {:.0} s)",
                seen,
                started.elapsed().as_secs_f64()
            ));
        }
    }
    let scores = |f: &[f32]| {
        let (e_s, e_m) = epe(f, &val);
        let (r_s, r_m) = rate_rms(f, &val);
        [e_s, e_m, r_s, r_m]
    };
    let fq = scores(&float_flows(&mut net, &val));
    net.qat = false;
    let plain = scores(&float_flows(&mut net, &val));
    net.qat = true;
    let fin = a.log.with_extension("final.ot");
    net.vs.save(&fin).map_err(|e| format!("{}: {e}", fin.display()))?;
    let onnx = p2m_tract::flow::export_flow(&net.float_weights());
    std::fs::write(&a.onnx, &onnx).map_err(|e| format!("{}: {e}", a.onnx.display()))?;
    let tract = scores(&onnx_flows(&onnx, &val)?);
    let q = net.export()?;
    let int8 = scores(&int8_flows(&q, &val)?);
    let zero = [z_s, z_m, zr_s, zr_m];
    let rate = |x: &[f64; 4]| format!(" range-rate rms static {:.3} moving {:.3} m/s", x[2], x[3]);
    let show = |x: &[f64; 4]| {
        format!(
            "static {:.3} moving {:.3}{}",
            x[0],
            x[1],
            if a.range { rate(x) } else { String::new() }
        )
    };
    say(format!(
        "final: float EPE {}; ONNX through tract {}; fake-quantised {}; int8 (core) {}",
        show(&plain),
        show(&tract),
        show(&fq),
        show(&int8)
    ));
    let mut buf = vec![0u8; QFlowWeights::FILE_LEN];
    let n = q.encode(&mut buf).map_err(|e| e.to_string())?;
    if let Some(d) = a.out.parent() {
        std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
    }
    std::fs::write(&a.out, &buf[..n]).map_err(|e| format!("{}: {e}", a.out.display()))?;
    let wall = started.elapsed().as_secs_f64();
    let file = a.out.file_name().map_or_else(|| "flow.p2mm".into(), |f| f.to_string_lossy());
    let onnx_name = a.onnx.display();
    let (title, range_cmd, outputs, loss_range, table_head, table_rule) = if a.range {
        (
            "the int8 range-flow network (flow and change of range)",
            format!(
                " --range --out {} --onnx {} --card {} --log {}",
                a.out.display(),
                a.onnx.display(),
                a.card.display(),
                a.log.display()
            ),
            "3 (elevation and azimuth flow, then the change of range over the pair, m)",
            format!(
                ", plus Charbonnier on the change of range in units of {RANGE_LOSS_M} m against the \
                 exact change of range of the cell's point (`FlowTruth::range`: object and ego motion)"
            ),
            " range-rate rms m/s static | range-rate rms m/s moving |",
            "---|---|",
        )
    } else {
        (
            "the int8 point-flow network",
            String::new(),
            "2 (elevation, azimuth)",
            String::new(),
            "",
            "",
        )
    };
    let row = |name: &str, x: &[f64; 4]| {
        let r = if a.range { format!(" {:.3} | {:.3} |", x[2], x[3]) } else { String::new() };
        format!("| {name} | {:.3} | {:.3} |{r}\n", x[0], x[1])
    };
    let card = format!(
        "# {file}: {title}\n\n\
         Architecture: `p2m_core::qflow` (range-flow-q): a shared encoder on each 3-frame stack\n\
         (3x3 stride 2, 3 -> 12, ReLU; 3x3 12 -> 12, ReLU; 3x3 12 -> 12 linear) at 48 x 8, a\n\
         correlation over azimuth -16..=16 (circular) x elevation -1..=1 (99 channels), a\n\
         decoder (1x1 111 -> 16, ReLU; 3x3 16 -> 16, ReLU; 3x3 16 -> {outputs}) and a bilinear\n\
         resize to 36 x 6. 3.2 M multiply-accumulates per tick with the encoder cache (4.3 M\n\
         without). int8 weights per channel, int8 activations, int32 accumulators, TFLite\n\
         requantisation.\n\n\
         Training: `train/flow.sh --steps {steps} --batch {batch} --seed {seed}{range_cmd}` (the script\n\
         installs libtorch for tch and runs `p2m-train flow`). Seed {seed}; {seen} training samples\n\
         from the `training` world (the expert flying at 1-5 m/s among 40 movers in linear\n\
         motion, every second tick); Adam, peak lr {lr}, cosine decay; quantisation-aware from\n\
         step {qat}; wall time {wall:.0} s on the 2-core development machine.\n\n\
         Loss: Charbonnier on the flow vector of every 36 x 6 cell against the simulator's exact\n\
         flow (`p2m_sim::flowgt`){loss_range}; empty cells weighted {ew}.\n\n\
         Validation: {nval} samples of `t1-13d13s` (benchmark motion, never trained on), end-point\n\
         error in 96 x 16 pixels:\n\n\
         | estimator | EPE static | EPE moving |{table_head}\n|---|---|---|{table_rule}\n\
         {r_zero}{r_plain}{r_tract}{r_fq}{r_int8}\n\
         `p2m flow-eval` scores it beside block matching and the float network on the held-out rows.\n",
        steps = a.steps,
        batch = a.batch,
        seed = a.seed,
        lr = a.lr,
        qat = qat_step,
        ew = EMPTY_WEIGHT,
        nval = val.len(),
        r_zero = row("zero flow, zero change", &zero),
        r_plain = row("float (the trained weights, no quantisation)", &plain),
        r_tract = row(&format!("float ONNX (`{onnx_name}`) through tract"), &tract),
        r_fq = row("float (fake-quantised)", &fq),
        r_int8 = row("int8 (core kernels)", &int8),
    );
    std::fs::write(&a.card, card).map_err(|e| format!("{}: {e}", a.card.display()))?;
    say(format!("wrote {} ({n} bytes) and {} in {wall:.0} s", a.out.display(), a.card.display()));
    Ok(())
}
