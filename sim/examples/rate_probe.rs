//! Where motion by association's change of range goes wrong on moving cells: the squared
//! error of `p2m flow-eval`'s association row split by what each moving cell is.
//!
//! `cargo run --release -p p2m-sim --example rate_probe -- nearest|rigid|NAME ROW [TRIALS] [SEED]`
//! (`NAME` an association flow stage as `p2m bench --flow` names it: `association-rigid-7`)
//!
//! Each moving cell of each tick's pair (the flow-eval's truth, seed `SEED`, default 1000,
//! the flow-eval's own) falls in one class: `unmatched` (the association wrote nothing:
//! every channel exactly 0), `hidden` (the newer scan does not see the truth's point),
//! then by the size of the error, m/s: `small` (< 1), `mid` (1-3) and `large` (>= 3). For
//! each class: its share of the cells, its share of the squared error, and its rms. A
//! last split puts the `large` cells by what the truth and the estimate say: the estimate
//! of the opposite sign, or near zero (|est| < 0.2 m/s) with a truth beyond 1 m/s; and one
//! for the `unmatched` cells the newer scan sees.
//!
//! Measured (2026-12-24, 10 trials, seed 1000, `rigid`; `nearest` within 0.01 m/s on
//! t1-13d13s): on t1-13d13s / t2-fast / held-walk / held-stop the moving cells' rms is
//! 1.22 / 0.67 / 0.78 / 1.01 m/s. The cells whose point the newer scan does not see
//! (`hidden`, and the `unmatched` less `unmatched: seen`) hold 34 / 57 / 72 / 43 % of the
//! squared error: estimated perfectly on every cell the newer scan sees, the rows would
//! still read 0.71 / 0.50 / 0.66 / 0.66 m/s. The matched, seen cells are 0.25-0.30 m/s off
//! on most of them (`small`, 63-79 % of the cells). So on three of the four rows the 0.6
//! m/s the issue asks for needs the hidden points' motion from what else of their body is seen, not
//! better matches. A wider window or gate (`AZ=8`, `GATE=2.5`) matches more cells but moves
//! their error into the hidden ones: 1.16 and 1.18 m/s on t1-13d13s. Moving every cell of
//! a compact surface with the body most of its matched cells fell on (a majority vote; the
//! cells with no match or a match elsewhere included) took it to 1.18 and the movers'
//! displacement error in `p2m flow-eval` 3-11 % below `rigid`'s, but the map planner
//! reading it flew 87 / 58 / 8 / 30 / 75 % and 100 / 92 / 72 % against 89 / 58 / 16 / 34 /
//! 76 % and 99 / 97 / 64 % (100 trials, seed 0), so it is not in the tree.
//!
//! Those figures followed the cells across the whole 0.5 s pair; since 2026-12-25
//! `p2m_sim::flowgt::FlowRecorder::associated` follows them over the stage's interval and
//! scales to the pair, as the flow stage does. The shipped stage (`association-rigid-7`, 10
//! trials, seed 1000): the moving cells' rms is 1.19 / 0.85 / 1.00 / 1.07 m/s on t1-13d13s
//! / t2-fast / held-walk / held-stop; the hidden cells hold 30 / 38 / 41 / 32 % of the
//! squared error (perfect on the seen cells, 0.66 / 0.53 / 0.64 / 0.61 m/s); the seen cells
//! under 1 m/s off (63-76 % of the cells) are 0.43-0.51 m/s off, and those 1-3 m/s off
//! (10-19 %) hold 27-39 % of the error.

use p2m_core::assoc::{AssocConfig, Scratch};
use p2m_core::flow::RawFlow;
use p2m_sim::bench::trial_seed;
use p2m_sim::episode::fly_observed;
use p2m_sim::expert::Expert;
use p2m_sim::flowgt::{CellClass, FlowRecorder, PAIR_S};

#[derive(Default, Clone, Copy)]
struct Acc {
    n: u64,
    se: f64,
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let cfg = match args.get(1).map(String::as_str) {
        Some("rigid") => Some(AssocConfig::RIGID),
        Some("nearest") => Some(AssocConfig::DEFAULT),
        Some(name) => AssocConfig::named(name),
        None => None,
    };
    let Some(cfg) = cfg else {
        eprintln!(
            "usage: rate_probe nearest|rigid|association[-rigid][-TICKS] ROW [TRIALS] [SEED]"
        );
        std::process::exit(2);
    };
    // The window and gate from the environment, for trying others (`AZ`, `EL`: fine cells;
    // `GATE`: m).
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f32>().ok());
    let cfg = AssocConfig {
        az_cells: env("AZ").map_or(cfg.az_cells, |v| v as u8),
        el_cells: env("EL").map_or(cfg.el_cells, |v| v as u8),
        gate_m: env("GATE").unwrap_or(cfg.gate_m),
        ..cfg
    };
    let row = args.get(2).map_or("t1-13d13s", String::as_str);
    let trials: u64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(10);
    let seed: u64 = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let scn = p2m_sim::scenario::builtin(row).unwrap_or_else(|e| {
        eprintln!("{row}: {e}");
        std::process::exit(2);
    });
    let names = [
        "unmatched",
        "hidden",
        "small",
        "mid",
        "large",
        "large: sign",
        "large: ~0",
        "unmatched: seen",
    ];
    let mut acc = [Acc::default(); 8];
    let mut scratch = Box::new(Scratch::ZERO);
    let mut est = Box::new(RawFlow::ZERO);
    for i in 0..trials {
        let mut rec = FlowRecorder::new();
        let mut observe = |world: &p2m_sim::world::World, veh: &p2m_sim::vehicle::Vehicle| {
            rec.record(world, veh.p);
            let Some(t) = rec.truth() else { return };
            if !rec.associated(&cfg, &mut scratch, &mut est) {
                return;
            }
            for (ci, col) in t.class.iter().enumerate() {
                for (cj, c) in col.iter().enumerate() {
                    if *c != CellClass::Moving {
                        continue;
                    }
                    let (e, want) = (est.0[2][ci][cj] / PAIR_S, t.flow.0[2][ci][cj] / PAIR_S);
                    let err = f64::from(e - want);
                    let unmatched = (0..3).all(|k| est.0[k][ci][cj] == 0.0);
                    let k = if unmatched {
                        0
                    } else if !t.visible[ci][cj] {
                        1
                    } else if err.abs() < 1.0 {
                        2
                    } else if err.abs() < 3.0 {
                        3
                    } else {
                        4
                    };
                    acc[k].n += 1;
                    acc[k].se += err * err;
                    if k == 0 && t.visible[ci][cj] {
                        acc[7].n += 1;
                        acc[7].se += err * err;
                    }
                    if k == 4 {
                        let sub = if e * want < 0.0 {
                            Some(5)
                        } else if e.abs() < 0.2 && want.abs() > 1.0 {
                            Some(6)
                        } else {
                            None
                        };
                        if let Some(s) = sub {
                            acc[s].n += 1;
                            acc[s].se += err * err;
                        }
                    }
                }
            }
        };
        let mut expert = Expert::default();
        fly_observed(&scn, trial_seed(seed, i), &mut expert, false, &mut observe);
    }
    let (n, se): (u64, f64) = acc[..5].iter().fold((0, 0.0), |(n, s), a| (n + a.n, s + a.se));
    println!(
        "{row}, {trials} trials, {cfg:?}: {n} moving cells, rms {:.2} m/s",
        (se / n.max(1) as f64).sqrt()
    );
    for (name, a) in names.iter().zip(acc) {
        println!(
            "  {name:12} {:5.1} % of cells, {:5.1} % of the squared error, rms {:.2} m/s",
            100.0 * a.n as f64 / n.max(1) as f64,
            100.0 * a.se / se.max(1e-12),
            (a.se / a.n.max(1) as f64).sqrt()
        );
    }
}
