//! Traces a student policy against the expert, tick by tick: where the nearest map cell
//! is, the clearance, the student's command (which flies) and the expert's label for the
//! same state. The quickest way to see why a policy crashes.
//!
//! `cargo run --release -p p2m-train --example student_trace -- POLICY FLOW|none ROW [TRIALS]`
//! (run with the trainer's environment: `. train/env.sh`).

use p2m_sim::bench::trial_seed;
use p2m_sim::episode::{fly, Controller, Observation};
use p2m_sim::scenario::builtin;
use p2m_train::imitation::{FlowSpec, StudentFlow, Teacher, LIDAR_LEN};

/// The teacher with beta 0 (the student flies), printing every tick.
struct Trace {
    teacher: Teacher,
    tick: usize,
}

impl Controller for Trace {
    fn name(&self) -> String {
        "trace".into()
    }

    fn needs_lidar(&self) -> bool {
        true
    }

    fn reset(&mut self) {
        self.teacher.reset();
        self.tick = 0;
    }

    fn act(&mut self, o: &Observation<'_>) -> [f64; 3] {
        let before = self.teacher.data.len();
        let a = self.teacher.act(o);
        let d = &self.teacher.data;
        if d.len() > before {
            let k = d.action.len();
            let l = &d.action[k - 3..];
            let map = &d.lidar[d.lidar.len() - LIDAR_LEN..][..216];
            let (mx, at) =
                map.iter()
                    .enumerate()
                    .fold((0.0f32, 0), |m, (i, &v)| if v > m.0 { (v, i) } else { m });
            let (c, _) = o.world.clearance(o.position);
            println!(
                "{:4} nearest map cell {mx:4.2} at az {:2} el {} | clearance {c:5.2} m | v ({:5.2}, {:5.2}) | student ({:6.2}, {:6.2}, {:6.2}) expert ({:6.2}, {:6.2}, {:6.2})",
                self.tick, at / 6, at % 6, o.velocity[0], o.velocity[1], a[0], a[1], a[2], l[0], l[1], l[2]
            );
        }
        self.tick += 1;
        a
    }
}

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        return Err(
            "usage: student_trace POLICY FLOW|association[-rigid][-TICKS]|none ROW [TRIALS]".into(),
        );
    }
    let model = std::fs::read(&args[1]).map_err(|e| format!("{}: {e}", args[1]))?;
    let flow = match (args[2].as_str(), p2m_core::assoc::AssocConfig::named(&args[2])) {
        (_, Some(c)) => FlowSpec::Association(c),
        ("none", _) => FlowSpec::None,
        (f, None) => FlowSpec::Model(
            std::fs::read(f)
                .map_err(|e| format!("{f}: {e}{}", p2m_core::assoc::AssocConfig::name_hint(f)))?,
        ),
    };
    let scn = builtin(&args[3]).map_err(|e| e.to_string())?;
    let trials: u64 = args.get(4).and_then(|t| t.parse().ok()).unwrap_or(1);
    for trial in 0..trials {
        let teacher = Teacher::new(&model, StudentFlow::load(&flow)?, &scn, 0.0, 0.0, 1)?;
        let mut t = Trace { teacher, tick: 0 };
        let f = fly(&scn, trial_seed(1000, trial), &mut t, false);
        println!("trial {trial}: {:?} after {:.2} s", f.outcome, f.duration_s);
    }
    Ok(())
}
