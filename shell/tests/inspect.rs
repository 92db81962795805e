//! `p2m inspect` end to end: the real binary on the shipped sample clouds and on broken
//! inputs.

use std::path::{Path, PathBuf};
use std::process::Command;

fn p2m() -> Command {
    Command::new(env!("CARGO_BIN_EXE_p2m"))
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("p2m-inspect-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn read_npy(path: &Path) -> (Vec<u64>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    (shape, npy.into_vec::<f32>().unwrap())
}

fn run_ok(cloud: &Path, out: &Path, extra: &[&str]) -> String {
    let o = p2m()
        .args(["inspect", "--cloud"])
        .arg(cloud)
        .args(["--position", "0,0,2", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

fn run_err(args: &[&str]) -> String {
    let o = p2m().args(args).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "stdout: {}", String::from_utf8_lossy(&o.stdout));
    let err = String::from_utf8(o.stderr).unwrap();
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err:?}");
    err
}

#[test]
fn writes_the_three_stage_outputs() {
    let out = tmp("ascii");
    let text = run_ok(&repo().join("fixtures/clouds/sample.pcd"), &out, &[]);
    assert!(text.contains("8000 points"), "{text}");
    let (s, fine) = read_npy(&out.join("fine_distances.npy"));
    assert_eq!(s, [108, 18]);
    assert!(fine.iter().all(|d| *d > 0.0 && *d <= 10.0));
    assert!(fine.iter().filter(|d| **d < 10.0).count() > 100, "the sample scene has obstacles");
    let (s, map) = read_npy(&out.join("distance_map.npy"));
    assert_eq!(s, [36, 6]);
    // The distance map is the min-pool of the fine grid, mapped to (d_max - d)/d_max.
    for i in 0..36 {
        for j in 0..6 {
            let mut m = 10.0f32;
            for h in 3 * i..3 * i + 3 {
                for v in 3 * j..3 * j + 3 {
                    m = m.min(fine[h * 18 + v]);
                }
            }
            assert_eq!(map[i * 6 + j], (10.0 - m) / 10.0);
        }
    }
    let (s, frame) = read_npy(&out.join("flow_frame.npy"));
    assert_eq!(s, [96, 16]);
    assert!(frame.iter().all(|g| (0.0..=255.0).contains(g)));
}

#[test]
fn png_shows_the_three_stages() {
    let out = tmp("png");
    run_ok(&repo().join("fixtures/clouds/sample.pcd"), &out, &["--png"]);
    let dec = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(out.join("stages.png")).unwrap(),
    ));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    // 18 x 8 + 6 x 24 + 16 x 9 rows, two 4-pixel gaps; 864 columns.
    assert_eq!((info.width, info.height), (864, 144 + 144 + 144 + 8));
    // Not blank: the sample's obstacles show up in more than one colour.
    let px: std::collections::HashSet<&[u8]> = buf.chunks(3).collect();
    assert!(px.len() > 10, "{} colours", px.len());
}

#[test]
fn ascii_and_binary_clouds_give_identical_outputs() {
    let (a, b) = (tmp("a"), tmp("b"));
    run_ok(&repo().join("fixtures/clouds/sample.pcd"), &a, &[]);
    run_ok(&repo().join("fixtures/clouds/sample_binary.pcd"), &b, &[]);
    for f in ["fine_distances.npy", "distance_map.npy", "flow_frame.npy"] {
        assert_eq!(std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap(), "{f}");
    }
}

#[test]
fn attitude_rotates_the_grid() {
    // Yaw by 90 degrees: what was ahead is now to the left, 27 azimuth bins further.
    let (a, b) = (tmp("yaw0"), tmp("yaw90"));
    let cloud = repo().join("fixtures/clouds/sample.pcd");
    run_ok(&cloud, &a, &[]);
    run_ok(&cloud, &b, &["--attitude", "0.70710677,0,0,0.70710677"]);
    let (_, f0) = read_npy(&a.join("fine_distances.npy"));
    let (_, f1) = read_npy(&b.join("fine_distances.npy"));
    let mut same = 0;
    let mut total = 0;
    for h in 0..108 {
        for v in 0..18 {
            let d0 = f0[h * 18 + v];
            let d1 = f1[((h + 27) % 108) * 18 + v];
            if d0 < 10.0 {
                total += 1;
                if (d0 - d1).abs() < 0.01 {
                    same += 1;
                }
            }
        }
    }
    assert!(same * 10 > total * 9, "{same} of {total}");
}

#[test]
fn broken_inputs_give_one_line_and_exit_2() {
    let d = tmp("bad");
    let bad = d.join("bad.pcd");
    std::fs::write(&bad, "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3\n1 oops 3\n").unwrap();
    let out = d.join("o");
    let o = out.to_str().unwrap();
    let e = run_err(&["inspect", "--cloud", bad.to_str().unwrap(), "--out", o]);
    assert!(e.contains("bad.pcd: line 11: value 2 ('oops') is not a number"), "{e}");

    let trunc = d.join("trunc.pcd");
    let mut bytes = std::fs::read(repo().join("fixtures/clouds/sample_binary.pcd")).unwrap();
    bytes.truncate(bytes.len() - 7);
    std::fs::write(&trunc, bytes).unwrap();
    let e = run_err(&["inspect", "--cloud", trunc.to_str().unwrap(), "--out", o]);
    assert!(e.contains("trunc.pcd: byte offset") && e.contains("truncated"), "{e}");

    let e = run_err(&["inspect", "--cloud", "/nonexistent/x.pcd", "--out", o]);
    assert!(e.contains("/nonexistent/x.pcd") && e.contains("No such file"), "{e}");

    let cloud = repo().join("fixtures/clouds/sample.pcd");
    let c = cloud.to_str().unwrap();
    let e = run_err(&["inspect", "--cloud", c, "--position", "nan,0,0", "--out", o]);
    assert!(e.contains("--position") && e.contains("not a finite number"), "{e}");
    let e = run_err(&["inspect", "--cloud", c, "--attitude", "0,0,0,0", "--out", o]);
    assert!(e.contains("not a unit quaternion"), "{e}");
    let e = run_err(&["inspect", "--cloud", c, "--out", o, "--no-such-flag"]);
    assert!(e.contains("--no-such-flag"), "{e}");
    assert!(!out.join("fine_distances.npy").exists());
}

#[test]
fn help_explains_every_flag() {
    let o = p2m().args(["inspect", "--help"]).output().unwrap();
    assert!(o.status.success());
    let h = String::from_utf8(o.stdout).unwrap();
    for flag in
        ["--cloud", "--position", "--attitude", "--mount-rotation", "--mount-offset", "--out"]
    {
        assert!(h.contains(flag), "{flag} missing from --help");
    }
}
