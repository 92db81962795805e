//! The privileged expert meets the benchmark bar: >= 90 % success on 7 dynamic + 7 static
//! columns and >= 60 % on 25 dynamic + 19 static, 100 trials each.

use p2m_sim::bench::{report, run_row, RunOptions};
use p2m_sim::episode::Controller;
use p2m_sim::expert::Expert;
use p2m_sim::scenario::builtin;

fn success(row: &str) -> f64 {
    let scn = builtin(row).unwrap();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let opts = RunOptions { trials: 100, seed: 0, threads, traced: 0 };
    let flights =
        run_row(&scn, &opts, &|| Box::new(Expert::default()) as Box<dyn Controller>, &|| {});
    let r = report(row, "expert", 0, &flights, false);
    eprintln!("{row}: {:.0} % {:?}", 100.0 * r.success_rate, r.outcomes);
    r.success_rate
}

#[test]
fn expert_succeeds_on_table_one_rows() {
    let easy = success("t1-7d7s");
    let hard = success("t1-25d19s");
    assert!(easy >= 0.90, "7d7s: {easy}");
    assert!(hard >= 0.60, "25d19s: {hard}");
}
