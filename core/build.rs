//! `P2M_PORTABLE_KERNELS=1` sets `p2m_portable`: the flow network's pair kernels
//! (`src/qflow/pairs.rs`) even where the target has AVX-512 VNNI, which otherwise runs the
//! quad kernels of `src/qquad.rs` (chosen by the compiler's own `target_feature` cfg).

fn main() {
    println!("cargo::rustc-check-cfg=cfg(p2m_portable)");
    println!("cargo::rerun-if-env-changed=P2M_PORTABLE_KERNELS");
    if std::env::var("P2M_PORTABLE_KERNELS").is_ok_and(|v| v == "1") {
        println!("cargo::rustc-cfg=p2m_portable");
    }
}
