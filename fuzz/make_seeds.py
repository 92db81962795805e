#!/usr/bin/env python3
"""Writes the seed inputs of the Livox and MAVLink fuzz targets into fuzz/seeds/<target>/:
valid frames built from the protocol reference (livox-mid360.md section 5.2's vectors,
a Cartesian-high point packet and an IMU packet with their CRCs) and the real MAVLink 2
frames of fixtures/captures/. Run from the repository root:

    python3 fuzz/make_seeds.py
    cd fuzz && RUSTC_BOOTSTRAP=1 cargo fuzz run -O livox_data corpus/livox_data seeds/livox_data -- -runs=1000000
"""
import os
import struct
import zlib

root = os.path.dirname(os.path.abspath(__file__))


def out(target, name, data):
    d = os.path.join(root, "seeds", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


def data_packet(data_type, n, sample, cnt, ts):
    body = struct.pack("<Q", ts) + b"".join(sample(i) for i in range(n))
    head = struct.pack("<BHHHHBBB", 0, 36 + len(body) - 8, 95 * 50, n, cnt, 0, data_type, 0) + bytes(12)
    return head + struct.pack("<I", zlib.crc32(body)) + body


points = data_packet(1, 96, lambda i: struct.pack("<iiiBB", 1000 + i, -20 * i, 500, i, 0), 7, 10**9)
imu = data_packet(0, 1, lambda i: struct.pack("<6f", 0.01, -0.02, 0.0, 0.0, 0.0, 1.0), 3, 10**9)
assert len(points) == 1380 and len(imu) == 60
framed = lambda *ds: b"".join(struct.pack("<H", len(d)) + d for d in ds)
out("livox_data", "points", framed(points, points, imu))
out("livox_data", "two-in-order", framed(points, points[:7] + struct.pack("<H", 8) + points[9:]))

vectors = [
    "AA 00 18 00 01 00 00 00 00 00 00 00 00 00 00 00 00 00 A9 1F 00 00 00 00",
    "AA 00 21 00 02 00 00 00 00 01 00 00 00 00 00 00 00 00 96 A5 6F D5 E7 AD 01 00 00 00 1A 00 01 00 01",
    "AA 00 1E 00 03 00 00 00 01 01 00 00 00 00 00 00 00 00 B6 AD A0 56 7C C1 01 00 00 00 06 80",
    "AA 00 28 00 04 00 00 00 00 01 00 00 00 00 00 00 00 00 50 17 25 29 65 E6 01 00 00 00 06 00 08 00 C0 A8 01 32 ED DB EC DB",
]
for i, v in enumerate(vectors):
    out("livox_control", f"spec-{i}", bytes(int(h, 16) for h in v.split()))

# The capture's TCP payloads (pcapng, DLT_NULL, IPv4, TCP), concatenated.
cap = open(os.path.join(root, "..", "fixtures", "captures", "px4_fc_mavlink2_tcp_judep90.pcapng"), "rb").read()
stream, i = b"", 0
while i + 8 <= len(cap):
    btype, blen = struct.unpack_from("<II", cap, i)
    if btype == 6:
        caplen = struct.unpack_from("<I", cap, i + 20)[0]
        pkt = cap[i + 28:i + 28 + caplen][4:]
        ihl = (pkt[0] & 15) * 4
        tcp = pkt[ihl:]
        stream += tcp[(tcp[12] >> 4) * 4:]
    i += blen
assert stream and stream[0] == 0xFD
out("mavlink_input", "px4-capture", stream)
out("mavlink_input", "px4-capture-odometry", b"\x01" + stream)
print("seeds written to", os.path.join(root, "seeds"))

# The model loader: each shipped file intact (through the edit path, so every check after
# the checksum is reached), one edit of each, and the flow file as raw bytes.
out("model_loader", "policy-intact", b"\x01")
out("model_loader", "flow-intact", b"\x02")
out("model_loader", "flow-one-table-edit", b"\x02\x00" + struct.pack("<IB", 64 + 44, 7))
out("model_loader", "flow-shuffled", b"\x03\x00" + struct.pack("<IB", 0, 3))
out("model_loader", "flow-raw", b"\x00" + open(os.path.join(root, "..", "models", "flow.p2mm"), "rb").read())
# The range-flow policy (bit 3 of the mode byte, 4 input channels): intact and with conv1's
# shape edited (its second dimension, in the first table entry).
out("model_loader", "policy-range-intact", b"\x09")
out("model_loader", "policy-range-conv1-shape", b"\x09\x00" + struct.pack("<IB", 64 + 48, 5))
# The range-flow network (bit 3 of the mode byte): intact and with one table edit.
out("model_loader", "flow-range-intact", b"\x0a")
out("model_loader", "flow-range-one-table-edit", b"\x0a\x00" + struct.pack("<IB", 64 + 44, 7))
