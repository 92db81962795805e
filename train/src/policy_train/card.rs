//! The model card's training part.

use super::*;

/// The model card's training part: configuration, command, and every stage's frames, wall
/// times, losses and evaluation.
pub fn card(cfg: &Config, config_path: &Path, reports: &[StageReport]) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# {}: the P2M policy\n",
        cfg.out.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned())
    );
    let _ = writeln!(
        s,
        "Architecture: exactly the reference's (`p2m_core::nn`, spec section 6): {} LiDAR input (distance map, \
         point flow{} from {}), 9 state values, three [5, 3] convolutions with ELU, 432 -> 128 + LayerNorm, two 256-wide \
         LeakyReLU + LayerNorm layers, the mean head: a world-frame acceleration, m/s^2. `{}` is the core model file, \
         `{}` the same weights as ONNX (tract runs it in `p2m`).\n",
        match cfg.layout() {
            Some(ObsLayout::RangeFlow) => "4 x 36 x 6 (`range-flow-4x36x6`)",
            _ => "3 x 36 x 6 (`paper-3x36x6`)",
        },
        if cfg.layout() == Some(ObsLayout::RangeFlow) { " and change of range" } else { "" },
        if cfg.flow == "none" { "nowhere: zero, the ablation without flow".to_string() } else { format!("`{}`", cfg.flow) },
        cfg.out.display(),
        cfg.onnx.display()
    );
    let _ = writeln!(
        s,
        "Training: `train/policy.sh --config {}` (installs libtorch for tch, then `p2m-train policy`); seed {}; \
         {:.0} s of compute over the stages (collection, fit and evaluation: the table has each) on the \
         2-core development machine (CPU), {} frames recorded. {} flies and labels; the student sees only what \
         it will see in flight: the emulated Mid-360's packets through the real core pipeline. Stage 1 clones the \
         teacher with command noise (DART), later stages are DAgger (the student flies segments of 0.5 s with \
         probability 1 - beta, the teacher labels every tick); each stage refits on all data so far (mean squared \
         error, AdamW, cosine decay).\n",
        config_path.display(),
        cfg.seed,
        reports.iter().map(|r| r.collect_s + r.fit_s + r.eval_s).sum::<f64>(),
        reports.last().map_or(0, |r| r.frames_total),
        if cfg.map_teacher && cfg.map_teacher_knows_motion {
            "The map planner knowing the motion (`p2m_sim::mapplan::plan_knowing_motion`: the expert's planner on \
             the student's own distance map and state of the same tick, each of the map's obstacles with the true \
             velocity of the obstacle it saw, the motion the flow is to show; the privileged expert flies the first \
             tick, before the first scan)"
        } else if cfg.map_teacher && cfg.map_teacher_reads_range {
            "The map planner reading the change of range (`p2m_sim::mapplan::plan_with_range`: the expert's \
             planner on the student's own input, the distance map, flow, change of range and state of the same \
             tick, each obstacle's motion along the line of sight read from the change-of-range channel, so every \
             label is a function of the input it is recorded with; the privileged expert flies the first tick, \
             before the first scan)"
        } else if cfg.map_teacher {
            "The map planner (`p2m_sim::mapplan`: the expert's planner on the student's own input, the distance \
             map, flow and state of the same tick, so every label is a function of the input it is recorded with; \
             the privileged expert flies the first tick, before the first scan)"
        } else if cfg.expert_visible_only {
            "The expert (`p2m_sim::expert`) on the obstacles its scan has seen in the last 0.5 s"
        } else {
            "The privileged expert (`p2m_sim::expert`, true obstacle states)"
        }
    );
    let _ = writeln!(
        s,
        "Training worlds (weight): {}.\n",
        cfg.worlds
            .iter()
            .map(|w| format!("`{}` ({})", w.scenario, w.weight))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let rows: Vec<&String> = cfg.eval.rows.iter().collect();
    let _ = write!(s, "| stage | beta | noise m/s^2 | frames | frames total | flown success | collect s | fit s | eval s | loss | val loss |");
    for r in &rows {
        let _ = write!(s, " {r} |");
    }
    let _ = writeln!(s);
    let _ = write!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
    for _ in &rows {
        let _ = write!(s, "---|");
    }
    let _ = writeln!(s);
    for (i, r) in reports.iter().enumerate() {
        let (beta, noise) = cfg.stage.get(i).map_or(("-".to_string(), "-".to_string()), |st| {
            (st.beta.to_string(), st.noise_m_s2.to_string())
        });
        let _ = write!(
            s,
            "| {} | {} | {} | {} | {} | {:.0} % | {:.0} | {:.0} | {:.0} | {:.4} | {:.4} |",
            r.name,
            beta,
            noise,
            r.frames,
            r.frames_total,
            100.0 * r.flown_success,
            r.collect_s,
            r.fit_s,
            r.eval_s,
            r.loss,
            r.val_loss
        );
        for row in &rows {
            let ok = r.eval.get(*row).copied().unwrap_or(f64::NAN);
            let _ = if ok > 0.0 {
                let v = r.eval_speed.get(*row).copied().unwrap_or(f64::NAN);
                write!(s, " {:.0} % ({v:.2} m/s) |", 100.0 * ok)
            } else {
                write!(s, " {:.0} % |", 100.0 * ok)
            };
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "\nLoss: the last epoch's mean over its minibatches as fitted (turned by up to {} bins, avoidance ticks \
         weighted {}x more at most); val loss: the plain mean squared error on the held-out flights (the last 5 % \
         of every stage's), both in units of (10 m/s^2)^2. Evaluation columns: success (mean speed of the \
         successes) over {} trials per row with row seed {} (the benchmark uses seed 0: these are other worlds \
         of the same rows), on the emulated Mid-360.\n",
        cfg.fit.rotate_bins,
        1.0 + cfg.fit.avoid_weight,
        cfg.eval.trials,
        cfg.eval.seed
    );
    let _ = writeln!(
        s,
        "Configuration:\n\n```toml\n{}```\n",
        std::fs::read_to_string(config_path).unwrap_or_default()
    );
    s
}
