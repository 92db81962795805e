//! The SITL: the unchanged `p2m fly` binary flies the simulator through real protocols (the
//! emulated Mid-360 on loopback UDP, the emulated PX4 on a socat pty pair), and every fault
//! of the flight runtime's issue is injected through it. Needs socat (`.ci/test` installs
//! it). The flights run one at a time (two cores).

mod common;

use common::*;

/// Fault tests inject their fault here, s after the world starts.
const FAULT_AT_S: f64 = 2.0;
/// The first setpoint that must be the brake: the fault, the 100 ms staleness limit, the
/// packets of the last tick (20 ms), one tick to notice and one of slack.
const BRAKE_BY_S: f64 = FAULT_AT_S + 0.1 + 0.06;
/// How far a braking setpoint may be from the core's brake law on the velocity last
/// reported (the runtime's state may be a tick older: 5 m/s^2 over 20 ms, doubled).
const BRAKE_TOL_M_S2: f64 = 0.5;

/// What the goal flight, the fault flights and the flood ask of `[realtime]`, as deployed
/// (docs/deployment.md): the loop's thread under SCHED_FIFO on the first core, the memory
/// locked. Where the kernel refuses it they fly without it; the goal flight asserts which.
/// Without it, on this 2-core VM in a slow hour, the corrupted-packet and wrong-source
/// flights missed 10-16 deadlines in 685-703 ticks (the limit is 1 %), the flood 126 in
/// 10 089.
const REALTIME: &str = "\n[realtime]\npriority = 20\nlock_memory = true\ncpu = 0\n";

fn good_flight(name: &str, n: u16, faults: &[&str]) -> Outcome {
    good_flight_with(name, n, faults, None)
}

/// A flight to the goal; `extra` is added to the configuration.
fn good_flight_with(name: &str, n: u16, faults: &[&str], extra: Option<&str>) -> Outcome {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut r = rig(name, n);
    let (px4, fc) = r.pty();
    let mut args = vec![
        "--row",
        GOOD_ROW,
        "--seed",
        GOOD_SEED,
        "--pilot-offboard-after",
        "0",
        "--duration",
        "30",
    ];
    args.extend_from_slice(faults);
    r.sitl(Some(&px4), &fc, &args);
    if let Some(text) = extra {
        r.add_to_config(text);
    }
    let rec = r.dir.join("flight.mcap").display().to_string();
    let mut o = r.fly(&["--exit-after-goal", "0.5", "--duration", "32", "--record", &rec], 40);
    o.mcap = std::fs::read(&rec).ok();
    o
}

fn fault_flight(name: &str, n: u16, fault: &[&str]) -> Outcome {
    fault_flight_with(name, n, fault, false, "")
}

/// The paper-layout policy on the int8 flow network, as a flight configuration names it.
const PAPER_MODELS: &str = "\n[models]\npolicy = \"models/paper/policy.p2mm\"\n";

/// A short flight with a fault; `engage`: `p2m fly --engage` asks for OFFBOARD (after 1 s
/// of setpoints) instead of the SITL's pilot switching at once; `extra` is added to the
/// configuration.
fn fault_flight_with(name: &str, n: u16, fault: &[&str], engage: bool, extra: &str) -> Outcome {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut r = rig(name, n);
    let (px4, fc) = r.pty();
    let mut args = vec!["--row", GOOD_ROW, "--seed", GOOD_SEED, "--duration", "4.5"];
    if !engage {
        args.extend_from_slice(&["--pilot-offboard-after", "0"]);
    }
    args.extend_from_slice(fault);
    r.sitl(Some(&px4), &fc, &args);
    r.add_to_config(&format!("{REALTIME}{extra}"));
    let mut fly = vec!["--duration", "5.5"];
    if engage {
        fly.push("--engage");
    }
    r.fly(&fly, 20)
}

fn assert_clean_flight(o: &Outcome) {
    assert!(o.fly_ok, "p2m fly failed:\n{}", o.fly_log);
    let sp = setpoints(&o.sitl);
    assert!(sp.len() > 100, "only {} setpoints", sp.len());
    assert!(
        sp.iter().all(|s| s.3),
        "every setpoint is acceleration-only LOCAL_NED to 1/1 and finite"
    );
    let ticks = o.fly["ticks"].as_u64().unwrap_or(0);
    let misses = o.fly["deadline_misses"].as_u64().unwrap_or(u64::MAX);
    assert!(misses * 100 <= ticks, "{misses} deadline misses in {ticks} ticks");
}

/// Asserts every setpoint after `from_s` is the brake on the velocity the autopilot
/// reported, and that the policy flew (some setpoints were not the brake) before `until_s`.
fn assert_brakes_after(o: &Outcome, from_s: f64, until_s: f64) {
    let sp = setpoints(&o.sitl);
    let after: Vec<_> = sp.iter().filter(|s| s.0 >= from_s).collect();
    assert!(
        after.len() > 10,
        "the runtime kept streaming after the fault ({} setpoints)",
        after.len()
    );
    for s in &after {
        let d = dist(s.1, brake(s.2));
        assert!(
            d <= BRAKE_TOL_M_S2,
            "at {:.2} s the command {:?} is not the brake {:?} (off by {d:.2})",
            s.0,
            s.1,
            brake(s.2)
        );
    }
    let flew =
        sp.iter().filter(|s| s.0 > 0.3 && s.0 < until_s && dist(s.1, brake(s.2)) > 1.0).count();
    assert!(flew > 10, "the policy flew before the fault ({flew} non-brake setpoints)");
}

fn assert_told(o: &Outcome, what: &str) {
    let t = texts(&o.sitl);
    assert!(t.iter().any(|x| x.1.contains(what)), "no STATUSTEXT about {what:?}: {t:?}");
    assert!(
        o.fly_log.contains(&format!("failsafe: {what}")),
        "no log line about {what:?}:\n{}",
        o.fly_log
    );
}

#[test]
fn sitl_flies_a_benchmark_trial_to_the_goal() {
    let o = good_flight_with("goal", 0, &[], Some(REALTIME));
    assert_eq!(
        o.sitl["outcome"], "success",
        "the flight: {}\nfly said:\n{}",
        o.sitl["outcome"], o.fly_log
    );
    assert_clean_flight(&o);
    assert_eq!(o.fly["goal_reached"], true);
    // The shipped policy flies on motion by association with rigid bodies over 7 ticks (no
    // int8 network), and says so.
    assert_eq!(o.fly["flow"], "association-rigid-7", "{}", o.fly);
    assert!(o.fly["flow_kernels"].is_null(), "{}", o.fly);
    assert!(o.fly_log.contains("the flow stage is association-rigid-7"), "{}", o.fly_log);
    let ap = &o.sitl["autopilot"];
    assert!(ap["onboard_heartbeats"].as_u64().unwrap_or(0) >= 5, "1 Hz heartbeats");
    assert!(ap["obstacle_messages"].as_u64().unwrap_or(0) >= 50, "OBSTACLE_DISTANCE at 10 Hz");
    assert!(texts(&o.sitl).iter().any(|t| t.1.contains("goal reached")), "the pilot is told");
    assert!(lidar(&o.fly, "points_accepted") > 10 * 2000, "the Mid-360 stream arrived");
    // The MCAP recording: a tick record and a distance image for every tick.
    let mcap = o.mcap.as_deref().expect("--record wrote the file");
    let ticks = o.fly["ticks"].as_u64().unwrap_or(0);
    let n = mcap::MessageStream::new(mcap)
        .expect("readable")
        .filter(|m| m.as_ref().is_ok_and(|m| m.channel.topic == "/p2m/tick"))
        .count();
    let dropped = o.fly["record_dropped"].as_u64().unwrap_or(u64::MAX);
    assert_eq!(n as u64 + dropped, ticks, "{n} tick records, {dropped} dropped, {ticks} ticks");
    assert_eq!(dropped, 0);
    // `[realtime]`: what the kernel says the loop ran under, or each refusal, logged.
    let rt = &o.fly["realtime"];
    let refused: Vec<&str> = rt["refused"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_str()).collect())
        .unwrap_or_default();
    assert!(o.fly_log.contains("realtime: the loop runs under"), "{}", o.fly_log);
    for r in &refused {
        assert!(o.fly_log.contains(&format!("{r}; flying without it")), "logged: {r}");
    }
    let asked = |key: &str| !refused.iter().any(|r| r.starts_with(key));
    if asked("realtime.priority") {
        assert_eq!((rt["scheduler"].as_str(), rt["priority"].as_i64()), (Some("fifo"), Some(20)));
    } else {
        assert_ne!(rt["scheduler"], "fifo");
    }
    if asked("realtime.cpu") {
        assert_eq!(rt["cpus"], serde_json::json!([0]));
    }
    let locked = rt["memory_locked_kb"].as_u64().unwrap_or(0);
    if asked("realtime.lock_memory") {
        let rss = o.fly["rss_kb"][2].as_u64().unwrap_or(u64::MAX);
        assert!(locked >= rss, "{locked} kB locked, {rss} kB resident at the last tick");
    } else {
        assert_eq!(locked, 0);
    }
}

#[test]
fn sitl_a_required_realtime_setting_that_is_refused_stops_before_the_first_setpoint() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut r = rig("rt-required", 8);
    let (px4, fc) = r.pty();
    r.sitl(
        Some(&px4),
        &fc,
        &["--row", GOOD_ROW, "--seed", GOOD_SEED, "--pilot-offboard-after", "0", "--duration", "3"],
    );
    // Core 1023 is on no machine this runs on: the pinning is refused.
    r.add_to_config("\n[realtime]\npriority = 20\ncpu = 1023\nrequired = true\n");
    let (ok, log, sitl) = r.fly_status(&["--duration", "3"], 5);
    assert!(!ok, "p2m fly flew:\n{log}");
    assert!(
        log.contains("realtime.cpu: pinning the loop to core 1023 refused")
            && log.contains("realtime.required = true"),
        "the refusal and the key are named:\n{log}"
    );
    // The SITL's world, and its 3 s, start at the first setpoint: with none it never ends.
    assert!(
        sitl.is_none(),
        "the SITL ran its world: {} setpoints were sent",
        setpoints(sitl.as_ref().unwrap_or(&serde_json::Value::Null)).len()
    );
}

#[test]
fn sitl_fault_lidar_stream_stops() {
    // Flown with the paper-layout policy on the int8 flow network, whose kernels the
    // flight names in its summary and its log (the other flights fly the shipped policy on
    // association with rigid bodies).
    let fault = ["--fault-lidar-stop", &FAULT_AT_S.to_string()];
    let o = fault_flight_with("lidar-stop", 1, &fault, false, PAPER_MODELS);
    assert!(o.fly_ok, "p2m fly kept running and stopped cleanly:\n{}", o.fly_log);
    assert_eq!(o.fly["flow"], "models/flow.p2mm", "{}", o.fly);
    let k =
        p2m::flow_kernels::choice("auto").unwrap().unwrap_or_else(p2m_core::qflow::Kernels::best);
    assert_eq!(o.fly["flow_kernels"], k.name(), "{}", o.fly);
    assert!(o.fly_log.contains(&format!("runs the {k} kernels")), "{}", o.fly_log);
    assert_brakes_after(&o, BRAKE_BY_S, FAULT_AT_S);
    assert_told(&o, "LiDAR stale");
    assert!(
        failsafe(&o.fly, "LiDAR stale").is_some_and(|f| f.1 > 50),
        "counted: {}",
        o.fly["failsafes"]
    );
}

#[test]
fn sitl_fault_state_stream_stops() {
    let o = fault_flight("state-stop", 2, &["--fault-state-stop", &FAULT_AT_S.to_string()]);
    assert!(o.fly_ok, "{}", o.fly_log);
    assert_told(&o, "state stale");
    assert!(failsafe(&o.fly, "state stale").is_some(), "counted: {}", o.fly["failsafes"]);
    // The brake runs on the last velocity advanced through the vehicle's response to what
    // was sent since: it decays, it never flies the vehicle back on an old velocity.
    let sp = setpoints(&o.sitl);
    let after: Vec<_> = sp.iter().filter(|s| s.0 >= BRAKE_BY_S).collect();
    assert!(after.len() > 10);
    let first = after[0].1;
    let n = |a: [f64; 3]| dist(a, [0.0; 3]);
    assert!(after.iter().all(|s| n(s.1) <= 5.0 + 1e-3), "clamped");
    assert!(
        dist(first, brake(after[0].2)) <= BRAKE_TOL_M_S2,
        "the brake on the last velocity: {first:?}"
    );
    let late: Vec<_> = after.iter().filter(|s| s.0 >= FAULT_AT_S + 2.0).collect();
    assert!(
        !late.is_empty() && late.iter().all(|s| n(s.1) < 0.1 * n(first).max(1.0)),
        "decays to hover: {:?}",
        late.first()
    );
}

#[test]
fn sitl_fault_pilot_leaves_offboard() {
    // p2m itself engaged (--engage); after the pilot leaves it must not ask again.
    let o = fault_flight_with(
        "leave-offboard",
        3,
        &["--fault-leave-offboard", &FAULT_AT_S.to_string()],
        true,
        "",
    );
    assert!(o.fly_ok, "{}", o.fly_log);
    assert_brakes_after(&o, FAULT_AT_S + 0.04, FAULT_AT_S);
    assert_told(&o, "left OFFBOARD");
    let modes: Vec<_> = o.sitl["autopilot"]["commands"]
        .as_array()
        .map(|a| a.iter().filter(|c| c[0] == "MAV_CMD_DO_SET_MODE").collect())
        .unwrap_or_default();
    assert_eq!(modes.len(), 1, "one OFFBOARD request, none after the pilot left: {modes:?}");
}

#[test]
fn sitl_fault_corrupted_packets_are_dropped() {
    let o = good_flight("corrupt", 4, &["--fault-corrupt", "0.01"]);
    assert_clean_flight(&o);
    let (bad, sent) = (lidar(&o.fly, "crc_mismatch"), o.sitl["corrupted"].as_u64().unwrap_or(0));
    assert!(sent > 50, "1 % of about 25 000 packets were corrupted ({sent})");
    assert!(
        bad <= sent && bad * 10 >= sent * 9,
        "{bad} CRC mismatches counted of {sent} corrupted"
    );
    assert_eq!(o.sitl["outcome"], "success", "flew on: {}", o.fly_log);
}

#[test]
fn sitl_fault_forged_packets_from_a_wrong_address_are_ignored() {
    let o = good_flight("wrong-source", 5, &["--fault-wrong-source", "0"]);
    assert_clean_flight(&o);
    let (refused, sent) = (lidar(&o.fly, "wrong_source"), o.sitl["forged"].as_u64().unwrap_or(0));
    assert!(
        sent > 1000 && refused * 10 >= sent * 9 && refused <= sent,
        "{refused} refused of {sent} forged"
    );
    // The forged packets put a wall 1 m ahead: had one been used, the flight would differ.
    assert_eq!(o.sitl["outcome"], "success", "flew on: {}", o.fly_log);
}

#[test]
fn sitl_fault_packet_flood_keeps_deadlines_and_memory_flat() {
    // 10 000 ticks (over 200 s) with every packet sent 10 times; the pilot never engages,
    // so the vehicle hovers while the whole tick runs on every packet kept. One flight at a
    // time, like the others: beside it, a short flight's 1 % deadline budget was one stall
    // of 200 ms (CI: 10 misses in 687 ticks while the flood ran).
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut r = rig("flood", 6);
    let (px4, fc) = r.pty();
    r.sitl(
        Some(&px4),
        &fc,
        &["--row", GOOD_ROW, "--seed", GOOD_SEED, "--duration", "203", "--fault-flood", "10"],
    );
    r.add_to_config(REALTIME);
    let o = r.fly(&["--duration", "202"], 30);
    assert!(o.fly_ok, "{}", o.fly_log);
    let ticks = o.fly["ticks"].as_u64().unwrap_or(0);
    let misses = o.fly["deadline_misses"].as_u64().unwrap_or(u64::MAX);
    assert!(ticks >= 10_000, "{ticks} ticks");
    assert!(misses * 100 <= ticks, "{misses} deadline misses in {ticks} ticks under the flood");
    let (dup, ok) = (lidar(&o.fly, "duplicates"), lidar(&o.fly, "points_accepted"));
    assert!(ok > 190 * 2000 && dup >= 8 * ok, "{dup} duplicates dropped, {ok} accepted");
    let lost = lidar(&o.fly, "lost");
    assert!(lost * 100 <= ok, "{lost} packets lost (every copy) of {ok}");
    // Flat: after the first 10 s (queues, histograms and caches warm) no sample, taken
    // every 10 s and at the last tick, is more than 1 MB above the 10 s one.
    let rss = &o.fly["rss_kb"];
    let at10 = rss[1].as_u64().unwrap_or(0);
    let mut later: Vec<u64> = o.fly["rss_trace_kb"]
        .as_array()
        .map(|a| a.iter().skip(2).filter_map(|v| v.as_u64()).collect())
        .unwrap_or_default();
    later.push(rss[2].as_u64().unwrap_or(u64::MAX));
    let top = later.iter().copied().max().unwrap_or(u64::MAX);
    assert!(
        at10 > 0 && later.len() >= 20 && top <= at10 + 1024,
        "memory after 10 s {at10} kB, later {later:?} kB"
    );
}

/// The commands a recording says the flight sent: (tick, acceleration, reason) by tick.
fn recorded_commands(mcap: &[u8]) -> Vec<(u64, [f32; 3], Option<String>)> {
    let mut out: Vec<_> = mcap::MessageStream::new(mcap)
        .expect("readable")
        .filter_map(|m| m.ok())
        .filter(|m| m.channel.topic == "/p2m/tick")
        .map(|m| {
            let v: serde_json::Value = serde_json::from_slice(&m.data).expect("a tick record");
            let c = &v["command"];
            // JSON holds each f32's shortest decimal: read back through f64, it is the
            // same f32.
            let f = |i: usize| c[i].as_f64().expect("a number") as f32;
            (
                v["tick"].as_u64().expect("tick"),
                [f(0), f(1), f(2)],
                v["reason"].as_str().map(str::to_string),
            )
        })
        .collect();
    out.sort_by_key(|c| c.0);
    out
}

#[test]
fn sitl_a_fault_flights_recording_replays_to_the_same_commands_bit_for_bit() {
    // One flight with three faults: 1 % of point packets corrupted throughout, the LiDAR
    // lost at 2 s, the state at 3 s (the brake then runs on the dead-reckoned velocity).
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut r = rig("replay", 9);
    let (px4, fc) = r.pty();
    let faults = ["--fault-corrupt", "0.01", "--fault-lidar-stop", "2", "--fault-state-stop", "3"];
    let mut args = vec![
        "--row",
        GOOD_ROW,
        "--seed",
        GOOD_SEED,
        "--duration",
        "4.5",
        "--pilot-offboard-after",
        "0",
    ];
    args.extend_from_slice(&faults);
    r.sitl(Some(&px4), &fc, &args);
    r.add_to_config(REALTIME);
    let rec = r.dir.join("flight.mcap");
    let o = r.fly(&["--duration", "5.5", "--record", &rec.display().to_string()], 20);
    assert!(o.fly_ok, "{}", o.fly_log);
    assert_eq!(o.fly["record_dropped"], 0, "every tick recorded");
    let flown = recorded_commands(&std::fs::read(&rec).expect("the recording"));
    assert_eq!(flown.len() as u64, o.fly["ticks"].as_u64().unwrap_or(0));
    let braked = |why: &str| flown.iter().filter(|c| c.2.as_deref() == Some(why)).count();
    assert!(
        braked("LiDAR stale") > 10 && braked("state stale") > 10,
        "the recording has braking ticks of both losses: {}",
        o.fly["failsafes"]
    );
    assert!(lidar(&o.fly, "crc_mismatch") > 0, "corrupted packets were refused");

    let out = r.dir.join("replay");
    let replay = std::process::Command::new(env!("CARGO_BIN_EXE_p2m"))
        .current_dir(root())
        .arg("replay")
        .arg(&rec)
        .arg("--config")
        .arg(r.dir.join("fly.toml"))
        .arg("--out")
        .arg(&out)
        .output()
        .expect("p2m replay");
    let said = String::from_utf8_lossy(&replay.stdout).to_string()
        + &String::from_utf8_lossy(&replay.stderr);
    assert!(replay.status.success(), "{said}");
    assert!(said.contains("every command identical to the flight's"), "{said}");
    // The replay's commands, read from its own output, against the flight's, bit for bit.
    let npy = std::fs::read(out.join("command.npy")).expect("command.npy");
    let cmds: Vec<f32> = npyz::NpyFile::new(&npy[..]).expect("npy").into_vec().expect("f32");
    assert_eq!(cmds.len(), 3 * flown.len(), "a command for every recorded tick");
    for (c, (tick, sent, why)) in cmds.chunks_exact(3).zip(&flown) {
        assert_eq!(
            c.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            sent.map(f32::to_bits),
            "tick {tick} ({why:?}): replayed {c:?}, flown {sent:?}"
        );
    }
    let sum: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).expect("summary"))
            .expect("json");
    assert_eq!(sum["recording"]["differing"], 0);
    assert_eq!(sum["recording"]["missing_ticks"], 0);
    assert_eq!(sum["recording"]["compared"].as_u64(), Some(flown.len() as u64));
}
