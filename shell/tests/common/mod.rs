//! A SITL rig for the tests: a socat pty pair, `p2m sitl` on one end with the emulated
//! Mid-360 on its own loopback address, and the unchanged `p2m fly` binary on the other.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde_json::Value;

/// The flights share two cores: one at a time, so timing faults are not contention.
pub static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// A benchmark trial the shipped policy flies to the goal in `p2m bench` (t1-7d7s, seed
/// 0's): with 1.38 m of clearance; models/policy-rigid10.p2mm (the default until
/// 2026-12-25) flies it with 0.91 m, models/policy-nearest.p2mm with 1.16 m, and the
/// paper-layout policy (models/paper/) with 1.63 m, its largest of the row. Retraining the policy
/// may need another: `p2m bench --row t1-7d7s --trials 100 --json F` lists each trial's seed. The
/// state-stop test brakes while the policy is still accelerating hard: its brake check
/// holds because `p2m fly` dead-reckons the velocity through the vehicle's lag and drag
/// (with the commands alone it missed by more than the tolerance on this trial).
pub const GOOD_ROW: &str = "t1-7d7s";
/// Its seed.
pub const GOOD_SEED: &str = "7856347543464652858";

/// The repository root (models/ is found from there).
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Children killed when the rig is dropped; its scratch directory is removed then too,
/// unless the test is failing (the logs and recordings stay for a look).
pub struct Rig {
    /// Scratch directory.
    pub dir: PathBuf,
    kids: Vec<Child>,
    /// Sensor address.
    pub sensor_ip: String,
    /// Where forged packets come from.
    pub stray_ip: String,
    /// Host port base.
    pub port_base: u16,
}

impl Drop for Rig {
    fn drop(&mut self) {
        for k in &mut self.kids {
            let _ = k.kill();
            let _ = k.wait();
        }
        if std::thread::panicking() {
            eprintln!("sitl rig: logs and recordings kept in {}", self.dir.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// What one flight left behind.
pub struct Outcome {
    /// `p2m sitl`'s result file.
    pub sitl: Value,
    /// `p2m fly`'s summary file.
    pub fly: Value,
    /// `p2m fly`'s exit status.
    pub fly_ok: bool,
    /// `p2m fly`'s stderr (its log).
    pub fly_log: String,
    /// The MCAP recording, when one was asked for.
    pub mcap: Option<Vec<u8>>,
}

/// A rig numbered `n` (its own addresses and ports).
pub fn rig(name: &str, n: u16) -> Rig {
    let dir = std::env::temp_dir().join(format!("p2m-sitl-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    Rig {
        dir,
        kids: Vec::new(),
        sensor_ip: format!("127.0.{}.2", 10 + n),
        stray_ip: format!("127.0.{}.3", 10 + n),
        port_base: 41000 + 10 * n,
    }
}

impl Rig {
    /// Starts socat and waits for both pty links.
    pub fn pty(&mut self) -> (PathBuf, PathBuf) {
        let (a, b) = (self.dir.join("px4"), self.dir.join("fc"));
        let socat = Command::new("socat")
            .arg(format!("pty,raw,echo=0,link={}", a.display()))
            .arg(format!("pty,raw,echo=0,link={}", b.display()))
            .stderr(Stdio::null())
            .spawn()
            .expect("socat (Debian package socat; .ci/test installs it) must be installed");
        self.kids.push(socat);
        let t = Instant::now();
        while !(a.exists() && b.exists()) {
            assert!(t.elapsed() < Duration::from_secs(5), "socat made no pty pair");
            std::thread::sleep(Duration::from_millis(20));
        }
        (a, b)
    }

    /// Starts `p2m sitl` with `extra` arguments; `px4` is the emulated autopilot's end.
    pub fn sitl(&mut self, px4: Option<&Path>, fc: &Path, extra: &[&str]) {
        let mut c = Command::new(env!("CARGO_BIN_EXE_p2m"));
        c.current_dir(root())
            .args(["sitl", "--sensor-ip", &self.sensor_ip, "--stray-ip", &self.stray_ip])
            .arg("--write-config")
            .arg(self.dir.join("fly.toml"))
            .arg("--fly-px4")
            .arg(format!("serial:{}:921600", fc.display()))
            .arg("--host-port-base")
            .arg(self.port_base.to_string())
            .arg("--result")
            .arg(self.dir.join("sitl.json"))
            .args(extra)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(self.dir.join("sitl.log")).expect("log"));
        if let Some(p) = px4 {
            c.arg("--px4").arg(format!("serial:{}:921600", p.display()));
        }
        self.kids.push(c.spawn().expect("p2m sitl"));
        let t = Instant::now();
        while !self.dir.join("fly.toml").exists() {
            assert!(t.elapsed() < Duration::from_secs(10), "p2m sitl wrote no configuration");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Runs `p2m fly` on the written configuration with `args` to its exit.
    fn run_fly(&self, args: &[&str]) -> std::process::Output {
        Command::new(env!("CARGO_BIN_EXE_p2m"))
            .current_dir(root())
            .arg("fly")
            .arg("--config")
            .arg(self.dir.join("fly.toml"))
            .args(args)
            .output()
            .expect("p2m fly")
    }

    /// The SITL's result, once `p2m sitl` has written it, waiting up to `wait_s`.
    fn sitl_result(&self, wait_s: u64) -> Option<Value> {
        let p = self.dir.join("sitl.json");
        let t = Instant::now();
        while !p.exists() && t.elapsed() < Duration::from_secs(wait_s) {
            std::thread::sleep(Duration::from_millis(50));
        }
        p.exists().then(|| {
            std::thread::sleep(Duration::from_millis(100));
            serde_json::from_str(&std::fs::read_to_string(&p).expect("sitl.json")).expect("json")
        })
    }

    /// Runs `p2m fly` on the written configuration to the end and collects both results
    /// (waiting up to `wait_s` for the SITL's).
    pub fn fly(&mut self, args: &[&str], wait_s: u64) -> Outcome {
        let summary = self.dir.join("fly.json").display().to_string();
        let mut all = vec!["--summary", summary.as_str()];
        all.extend_from_slice(args);
        let out = self.run_fly(&all);
        let fly_log = String::from_utf8_lossy(&out.stderr).into_owned();
        let sitl = self
            .sitl_result(wait_s)
            .unwrap_or_else(|| panic!("p2m sitl wrote no result; fly said:\n{fly_log}"));
        let text = std::fs::read_to_string(&summary)
            .unwrap_or_else(|e| panic!("{summary}: {e}\nfly said:\n{fly_log}"));
        Outcome {
            sitl,
            fly: serde_json::from_str(&text).expect("json"),
            fly_ok: out.status.success(),
            fly_log,
            mcap: None,
        }
    }

    /// Runs `p2m fly` on the written configuration to its exit: whether it succeeded, its
    /// log (stderr) and the SITL's result if `p2m sitl` writes one within `wait_s` after.
    pub fn fly_status(&mut self, args: &[&str], wait_s: u64) -> (bool, String, Option<Value>) {
        let out = self.run_fly(args);
        let log = String::from_utf8_lossy(&out.stderr).into_owned();
        (out.status.success(), log, self.sitl_result(wait_s))
    }

    /// Runs `p2m fly` on the written configuration and returns its log (stderr).
    pub fn fly_only(&mut self, args: &[&str]) -> String {
        let out = self.run_fly(args);
        assert!(out.status.success(), "p2m fly failed:\n{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stderr).into_owned()
    }

    /// Appends `text` to the configuration `p2m sitl` wrote, once it is whole (its last
    /// line, `flight.geofence_max_m`, written).
    pub fn add_to_config(&self, text: &str) {
        let p = self.dir.join("fly.toml");
        let t = Instant::now();
        loop {
            let now = std::fs::read_to_string(&p).unwrap_or_default();
            if now.contains("geofence_max_m") && now.ends_with('\n') {
                std::fs::write(&p, now + text).expect("the configuration");
                return;
            }
            assert!(t.elapsed() < Duration::from_secs(5), "p2m sitl left {now:?}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// A failsafe's (episodes, ticks) in the fly summary, by name.
pub fn failsafe(fly: &Value, name: &str) -> Option<(u64, u64)> {
    fly["failsafes"]
        .as_array()?
        .iter()
        .find(|f| f[0] == name)
        .map(|f| (f[1].as_u64().unwrap_or(0), f[2].as_u64().unwrap_or(0)))
}

/// A LiDAR counter in the fly summary.
pub fn lidar(fly: &Value, name: &str) -> u64 {
    fly["lidar"]
        .as_array()
        .and_then(|a| a.iter().find(|c| c[0] == name))
        .and_then(|c| c[1].as_u64())
        .unwrap_or(0)
}

/// The STATUSTEXTs the emulated autopilot received.
pub fn texts(sitl: &Value) -> Vec<(f64, String)> {
    sitl["autopilot"]["texts"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|t| (t[0].as_f64().unwrap_or(0.0), t[1].as_str().unwrap_or("").to_string()))
                .collect()
        })
        .unwrap_or_default()
}

/// Each received setpoint: (time, accel, reported velocity, valid).
pub fn setpoints(sitl: &Value) -> Vec<(f64, [f64; 3], [f64; 3], bool)> {
    let v3 =
        |v: &Value| -> [f64; 3] { core::array::from_fn(|i| v[i].as_f64().unwrap_or(f64::NAN)) };
    sitl["autopilot"]["setpoints"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|s| {
                    (
                        s["t_s"].as_f64().unwrap_or(0.0),
                        v3(&s["accel_enu"]),
                        v3(&s["reported_velocity"]),
                        s["valid"] == true,
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

/// The core's safe brake for a velocity: -2 v, at most 5 m/s^2.
pub fn brake(v: [f64; 3]) -> [f64; 3] {
    let a = v.map(|x| -2.0 * x);
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    if n > 5.0 {
        a.map(|x| x * 5.0 / n)
    } else {
        a
    }
}

/// Distance between two commands.
pub fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}
