//! Picks the flow network's fast kernels: `p2m_vnni` (the channel-quad kernels of
//! `src/qquad.rs`) where the target has AVX-512 VNNI, unless `P2M_PORTABLE_KERNELS=1`.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(p2m_vnni)");
    println!("cargo::rerun-if-env-changed=P2M_PORTABLE_KERNELS");
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    let features = std::env::var("CARGO_CFG_TARGET_FEATURE").unwrap_or_default();
    let has = |f: &str| features.split(',').any(|x| x == f);
    let portable = std::env::var("P2M_PORTABLE_KERNELS").is_ok_and(|v| v == "1");
    if arch == "x86_64" && has("avx512f") && has("avx512bw") && has("avx512vnni") && !portable {
        println!("cargo::rustc-cfg=p2m_vnni");
    }
}
