//! Mid-360 control frames (discovery, configuration, inquiry, push) and their payload
//! parsers, both behind the checked frame and on raw bytes (so the fuzzer reaches the
//! payload parsers without forging CRCs). Nothing may panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2m_proto::livox::wire::{self, ControlFrame};

fn payload(d: &[u8]) {
    if let Ok(kv) = wire::kv_entries(d) {
        for e in kv {
            if let Ok((_, v)) = e {
                let _ = wire::parse_host_ipcfg(v);
            }
        }
    }
    let _ = wire::inquire_keys(d);
    if let Ok((_, kv)) = wire::inquire_ack_entries(d) {
        kv.for_each(drop);
    }
    let _ = wire::configure_ack(d);
    let _ = wire::Discovery::parse(d);
}

fuzz_target!(|data: &[u8]| {
    if let Ok(f) = ControlFrame::new_checked(data) {
        let _ = (f.seq(), f.cmd_id(), f.kind(), f.sender_type());
        payload(f.data());
        // A frame that checks re-encodes to itself.
        let mut out = [0u8; wire::CONTROL_MAX_LEN];
        let n =
            wire::write_control(&mut out, f.seq(), f.cmd_id(), f.kind(), f.sender_type(), f.data())
                .expect("a checked frame fits");
        // (The reserved bytes are written as zeros.)
        if data[12..18].iter().all(|&b| b == 0) {
            assert_eq!(&out[..n], &data[..n]);
        }
    }
    payload(data);
});
