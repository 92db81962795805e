//! Shipped scenario files parse, and bad ones are refused with the file and the key named.

use p2m_sim::scenario::{builtin, Scenario, BUILTIN, ROWS};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

#[test]
fn every_shipped_scenario_parses_and_matches_its_file() {
    for (name, text) in BUILTIN {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios").join(format!("{name}.toml"));
        let on_disk = std::fs::read_to_string(&path).unwrap();
        assert_eq!(&on_disk, text, "{name}");
        let s = Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(&s.name, name, "the name inside {name}.toml");
    }
    for row in ROWS {
        builtin(row).unwrap();
    }
}

#[test]
fn benchmark_rows_have_the_papers_obstacle_counts() {
    let count = |name: &str| {
        let s = builtin(name).unwrap();
        let inst = s.instantiate(7);
        let dynamic = inst.world.obstacles.iter().filter(|o| o.is_dynamic()).count();
        // Static ones less the two side walls.
        let fixed = inst.world.obstacles.len() - dynamic - 2;
        (dynamic, fixed)
    };
    assert_eq!(count("t1-7d7s"), (7, 7));
    assert_eq!(count("t1-13d13s"), (13, 13));
    assert_eq!(count("t1-25d19s"), (25, 19));
    assert_eq!(count("t1-25d"), (25, 0));
    assert_eq!(count("t1-44s"), (0, 44));
    for r in ["t2-slow", "t2-medium", "t2-fast"] {
        assert_eq!(count(r), (33, 0));
    }
    let t = builtin("training").unwrap().instantiate(3);
    let dynamic = t.world.obstacles.iter().filter(|o| o.is_dynamic()).count();
    assert_eq!(dynamic, 40);
    assert_eq!(
        t.world.obstacles.len() - dynamic,
        72 + 4,
        "72 columns on 36 tiles and the ring's 4 walls"
    );
}

const GOOD: &str = r#"
name = "mine"
[field]
x = [-5.0, 5.0]
y = [-12.5, 12.5]
[flight]
start = [0.0, -15.0, 2.0]
goal = [0.0, 15.0, 2.0]
[[movers]]
count = 3
radius_m = [0.4, 0.5]
motion = { model = "benchmark", amplitude_m_s = [0.34, 1.68], omega_rad_s = [0.0, 2.0] }
"#;

fn refused(text: &str) -> String {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join(format!("p2m-scn-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join(format!("bad{}.toml", N.fetch_add(1, Ordering::Relaxed)));
    std::fs::write(&f, text).unwrap();
    let e = Scenario::load(&f).expect_err("must be refused").to_string();
    assert!(e.contains(&f.display().to_string()), "names the file: {e}");
    e
}

#[test]
fn good_text_parses() {
    Scenario::parse(GOOD, "good.toml").unwrap();
}

#[test]
fn a_typo_is_named() {
    let e = refused(&GOOD.replace("radius_m", "radius_mm"));
    assert!(e.contains("movers[0]") && e.contains("radius_mm"), "{e}");
    let e = refused(&GOOD.replace("[flight]", "[flight]\ngaol_radius_m = 1.0"));
    assert!(e.contains("gaol_radius_m"), "{e}");
}

#[test]
fn a_negative_radius_is_named() {
    let e = refused(&GOOD.replace("radius_m = [0.4, 0.5]", "radius_m = [-0.4, 0.5]"));
    assert!(e.contains("key `movers[0].radius_m`") && e.contains("positive"), "{e}");
}

#[test]
fn an_unknown_motion_model_is_named() {
    let e = refused(&GOOD.replace("\"benchmark\"", "\"teleport\""));
    assert!(e.contains("movers[0].motion") && e.contains("teleport"), "{e}");
}

#[test]
fn other_bad_values_are_named() {
    let e = refused(&GOOD.replace("[flight]", "[vehicle]\ntau_xy = 0.0\n[flight]"));
    assert!(e.contains("vehicle.tau_xy"), "{e}");
    let e = refused(&GOOD.replace("[flight]", "[lidar]\nwindow_ms = 0\n[flight]"));
    assert!(e.contains("lidar.window_ms"), "{e}");
    let e = refused(&GOOD.replace("x = [-5.0, 5.0]", "x = [5.0, -5.0]"));
    assert!(e.contains("field.x"), "{e}");
    let e = refused("name = \"x\"\n[field\n");
    assert!(e.contains("line"), "a syntax error gives its line: {e}");
}
