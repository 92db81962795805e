//! What the `p2m fly` binary sends, decoded by pymavlink (an independent MAVLink
//! implementation, from PyPI) playing PX4 on the pty; the emulated Mid-360 of `p2m sitl`
//! (without its own autopilot) gives it LiDAR. Python with pymavlink and pyserial comes from
//! `P2M_PYTHON` (`.ci/test` sets it) or `python3`.

mod common;

use std::process::Command;

use common::*;

#[test]
fn sitl_pymavlink_decodes_what_the_binary_sends() {
    let py = std::env::var("P2M_PYTHON").unwrap_or_else(|_| "python3".into());
    let probe = Command::new(&py).args(["-c", "import pymavlink, serial"]).output();
    assert!(
        probe.as_ref().is_ok_and(|o| o.status.success()),
        "{py} needs pymavlink and pyserial (pip install pymavlink pyserial; .ci/test installs them)"
    );
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut r = rig("pymavlink", 7);
    let (px4, fc) = r.pty();
    r.sitl(None, &fc, &["--row", GOOD_ROW, "--seed", GOOD_SEED, "--duration", "9"]);
    let script = root().join("shell/tests/px4_peer.py");
    // The trial's start: the emulated sensor scans from there and the peer reports it.
    let start = "0,-15,2";
    let ready = r.dir.join("peer-ready");
    let peer = Command::new(&py)
        .arg(&script)
        .arg(&px4)
        .arg(start)
        .arg("7")
        .arg(&ready)
        // The first round of rate requests (two messages) goes unanswered: fly asks again.
        .arg("2")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the pymavlink peer");
    // pyserial flushes the port's input when it opens it: fly starts after that.
    let t = std::time::Instant::now();
    while !ready.exists() {
        assert!(t.elapsed().as_secs() < 30, "the pymavlink peer did not open {}", px4.display());
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let fly = r.fly_only(&["--duration", "6"]);
    let out = peer.wait_with_output().expect("peer");
    let report = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "pymavlink found problems: {report}\n{}\nfly said:\n{fly}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(report.trim()).expect("the peer's JSON report");
    assert!(v["setpoints"].as_u64().unwrap_or(0) >= 250, "{report}");
    assert!(
        v["moving_setpoints"].as_u64().unwrap_or(0) >= 50,
        "the policy flew, not only the brake: {report}"
    );
    assert!(v["seen"]["HEARTBEAT"].as_u64().unwrap_or(0) >= 4, "{report}");
    assert!(
        v["seen"]["COMMAND_LONG"].as_u64().unwrap_or(0) >= 4,
        "message intervals requested, and again when unanswered: {report}"
    );
    assert!(fly.contains("asking again (attempt 2)"), "fly said:\n{fly}");
    assert!(!fly.contains("attempt 3"), "one accepted answer ends the requests:\n{fly}");
    assert!(
        v["texts"].as_array().is_some_and(|t| t.iter().any(|x| x == "p2m: policy flying")),
        "{report}"
    );
}
