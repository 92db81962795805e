//! The fast-path cfgs, written once: `p2m_fast_x86` where the target is x86_64 and
//! `p2m_fast_arm` where it is aarch64, unless `P2M_PORTABLE_KERNELS=1` at build time, which
//! pins the flow network to the portable pair kernels and the vectorised stages to the
//! build's baseline (no CPUID, no fast family compiled: for firmware that wants one code
//! path). Which path runs is decided at run time (`qflow::Kernels`, `isa.rs`).

fn main() {
    println!("cargo::rustc-check-cfg=cfg(p2m_fast_x86)");
    println!("cargo::rustc-check-cfg=cfg(p2m_fast_arm)");
    println!("cargo::rerun-if-env-changed=P2M_PORTABLE_KERNELS");
    let pinned = std::env::var("P2M_PORTABLE_KERNELS").is_ok_and(|v| v == "1");
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    match arch.as_str() {
        "x86_64" if !pinned => println!("cargo::rustc-cfg=p2m_fast_x86"),
        "aarch64" if !pinned => println!("cargo::rustc-cfg=p2m_fast_arm"),
        _ => {}
    }
}
