//! BPT's kernel shapes, shared by `benches/kernels.rs` and `examples/peak.rs`.

/// `(name, xor?, bits per row, outputs, rows)` of BPT's binary layers.
#[allow(dead_code)]
pub const BINARY_SHAPES: [(&str, bool, usize, usize, usize); 6] = [
    ("pt_v_conv_256-256_and", false, 256, 256, 256),
    ("q_conv_256-64_and", false, 256, 64, 256),
    ("energy_QQt_64b-256_xor", true, 64, 256, 256),
    ("R_VtA_256b-256_and", false, 256, 256, 256),
    ("trans_conv_256-256_xor", true, 256, 256, 256),
    ("conv_fuse_1280-1024_and", false, 1280, 1024, 64),
];

/// `(rows, c_in, c_out)` of the real-valued layers.
#[allow(dead_code)]
pub const GEMM_SHAPES: [(usize, usize, usize); 12] = [
    (32, 3, 64),
    (32, 64, 64),
    (32, 128, 128),
    (32, 64, 128),
    (32, 256, 256),
    (32, 128, 256),
    (32, 256, 64),
    (256, 128, 128),
    (256, 256, 256),
    (1, 128, 128),
    (1, 1024, 256),
    (1, 1280, 1024),
];
