//! Blob validation (`bpt_core::Blob::parse`, through `bpt_rt::Model`): a
//! damaged or hostile blob is always rejected with the typed error that names
//! what is wrong, and nothing panics.
//!
//! The blob under test is TINY (c_emb 4, c1 4, c2 8, n_sa 1, c_qk 4, c_fuse 8,
//! no head; about 2 KB), built here from a programmatic checkpoint with the
//! model contract's tensor names, so the exhaustive sweeps are fast:
//!
//! - every single-bit flip of the whole blob (binary and fp blobs) is
//!   rejected with the error its position implies: magic → `BadMagic`,
//!   version → `UnsupportedVersion`, total_len → `LengthMismatch`, every
//!   other bit → `Checksum`;
//! - every single-bit flip with the CRC recomputed (so the checks behind the
//!   CRC are exercised) never panics, is rejected wherever the bit is in the
//!   header or in a structural field of the layer table, and any blob that
//!   is accepted still describes without panicking;
//! - every truncation, raw or with the header and CRC patched to the new
//!   length, is rejected;
//! - random byte strings (raw, behind a valid header, and with a valid CRC)
//!   are rejected;
//! - structured mutations with the CRC recomputed (hostile header sizes and
//!   offsets, configuration values out of range, layer tables in the wrong
//!   order / kind / sizes / encoding, huge / misaligned / out-of-area section
//!   offsets and lengths, NaN and inf in every kind of section, reserved
//!   fields) each give their specific error;
//! - a blob at a misaligned address is rejected with `Misaligned`;
//! - afterwards the intact blob still loads and gives the same descriptor,
//!   bit for bit, which also matches the float reference.

mod common;

use bpt_convert::checkpoint::Checkpoint;
use bpt_convert::convert::{convert, write_blob, LayerData, Options};
use bpt_core::crc32::crc32;
use bpt_core::format::{self, LayerRecord, HEADER_LEN, RECORD_LEN};
use bpt_core::{Blob, FormatError, ModelConfig, Precision, RealDtype};
use safetensors::tensor::{Dtype, TensorView};
use std::panic::{catch_unwind, AssertUnwindSafe};

// ---------------------------------------------------------------------------
// The tiny model.

/// SplitMix64: a small deterministic generator for weights and mutations.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `[-1, 1)`.
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

const C_EMB: usize = 4;
const C1: usize = 4;
const C2: usize = 8;
const N_SA: usize = 1;
const C_QK: usize = 4;
const C_FUSE: usize = 8;

/// A tiny PCT/BPT state dict (safetensors, f32) with the model contract's names.
fn tiny_checkpoint() -> Vec<u8> {
    let mut rng = Rng(0x5EED_0B1B);
    let mut t: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    let conv = |t: &mut Vec<_>, rng: &mut Rng, name: &str, o: usize, i: usize| {
        let s = 1.0 / (i as f32).sqrt();
        let w = (0..o * i).map(|_| rng.unit() * s).collect();
        t.push((format!("{name}.weight"), vec![o, i], w));
    };
    let vec = |t: &mut Vec<_>, rng: &mut Rng, name: String, c: usize, base: f32, spread: f32| {
        let v = (0..c).map(|_| base + spread * rng.unit()).collect();
        t.push((name, vec![c], v));
    };
    let bn = |t: &mut Vec<_>, rng: &mut Rng, p: &str, c: usize| {
        vec(t, rng, format!("{p}.weight"), c, 1.0, 0.2);
        vec(t, rng, format!("{p}.bias"), c, 0.0, 0.1);
        vec(t, rng, format!("{p}.running_mean"), c, 0.0, 0.1);
        vec(t, rng, format!("{p}.running_var"), c, 1.0, 0.5);
    };
    conv(&mut t, &mut rng, "conv1", C_EMB, 3);
    bn(&mut t, &mut rng, "bn1", C_EMB);
    conv(&mut t, &mut rng, "conv2", C_EMB, C_EMB);
    bn(&mut t, &mut rng, "bn2", C_EMB);
    for (g, ci, co) in [(0, C_EMB, C1), (1, C1, C2)] {
        let p = format!("gather_local_{g}");
        conv(&mut t, &mut rng, &format!("{p}.conv1"), co, 2 * ci);
        bn(&mut t, &mut rng, &format!("{p}.bn1"), co);
        conv(&mut t, &mut rng, &format!("{p}.conv2"), co, co);
        bn(&mut t, &mut rng, &format!("{p}.bn2"), co);
    }
    for k in 1..=2 {
        conv(&mut t, &mut rng, &format!("pt_last.conv{k}"), C2, C2);
        bn(&mut t, &mut rng, &format!("pt_last.bn{k}"), C2);
    }
    for i in 1..=N_SA {
        let p = format!("pt_last.sa{i}");
        conv(&mut t, &mut rng, &format!("{p}.q_conv"), C_QK, C2);
        conv(&mut t, &mut rng, &format!("{p}.v_conv"), C2, C2);
        vec(&mut t, &mut rng, format!("{p}.v_conv.bias"), C2, 0.0, 0.1);
        conv(&mut t, &mut rng, &format!("{p}.trans_conv"), C2, C2);
        vec(
            &mut t,
            &mut rng,
            format!("{p}.trans_conv.bias"),
            C2,
            0.0,
            0.1,
        );
        bn(&mut t, &mut rng, &format!("{p}.after_norm"), C2);
    }
    conv(&mut t, &mut rng, "conv_fuse.0", C_FUSE, (N_SA + 1) * C2);
    bn(&mut t, &mut rng, "conv_fuse.1", C_FUSE);

    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = t
        .into_iter()
        .map(|(n, s, v)| (n, s, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
        .collect();
    let views: Vec<(String, TensorView<'_>)> = bytes
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                TensorView::new(Dtype::F32, s.clone(), b).unwrap(),
            )
        })
        .collect();
    safetensors::serialize(views, None).unwrap()
}

fn tiny_opts(precision: Precision, real_dtype: RealDtype) -> Options {
    Options {
        precision,
        real_dtype,
        s1_points: 16,
        s1_k: 4,
        s2_points: 8,
        s2_k: 4,
        // With random weights and 8 channels, the default 0.5 leaves most
        // {0, 1} activations at 0; 0 keeps the binary network alive.
        act_threshold: 0.0,
        attn_threshold: None,
        ..Options::default()
    }
}

/// The tiny blob, converted in memory.
fn tiny_blob(precision: Precision, real_dtype: RealDtype) -> Vec<u8> {
    let ck = Checkpoint::parse(&tiny_checkpoint()).expect("tiny checkpoint parses");
    let out = convert(&ck, &tiny_opts(precision, real_dtype)).expect("tiny checkpoint converts");
    assert!(out.unused.is_empty(), "unused tensors: {:?}", out.unused);
    out.blob
}

fn tiny_cloud() -> Vec<[f32; 3]> {
    common::cloud("tests/fixtures/clouds/small_uniform_256.npy")
}

// ---------------------------------------------------------------------------
// Blob plumbing.

/// Bytes at an 8-aligned address, mutable in place.
struct Buf {
    words: Vec<u64>,
    len: usize,
}

impl Buf {
    fn new(bytes: &[u8]) -> Buf {
        let mut words = vec![0u64; bytes.len().div_ceil(8) + 1];
        bytemuck::cast_slice_mut::<u64, u8>(&mut words)[..bytes.len()].copy_from_slice(bytes);
        Buf {
            words,
            len: bytes.len(),
        }
    }
    fn bytes(&self) -> &[u8] {
        &bytemuck::cast_slice::<u64, u8>(&self.words)[..self.len]
    }
    fn bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut::<u64, u8>(&mut self.words)[..self.len]
    }
}

/// `Blob::parse` on an aligned copy, with a panic turned into a test failure naming `case`.
fn parse(case: &str, bytes: &[u8]) -> Result<(), FormatError> {
    let buf = Buf::new(bytes);
    parse_in_place(case, buf.bytes())
}

fn parse_in_place(case: &str, bytes: &[u8]) -> Result<(), FormatError> {
    match catch_unwind(AssertUnwindSafe(|| Blob::parse(bytes).map(|_| ()))) {
        Ok(r) => r,
        Err(_) => panic!("{case}: Blob::parse panicked"),
    }
}

fn u32_at(b: &[u8], off: usize) -> u32 {
    u32::from_le_bytes(b[off..off + 4].try_into().unwrap())
}

fn set_u32(b: &mut [u8], off: usize, v: u32) {
    b[off..off + 4].copy_from_slice(&v.to_le_bytes());
}

fn set_f32(b: &mut [u8], off: usize, v: f32) {
    set_u32(b, off, v.to_bits());
}

/// Recomputes the trailing CRC.
fn fix_crc(b: &mut [u8]) {
    let n = b.len();
    let c = crc32(&b[..n - 4]);
    b[n - 4..].copy_from_slice(&c.to_le_bytes());
}

/// A copy of `base` changed by `f`, CRC recomputed.
fn mutated(base: &[u8], f: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let mut b = base.to_vec();
    f(&mut b);
    fix_crc(&mut b);
    b
}

/// Offsets of the header fields.
mod hdr {
    pub const VERSION: usize = 4;
    pub const FLAGS: usize = 6;
    pub const TOTAL_LEN: usize = 8;
    pub const CONFIG_LEN: usize = 12;
    pub const LAYER_COUNT: usize = 16;
    pub const TABLE_OFF: usize = 20;
    pub const DATA_OFF: usize = 24;
    pub const RESERVED: usize = 28;
}

/// Offsets of the fields inside a layer record.
mod rec {
    pub const KIND: usize = 0;
    pub const BLOCK: usize = 1;
    pub const ENCODING: usize = 2;
    pub const BINARIZER: usize = 3;
    pub const C_IN: usize = 4;
    pub const C_OUT: usize = 8;
    pub const WEIGHT_OFF: usize = 12;
    pub const WEIGHT_LEN: usize = 16;
    pub const SCALE_OFF: usize = 20;
    pub const SCALE_LEN: usize = 24;
    pub const SHIFT_OFF: usize = 28;
    pub const SHIFT_LEN: usize = 32;
    pub const ALPHA: usize = 36;
    pub const THRESHOLD: usize = 40;
    pub const RESERVED: usize = 44;
}

/// Where things are in a valid blob.
struct Layout {
    len: usize,
    config_len: usize,
    table_off: usize,
    data_off: usize,
    layers: usize,
}

impl Layout {
    fn of(b: &[u8]) -> Layout {
        Layout {
            len: b.len(),
            config_len: u32_at(b, hdr::CONFIG_LEN) as usize,
            table_off: u32_at(b, hdr::TABLE_OFF) as usize,
            data_off: u32_at(b, hdr::DATA_OFF) as usize,
            layers: u32_at(b, hdr::LAYER_COUNT) as usize,
        }
    }
    /// Offset of field `f` of record `i`.
    fn rec(&self, i: usize, f: usize) -> usize {
        self.table_off + i * RECORD_LEN + f
    }
    fn table_end(&self) -> usize {
        self.table_off + self.layers * RECORD_LEN
    }
}

/// Edits of the layer table of a valid blob: each gives a copy with field `f`
/// (a `rec` offset) of record `i` changed, the CRC recomputed.
struct RecordEdits<'a> {
    blob: &'a [u8],
    layout: Layout,
}

impl<'a> RecordEdits<'a> {
    fn of(blob: &'a [u8]) -> RecordEdits<'a> {
        RecordEdits {
            blob,
            layout: Layout::of(blob),
        }
    }
    /// The intact value of the word field `f` of record `i`.
    fn get(&self, i: usize, f: usize) -> u32 {
        u32_at(self.blob, self.layout.rec(i, f))
    }
    fn byte(&self, i: usize, f: usize, v: u8) -> Vec<u8> {
        mutated(self.blob, |x| x[self.layout.rec(i, f)] = v)
    }
    fn word(&self, i: usize, f: usize, v: u32) -> Vec<u8> {
        mutated(self.blob, |x| set_u32(x, self.layout.rec(i, f), v))
    }
    fn float(&self, i: usize, f: usize, v: f32) -> Vec<u8> {
        mutated(self.blob, |x| set_f32(x, self.layout.rec(i, f), v))
    }
    /// Records `i` and `j` swapped.
    fn swap(&self, i: usize, j: usize) -> Vec<u8> {
        mutated(self.blob, |x| {
            let (a, c) = (self.layout.rec(i, 0), self.layout.rec(j, 0));
            let ri: Vec<u8> = x[a..a + RECORD_LEN].to_vec();
            x.copy_within(c..c + RECORD_LEN, a);
            x[c..c + RECORD_LEN].copy_from_slice(&ri);
        })
    }
}

/// The configuration and layers of a valid blob, to reassemble it differently.
fn disassemble(b: &[u8]) -> (ModelConfig, Vec<LayerData>) {
    let buf = Buf::new(b);
    let blob = Blob::parse(buf.bytes()).expect("valid blob");
    let sec = |off: u32, len: u32| b[off as usize..(off + len) as usize].to_vec();
    let layers = blob
        .records()
        .iter()
        .map(|r| LayerData {
            record: *r,
            weight: sec(r.weight_off, r.weight_len),
            scale: sec(r.scale_off, r.scale_len),
            shift: sec(r.shift_off, r.shift_len),
        })
        .collect();
    (blob.config, layers)
}

/// The layout of `docs/FORMAT.md` around raw configuration bytes (which
/// `write_blob` cannot produce when they are not a valid postcard encoding).
fn assemble(cfg: &[u8], layers: &[LayerData]) -> Vec<u8> {
    let table_off = format::align_up(HEADER_LEN + cfg.len());
    let data_off = format::align_up(table_off + layers.len() * RECORD_LEN);
    let mut data = Vec::new();
    let mut records: Vec<LayerRecord> = Vec::new();
    for l in layers {
        let mut r = l.record;
        let mut place = |s: &[u8]| -> (u32, u32) {
            if s.is_empty() {
                return (0, 0);
            }
            let off = data_off + data.len();
            data.extend_from_slice(s);
            data.resize(format::align_up(data.len()), 0);
            (off as u32, s.len() as u32)
        };
        (r.weight_off, r.weight_len) = place(&l.weight);
        (r.scale_off, r.scale_len) = place(&l.scale);
        (r.shift_off, r.shift_len) = place(&l.shift);
        records.push(r);
    }
    let total = data_off + data.len() + 4;
    let header = format::Header {
        magic: format::MAGIC,
        version: format::VERSION,
        flags: 0,
        total_len: total as u32,
        config_len: cfg.len() as u32,
        layer_count: layers.len() as u32,
        layer_table_off: table_off as u32,
        data_off: data_off as u32,
        reserved: 0,
    };
    let mut out = bytemuck::bytes_of(&header).to_vec();
    out.extend_from_slice(cfg);
    out.resize(table_off, 0);
    for r in &records {
        out.extend_from_slice(bytemuck::bytes_of(r));
    }
    out.resize(data_off, 0);
    out.extend_from_slice(&data);
    out.extend_from_slice(&[0; 4]);
    fix_crc(&mut out);
    out
}

fn postcard_config(c: &ModelConfig) -> Vec<u8> {
    let mut buf = [0u8; format::MAX_CONFIG_LEN];
    postcard::to_slice(c, &mut buf).unwrap().to_vec()
}

/// The blob `base` rebuilt with configuration `cfg` (layers unchanged).
fn with_config(base: &[u8], f: impl FnOnce(&mut ModelConfig)) -> Vec<u8> {
    let (mut cfg, mut layers) = disassemble(base);
    f(&mut cfg);
    write_blob(&cfg, &mut layers).expect("write_blob")
}

/// Checks `parse(bytes)` against a pattern, printing the case and the error.
macro_rules! expect_err {
    ($case:expr, $bytes:expr, $pat:pat $(if $guard:expr)?) => {{
        let case: &str = &$case;
        let got = parse(case, &$bytes);
        assert!(
            matches!(got, Err($pat) $(if $guard)?),
            "{case}: expected {}, got {got:?}",
            stringify!($pat $(if $guard)?)
        );
    }};
}

// ---------------------------------------------------------------------------
// Exhaustive sweeps.

/// The error a single-bit flip at `byte` of an otherwise intact blob must give.
fn flip_error_ok(byte: usize, e: &FormatError) -> bool {
    match byte {
        0..=3 => matches!(e, FormatError::BadMagic),
        4..=5 => matches!(e, FormatError::UnsupportedVersion { .. }),
        8..=11 => matches!(e, FormatError::LengthMismatch { .. }),
        _ => matches!(e, FormatError::Checksum { .. }),
    }
}

fn all_single_bit_flips(blob: &[u8], what: &str) {
    let mut buf = Buf::new(blob);
    let len = blob.len();
    for byte in 0..len {
        for bit in 0..8 {
            buf.bytes_mut()[byte] ^= 1 << bit;
            let got = parse_in_place(&format!("{what}: flip {byte}.{bit}"), buf.bytes());
            match got {
                Err(e) if flip_error_ok(byte, &e) => {}
                other => panic!("{what}: flip of bit {bit} of byte {byte} gave {other:?}"),
            }
            buf.bytes_mut()[byte] ^= 1 << bit;
        }
    }
    assert_eq!(buf.bytes(), blob);
    parse(what, buf.bytes()).expect("intact blob after the sweep");
}

#[test]
fn every_single_bit_flip_is_rejected_binary() {
    let blob = tiny_blob(Precision::Binary, RealDtype::F32);
    assert!(blob.len() < 4096, "the tiny blob is {} bytes", blob.len());
    all_single_bit_flips(&blob, "binary");
}

#[test]
fn every_single_bit_flip_is_rejected_fp_f16_i8() {
    all_single_bit_flips(&tiny_blob(Precision::Fp, RealDtype::F32), "fp");
    all_single_bit_flips(&tiny_blob(Precision::Binary, RealDtype::F16), "f16");
    all_single_bit_flips(&tiny_blob(Precision::Binary, RealDtype::I8), "i8");
}

/// Single-bit flips behind the CRC: the flipped blob gets a valid checksum,
/// so the structural checks must catch it. Every flip in the header, in the
/// padding after the configuration and the table, in the padding bits of a
/// binary weight row, and in the structural fields of the layer table
/// (kind, block, encoding, binarizer, sizes, section lengths, the offset of
/// an empty section, the low 4 bits of other section offsets, reserved) is
/// rejected; flips elsewhere (configuration values, weights, alpha,
/// threshold) may give another valid model, which must then describe
/// without panicking.
#[test]
fn every_single_bit_flip_with_crc_recomputed_is_safe() {
    let points = tiny_cloud();
    for (precision, dtype) in [
        (Precision::Binary, RealDtype::F32),
        (Precision::Fp, RealDtype::F32),
    ] {
        let blob = tiny_blob(precision, dtype);
        let l = Layout::of(&blob);
        // Whether a flip of `bit` of `byte` must be rejected.
        // The padding bits of the binary weight rows: (byte, first padding bit).
        let mut row_padding = std::collections::BTreeMap::new();
        for i in 0..l.layers {
            let r = |f: usize| u32_at(&blob, l.rec(i, f)) as usize;
            if blob[l.rec(i, rec::ENCODING)] != 3 || r(rec::C_IN) % 32 == 0 {
                continue;
            }
            let (c_in, off) = (r(rec::C_IN), r(rec::WEIGHT_OFF));
            let stride = c_in.div_ceil(32);
            for row in 0..r(rec::C_OUT) {
                let last = off + 4 * (row * stride + stride - 1);
                for k in 0..4 {
                    let first = (c_in % 32).saturating_sub(8 * k).min(8);
                    if first < 8 {
                        row_padding.insert(last + k, first);
                    }
                }
            }
        }
        // Whether a flip of `bit` of `byte` must be rejected.
        let must_reject = |byte: usize, bit: usize| -> bool {
            if byte < HEADER_LEN {
                return true;
            }
            // Zero padding after the configuration and after the table.
            if (HEADER_LEN + l.config_len..l.table_off).contains(&byte)
                || (l.table_end()..l.data_off).contains(&byte)
            {
                return true;
            }
            if let Some(&first) = row_padding.get(&byte) {
                return bit >= first;
            }
            if byte < l.table_off || byte >= l.table_end() {
                return false;
            }
            let field = (byte - l.table_off) % RECORD_LEN;
            let record = byte - field;
            match field {
                // kind, block, encoding, binarizer, c_in, c_out
                0..=11 => true,
                // Section offsets: an empty section's must stay 0; otherwise
                // only the low 4 bits (alignment) are sure to be caught, a
                // higher bit may move a section onto another.
                12..=15 | 20..=23 | 28..=31 => {
                    let start = record + (field - 12) / 8 * 8 + 12;
                    u32_at(&blob, start + 4) == 0 || (byte == start && bit < 4)
                }
                // Section lengths and the reserved word.
                16..=19 | 24..=27 | 32..=35 | 44..=47 => true,
                // Alpha, threshold.
                _ => false,
            }
        };
        let mut accepted = 0usize;
        let mut buf = Buf::new(&blob);
        for byte in 0..blob.len() - 4 {
            for bit in 0..8 {
                let b = buf.bytes_mut();
                b[byte] ^= 1 << bit;
                fix_crc(b);
                let case = format!("{precision:?}: flip {byte}.{bit} with CRC fixed");
                let must_reject = must_reject(byte, bit);
                let model = catch_unwind(AssertUnwindSafe(|| {
                    bpt_rt::Model::from_bytes(buf.bytes())
                        .ok()
                        .map(|m| try_describe(&m, &points))
                }))
                .unwrap_or_else(|_| panic!("{case}: panicked"));
                match model {
                    None => {}
                    Some(_) if must_reject => panic!("{case}: accepted"),
                    Some(_) => accepted += 1,
                }
                let b = buf.bytes_mut();
                b[byte] ^= 1 << bit;
            }
        }
        fix_crc(buf.bytes_mut());
        assert_eq!(buf.bytes(), &blob[..]);
        // Most flips in the weights give another valid model; that is expected.
        assert!(accepted > 0);
    }
}

/// Runs `describe` and returns whether it succeeded (errors are fine, panics are not).
fn try_describe(m: &bpt_rt::Model<'_>, points: &[[f32; 3]]) -> bool {
    let n = m.arena_bytes(points.len());
    if n > 64 << 20 {
        return false;
    }
    let mut arena = vec![0u8; n];
    let mut out = vec![0f32; m.d_out()];
    m.describe(points, &mut arena, &mut out).is_ok()
}

#[test]
fn every_truncation_is_rejected() {
    for (precision, dtype) in [
        (Precision::Binary, RealDtype::F32),
        (Precision::Fp, RealDtype::F32),
        (Precision::Binary, RealDtype::I8),
    ] {
        let blob = tiny_blob(precision, dtype);
        let l = Layout::of(&blob);
        for cut in 0..blob.len() {
            let t = &blob[..cut];
            let case = format!("{precision:?}/{dtype:?} cut at {cut}");
            let got = parse(&case, t);
            if cut < HEADER_LEN + 4 {
                assert_eq!(got, Err(FormatError::TooShort { len: cut }), "{case}");
            } else {
                assert_eq!(
                    got,
                    Err(FormatError::LengthMismatch {
                        declared: blob.len(),
                        actual: cut
                    }),
                    "{case}"
                );
                // The same cut with total_len and the CRC patched to agree:
                // the structure behind the CRC must still reject it.
                let mut p = t.to_vec();
                set_u32(&mut p, hdr::TOTAL_LEN, cut as u32);
                fix_crc(&mut p);
                let got = parse(&case, &p);
                let ok = match got {
                    Err(FormatError::BadHeader { .. }) | Err(FormatError::BadConfig) => {
                        cut - 4 < l.data_off
                    }
                    Err(FormatError::SectionOutOfRange { .. }) => cut - 4 >= l.data_off,
                    _ => false,
                };
                assert!(ok, "{case}, header patched: {got:?}");
            }
        }
    }
}

#[test]
fn random_bytes_are_rejected() {
    let mut rng = Rng(42);
    let blob = tiny_blob(Precision::Binary, RealDtype::F32);
    for round in 0..3000 {
        let len = rng.below(4096);
        let mut b: Vec<u8> = (0..len).map(|_| rng.next() as u8).collect();
        let case = format!("random #{round} ({len} bytes)");
        // Raw garbage.
        let got = parse(&case, &b);
        assert!(
            matches!(
                got,
                Err(FormatError::TooShort { .. } | FormatError::BadMagic)
            ) || (b.starts_with(b"BPTM") && got.is_err()),
            "{case}: {got:?}"
        );
        if len < HEADER_LEN + 4 {
            continue;
        }
        // Behind a valid magic, version and length: the checksum catches it.
        b[..6].copy_from_slice(b"BPTM\x01\x00");
        set_u32(&mut b, hdr::TOTAL_LEN, len as u32);
        expect_err!(case, b, FormatError::Checksum { .. });
        // With a valid checksum too, sometimes zeroed reserved fields and the
        // real header of the tiny blob: the structure rejects it.
        if round % 2 == 0 {
            b[hdr::FLAGS..hdr::FLAGS + 2].fill(0);
            set_u32(&mut b, hdr::RESERVED, 0);
        }
        if round % 3 == 0 {
            // A real header, configuration and the first few records, the
            // rest random (records past the fifth are never all right).
            let table_off = Layout::of(&blob).table_off;
            let keep = (len - 4).min(table_off + rng.below(5 * RECORD_LEN));
            b[..keep].copy_from_slice(&blob[..keep]);
            set_u32(&mut b, hdr::TOTAL_LEN, len as u32);
        }
        fix_crc(&mut b);
        let got = parse(&case, &b);
        assert!(
            got.is_err(),
            "{case}: random bytes with a valid CRC accepted"
        );
    }
}

// ---------------------------------------------------------------------------
// Structured mutations with the CRC recomputed.

#[test]
fn hostile_header_fields() {
    let b = tiny_blob(Precision::Binary, RealDtype::F32);
    let l = Layout::of(&b);
    let put = |off: usize, v: u32| mutated(&b, |x| set_u32(x, off, v));
    use FormatError::*;

    expect_err!(
        "version 0",
        mutated(&b, |x| x[hdr::VERSION] = 0),
        UnsupportedVersion { found: 0 }
    );
    expect_err!(
        "version 2",
        mutated(&b, |x| x[hdr::VERSION] = 2),
        UnsupportedVersion { found: 2 }
    );
    expect_err!(
        "flags 1",
        mutated(&b, |x| x[hdr::FLAGS] = 1),
        BadHeader { .. }
    );
    expect_err!(
        "flags 0x8000",
        mutated(&b, |x| x[hdr::FLAGS + 1] = 0x80),
        BadHeader { .. }
    );
    expect_err!("reserved", put(hdr::RESERVED, 1), BadHeader { .. });
    expect_err!(
        "reserved max",
        put(hdr::RESERVED, u32::MAX),
        BadHeader { .. }
    );
    for v in [0, (l.len + 1) as u32, (l.len - 1) as u32, u32::MAX, 1 << 31] {
        let got = parse("total_len", &put(hdr::TOTAL_LEN, v));
        assert_eq!(
            got,
            Err(LengthMismatch {
                declared: v as usize,
                actual: l.len
            }),
            "total_len {v}"
        );
    }
    for v in [0, 257, 4096, u32::MAX, (l.len) as u32] {
        expect_err!(
            format!("config_len {v}"),
            put(hdr::CONFIG_LEN, v),
            BadHeader { .. }
        );
    }
    // A config length off by one: the postcard bytes no longer fit exactly.
    for v in [l.config_len - 1, l.config_len + 1, 1] {
        expect_err!(
            format!("config_len {v}"),
            put(hdr::CONFIG_LEN, v as u32),
            BadConfig
        );
    }
    for v in [0, l.layers as u32 - 1, l.layers as u32 + 1, 22, u32::MAX] {
        expect_err!(
            format!("layer_count {v}"),
            put(hdr::LAYER_COUNT, v),
            BadHeader { .. }
        );
    }
    for v in [
        0,
        32,
        l.table_off as u32 + 4,
        l.table_off as u32 + 16,
        l.table_off as u32 - 16,
        l.data_off as u32,
        0xFFFF_FFF0,
        u32::MAX,
    ] {
        expect_err!(
            format!("layer_table_off {v}"),
            put(hdr::TABLE_OFF, v),
            BadHeader { .. }
        );
    }
    for v in [
        0,
        l.table_off as u32,
        l.data_off as u32 - 16,
        l.data_off as u32 + 4,
        l.data_off as u32 + 16,
        l.len as u32,
        0xFFFF_FFF0,
    ] {
        expect_err!(
            format!("data_off {v}"),
            put(hdr::DATA_OFF, v),
            BadHeader { .. }
        );
    }
    // A blob claiming the layers of 8 attention blocks with the table of one.
    expect_err!(
        "layer table past the blob",
        mutated(&b, |x| {
            set_u32(x, hdr::LAYER_COUNT, format::MAX_LAYERS as u32);
            set_u32(x, hdr::DATA_OFF, 0xFFFF_FFF0);
        }),
        BadHeader { .. }
    );
}

#[test]
fn hostile_configurations() {
    let b = tiny_blob(Precision::Binary, RealDtype::F32);
    let l = Layout::of(&b);
    use FormatError::*;

    // Not a postcard ModelConfig.
    let cfg_at = |i: usize, v: u8| mutated(&b, |x| x[HEADER_LEN + i] = v);
    expect_err!("precision 2", cfg_at(0, 2), BadConfig);
    expect_err!(
        "precision 0x80 (unterminated varint)",
        cfg_at(0, 0x80),
        BadConfig
    );
    expect_err!("real_dtype 3", cfg_at(1, 3), BadConfig);
    // has_head is the byte before the two trailing f32s.
    let head = l.config_len - 9;
    assert_eq!(b[HEADER_LEN + head], 0, "has_head = false in the tiny blob");
    expect_err!("has_head 2", cfg_at(head, 2), BadConfig);
    expect_err!(
        "config all 0xff",
        mutated(&b, |x| x[HEADER_LEN..HEADER_LEN + l.config_len].fill(0xFF)),
        BadConfig
    );
    let (cfg, layers) = disassemble(&b);
    let enc = postcard_config(&cfg);
    assert_eq!(
        assemble(&enc, &layers),
        b,
        "the test's assembler matches write_blob"
    );
    // c_emb as a varint that overflows u32; then an over-long config.
    let mut over = enc.clone();
    over.splice(2..3, [0xFF, 0xFF, 0xFF, 0xFF, 0x1F]);
    expect_err!("c_emb varint > u32", assemble(&over, &layers), BadConfig);
    let mut long = enc.clone();
    long.push(0);
    expect_err!("trailing config byte", assemble(&long, &layers), BadConfig);
    expect_err!(
        "config cut short",
        assemble(&enc[..enc.len() - 1], &layers),
        BadConfig
    );
    let mut huge = enc.clone();
    huge.resize(format::MAX_CONFIG_LEN + 1, 0);
    expect_err!(
        "config of 257 bytes",
        assemble(&huge, &layers),
        BadHeader { .. }
    );

    // Values out of range: InconsistentConfig, before any layer is looked at.
    type Edit = fn(&mut ModelConfig);
    let inconsistent: &[(&str, Edit)] = &[
        ("c_emb 0", |c| c.c_emb = 0),
        ("c1 16385", |c| c.c1 = 16385),
        ("c2 u32::MAX", |c| c.c2 = u32::MAX),
        ("c_qk 0", |c| c.c_qk = 0),
        ("s1_k 0", |c| c.s1_k = 0),
        ("s2_k 0", |c| c.s2_k = 0),
        ("c_fuse 0", |c| c.c_fuse = 0),
        ("d_out 0", |c| c.d_out = 0),
        ("s1_points 0", |c| c.s1_points = 0),
        ("s1_points 65537", |c| c.s1_points = 65537),
        ("s1_points u32::MAX", |c| c.s1_points = u32::MAX),
        ("s2_points 0", |c| c.s2_points = 0),
        ("s2_points > s1_points", |c| c.s2_points = c.s1_points + 1),
        ("s1_k > s1_points", |c| c.s1_k = c.s1_points + 1),
        ("s2_k > s1_points", |c| c.s2_k = c.s1_points + 1),
        ("n_sa 0", |c| c.n_sa = 0),
        ("n_sa 9", |c| c.n_sa = 9),
        ("n_sa u32::MAX", |c| c.n_sa = u32::MAX),
        ("d_out != c_fuse without a head", |c| c.d_out = c.c_fuse + 1),
        ("fuse_slope NaN", |c| c.fuse_slope = f32::NAN),
        ("fuse_slope inf", |c| c.fuse_slope = f32::INFINITY),
        ("act_threshold -inf", |c| {
            c.act_threshold = f32::NEG_INFINITY
        }),
        ("fp with f16 real weights", |c| {
            c.precision = Precision::Fp;
            c.real_dtype = RealDtype::F16
        }),
        ("fp with i8 real weights", |c| {
            c.precision = Precision::Fp;
            c.real_dtype = RealDtype::I8
        }),
    ];
    for (case, f) in inconsistent {
        expect_err!(case, with_config(&b, f), InconsistentConfig { .. });
    }

    // Valid configurations that disagree with the layer table.
    let disagree: &[(&str, Edit, u8)] = &[
        ("c_emb 5", |c| c.c_emb = 5, 0),
        ("c1 5", |c| c.c1 = 5, 2),
        ("c2 16", |c| c.c2 = 16, 4),
        ("c_qk 8", |c| c.c_qk = 8, 8),
        (
            "c_fuse 16 (and d_out)",
            |c| (c.c_fuse, c.d_out) = (16, 16),
            11,
        ),
        (
            "fp precision over binary layers",
            |c| c.precision = Precision::Fp,
            6,
        ),
        (
            "f16 real weights over f32 layers",
            |c| c.real_dtype = RealDtype::F16,
            0,
        ),
        (
            "i8 real weights over f32 layers",
            |c| c.real_dtype = RealDtype::I8,
            0,
        ),
    ];
    for (case, f, index) in disagree {
        expect_err!(case, with_config(&b, f), BadLayerTable { index: i, .. } if i == *index);
    }
    // A layer count the configuration does not imply.
    expect_err!("n_sa 2", with_config(&b, |c| c.n_sa = 2), BadHeader { .. });
    expect_err!(
        "has_head",
        with_config(&b, |c| c.has_head = true),
        BadHeader { .. }
    );
    // Sizes that need no weights are free: another valid model.
    assert_eq!(
        parse("s1_points 17", &with_config(&b, |c| c.s1_points = 17)),
        Ok(())
    );
}

#[test]
fn hostile_layer_tables() {
    use FormatError::*;
    let b = tiny_blob(Precision::Binary, RealDtype::F32);
    let t = RecordEdits::of(&b);
    assert_eq!(t.layout.layers, 12);
    macro_rules! table {
        ($case:expr, $bytes:expr, $index:expr) => {
            expect_err!($case, $bytes, BadLayerTable { index, .. } if index == $index)
        };
    }
    // Order, kind, block.
    table!("Embed1 and Embed2 swapped", t.swap(0, 1), 0);
    table!("SaQ and SaV swapped", t.swap(8, 9), 8);
    table!("Fuse and Pt1 swapped", t.swap(6, 11), 6);
    table!("kind 13", t.byte(11, rec::KIND, 13), 11);
    table!("kind 255", t.byte(5, rec::KIND, 255), 5);
    table!("kind Head in place of Fuse", t.byte(11, rec::KIND, 12), 11);
    table!("block 1 on SaQ of block 0", t.byte(8, rec::BLOCK, 1), 8);
    table!("block 255 on SaT", t.byte(10, rec::BLOCK, 255), 10);
    table!("block 1 on Embed1", t.byte(0, rec::BLOCK, 1), 0);
    // Sizes.
    table!("c_in + 1", t.word(0, rec::C_IN, 4), 0);
    table!("c_in 0", t.word(7, rec::C_IN, 0), 7);
    table!("c_out u32::MAX", t.word(4, rec::C_OUT, u32::MAX), 4);
    table!("c_out 0x8000_0000", t.word(11, rec::C_OUT, 1 << 31), 11);
    // Encodings and binarizers.
    table!("binary Pt1 as real f32", t.byte(6, rec::ENCODING, 0), 6);
    table!("real Embed1 as binary", t.byte(0, rec::ENCODING, 3), 0);
    table!(
        "real Embed1 as f16 in an f32 blob",
        t.byte(0, rec::ENCODING, 1),
        0
    );
    table!("encoding 255", t.byte(10, rec::ENCODING, 255), 10);
    table!(
        "SaT with the step binarizer",
        t.byte(10, rec::BINARIZER, 2),
        10
    );
    table!(
        "Pt1 with the sign binarizer",
        t.byte(6, rec::BINARIZER, 1),
        6
    );
    table!("Fuse with no binarizer", t.byte(11, rec::BINARIZER, 0), 11);
    table!("binarizer 255", t.byte(7, rec::BINARIZER, 255), 7);
    table!(
        "a real layer with a binarizer",
        t.byte(1, rec::BINARIZER, 2),
        1
    );
    // Alpha and threshold.
    expect_err!(
        "alpha NaN",
        t.float(6, rec::ALPHA, f32::NAN),
        NonFinite { index: 6 }
    );
    expect_err!(
        "alpha inf",
        t.float(11, rec::ALPHA, f32::INFINITY),
        NonFinite { index: 11 }
    );
    expect_err!(
        "threshold NaN",
        t.float(8, rec::THRESHOLD, f32::NAN),
        NonFinite { index: 8 }
    );
    expect_err!(
        "threshold -inf on a real layer",
        t.float(0, rec::THRESHOLD, f32::NEG_INFINITY),
        NonFinite { index: 0 }
    );
    table!("negative alpha", t.float(7, rec::ALPHA, -1.0), 7);
    table!("alpha on a real layer", t.float(0, rec::ALPHA, 0.5), 0);
    table!(
        "threshold on a real layer",
        t.float(3, rec::THRESHOLD, 1.0),
        3
    );
    // Reserved.
    table!("reserved 1", t.word(3, rec::RESERVED, 1), 3);
    table!(
        "reserved on the last record",
        t.word(11, rec::RESERVED, u32::MAX),
        11
    );
    // Section lengths.
    table!(
        "weight_len + 16",
        t.word(0, rec::WEIGHT_LEN, t.get(0, rec::WEIGHT_LEN) + 16),
        0
    );
    table!(
        "weight_len - 4",
        t.word(9, rec::WEIGHT_LEN, t.get(9, rec::WEIGHT_LEN) - 4),
        9
    );
    table!(
        "weight_len u32::MAX",
        t.word(3, rec::WEIGHT_LEN, u32::MAX),
        3
    );
    table!("weight_len 0", t.word(6, rec::WEIGHT_LEN, 0), 6);
    table!(
        "scale section on a real f32 layer",
        t.word(1, rec::SCALE_LEN, 16),
        1
    );
    table!(
        "no scale section on a binary layer",
        t.word(7, rec::SCALE_LEN, 0),
        7
    );
    table!(
        "shift_len - 4",
        t.word(6, rec::SHIFT_LEN, t.get(6, rec::SHIFT_LEN) - 4),
        6
    );
    table!(
        "shift_len 0x7fff_fff0",
        t.word(5, rec::SHIFT_LEN, 0x7FFF_FFF0),
        5
    );
}

#[test]
fn hostile_section_offsets() {
    use FormatError::*;
    let b = tiny_blob(Precision::Binary, RealDtype::F32);
    let t = RecordEdits::of(&b);
    let l = &t.layout;
    let last = l.layers - 1;
    let body_end = (l.len - 4) as u32;
    macro_rules! out_of_range {
        ($case:expr, $bytes:expr, $index:expr) => {
            expect_err!($case, $bytes, SectionOutOfRange { index } if index == $index)
        };
    }
    out_of_range!(
        "weight_off 0xFFFF_FFF0",
        t.word(0, rec::WEIGHT_OFF, 0xFFFF_FFF0),
        0
    );
    out_of_range!(
        "weight_off u32::MAX",
        t.word(2, rec::WEIGHT_OFF, u32::MAX),
        2
    );
    out_of_range!(
        "weight_off misaligned by 4",
        t.word(2, rec::WEIGHT_OFF, t.get(2, rec::WEIGHT_OFF) + 4),
        2
    );
    out_of_range!(
        "scale_off misaligned by 1",
        t.word(7, rec::SCALE_OFF, t.get(7, rec::SCALE_OFF) + 1),
        7
    );
    out_of_range!(
        "shift_off misaligned by 8",
        t.word(10, rec::SHIFT_OFF, t.get(10, rec::SHIFT_OFF) + 8),
        10
    );
    out_of_range!(
        "weight_off at the blob end",
        t.word(5, rec::WEIGHT_OFF, l.len as u32 & !15),
        5
    );
    out_of_range!(
        "weight_off 0 (over the header)",
        t.word(1, rec::WEIGHT_OFF, 0),
        1
    );
    out_of_range!(
        "weight_off 16 (over the header)",
        t.word(3, rec::WEIGHT_OFF, 16),
        3
    );
    out_of_range!(
        "weight_off over the layer table",
        t.word(4, rec::WEIGHT_OFF, l.table_off as u32),
        4
    );
    out_of_range!(
        "shift_off just below data_off",
        t.word(0, rec::SHIFT_OFF, l.data_off as u32 - 16),
        0
    );
    // The last section moved by 16 runs into the CRC.
    out_of_range!(
        "last section over the CRC",
        t.word(last, rec::SHIFT_OFF, t.get(last, rec::SHIFT_OFF) + 16),
        last as u8
    );
    assert_eq!(
        t.get(last, rec::SHIFT_OFF) + t.get(last, rec::SHIFT_LEN),
        body_end,
        "the tiny blob ends with the last section"
    );
    // A data area that ends at data_off: every section is outside it.
    out_of_range!(
        "blob cut to its data offset",
        {
            let mut x = b[..l.data_off].to_vec();
            x.extend_from_slice(&[0; 4]);
            let n = x.len() as u32;
            set_u32(&mut x, hdr::TOTAL_LEN, n);
            fix_crc(&mut x);
            x
        },
        0
    );

    // Sections overlapping each other inside the data area: FORMAT.md allows
    // it (read-only views), so this is another valid model, not an error.
    let same = t.word(1, rec::SHIFT_OFF, t.get(0, rec::SHIFT_OFF));
    assert_eq!(parse("Embed2's shift on Embed1's", &same), Ok(()));
}

#[test]
fn non_finite_values_in_sections() {
    use FormatError::*;
    let b = tiny_blob(Precision::Binary, RealDtype::F32);
    let l = Layout::of(&b);
    let section = |blob: &[u8], i: usize, f: usize| u32_at(blob, l.rec(i, f)) as usize;
    for v in [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::from_bits(0x7FC0_0001),
    ] {
        for (i, f, k) in [
            (0, rec::WEIGHT_OFF, 0),  // real f32 weight, first
            (5, rec::WEIGHT_OFF, 63), // real f32 weight, last
            (2, rec::SHIFT_OFF, 1),   // folded bias
            (7, rec::SCALE_OFF, 0),   // binary BN scale
            (11, rec::SHIFT_OFF, 7),  // binary shift, last float of the blob
            (9, rec::SCALE_OFF, 3),
        ] {
            let x = mutated(&b, |x| {
                let off = section(x, i, f) + 4 * k;
                set_f32(x, off, v)
            });
            expect_err!(format!("{v} in layer {i} field {f} value {k}"), x, NonFinite { index } if index == i as u8);
        }
    }
    // f16 real weights: infinities and NaNs.
    let h = tiny_blob(Precision::Binary, RealDtype::F16);
    let lh = Layout::of(&h);
    for bits in [0x7C00u16, 0xFC00, 0x7E00, 0x7C01] {
        for (i, k) in [(0, 0), (3, 15), (5, 63)] {
            let x = mutated(&h, |x| {
                let off = u32_at(x, lh.rec(i, rec::WEIGHT_OFF)) as usize + 2 * k;
                x[off..off + 2].copy_from_slice(&bits.to_le_bytes());
            });
            expect_err!(format!("f16 {bits:#x} in layer {i}"), x, NonFinite { index } if index == i as u8);
        }
    }
    // i8 real weights: any byte is a value, the scales must be finite.
    let q = tiny_blob(Precision::Binary, RealDtype::I8);
    let lq = Layout::of(&q);
    for (i, k) in [(0, 0), (4, 7)] {
        let x = mutated(&q, |x| {
            let off = u32_at(x, lq.rec(i, rec::SCALE_OFF)) as usize + 4 * k;
            set_f32(x, off, f32::NAN);
        });
        expect_err!(format!("i8 scale NaN in layer {i}"), x, NonFinite { index } if index == i as u8);
    }
    // fp blob: a transformer weight.
    let p = tiny_blob(Precision::Fp, RealDtype::F32);
    let lp = Layout::of(&p);
    let x = mutated(&p, |x| {
        let off = u32_at(x, lp.rec(10, rec::WEIGHT_OFF)) as usize + 4 * 5;
        set_f32(x, off, f32::INFINITY);
    });
    expect_err!("fp SaT weight inf", x, NonFinite { index: 10 });
}

#[test]
fn misaligned_address_is_rejected() {
    let b = tiny_blob(Precision::Binary, RealDtype::F32);
    let mut words = vec![0u64; b.len() / 8 + 2];
    let raw = bytemuck::cast_slice_mut::<u64, u8>(&mut words);
    for shift in 0..8 {
        raw[shift..shift + b.len()].copy_from_slice(&b);
        let view = &raw[shift..shift + b.len()];
        let got = parse_in_place(&format!("at +{shift}"), view);
        if shift % 4 == 0 {
            // FORMAT.md: the blob must start on a 4-byte boundary.
            assert_eq!(got, Ok(()), "4-aligned copy at +{shift}");
        } else {
            assert_eq!(got, Err(FormatError::Misaligned), "copy at +{shift}");
        }
    }
    // Misalignment is reported before anything else, even for garbage.
    assert_eq!(
        parse_in_place("garbage at +1", &raw[1..9]),
        Err(FormatError::Misaligned)
    );
}

/// The validation above happened on copies: the intact blob still loads, and
/// its descriptor is the same as before, bit for bit, and matches the float
/// reference.
#[test]
fn intact_blob_still_loads_and_describes() {
    let points = tiny_cloud();
    for precision in [Precision::Binary, Precision::Fp] {
        let b = tiny_blob(precision, RealDtype::F32);
        let buf = Buf::new(&b);
        let m = bpt_rt::Model::from_bytes(buf.bytes()).expect("intact blob loads");
        let first = common::describe(&m, &points);
        // Run the damage of the other tests on copies, then describe again.
        for byte in (0..b.len()).step_by(7) {
            let mut x = b.clone();
            x[byte] ^= 0x10;
            assert!(parse("damaged copy", &x).is_err());
        }
        let again = common::describe(&m, &points);
        let bits = |d: &[f32]| d.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&first), bits(&again));
        let buf2 = Buf::new(&b);
        let m2 = bpt_rt::Model::from_bytes(buf2.bytes()).unwrap();
        assert_eq!(bits(&common::describe(&m2, &points)), bits(&first));
        assert_eq!(first.len(), C_FUSE);
        assert!(first.iter().all(|v| v.is_finite()));
        let r = bpt_convert::reference::describe(m.blob(), &points);
        let err = common::rel_l2(&first, &r);
        assert!(
            err <= 1e-5,
            "{precision:?}: rel L2 {err:e} against the float reference"
        );
        // The descriptor depends on the cloud (a dead model would pass otherwise).
        let other = common::describe(
            &m,
            &common::cloud("tests/fixtures/clouds/small_scene_256.npy"),
        );
        assert!(
            common::rel_l2(&first, &other) > 1e-3,
            "{precision:?}: descriptor ignores the cloud: {first:?} {other:?}"
        );
    }
}

// ---------------------------------------------------------------------------
// Rules of docs/FORMAT.md that these tests found unenforced (fixed in
// bpt-core since; kept as regression tests). Each of these blobs has a valid
// CRC, so only a crafted blob (or a converter bug) can carry them.

/// FORMAT.md, binary encoding: "padding bits 0". The sign (xor) popcount form
/// relies on it (`bpt_core::bits`: "padding bits past len are always zero, so
/// the popcount forms need no masking"): before the fix, padding bits set in
/// SaT's rows were accepted and silently changed the descriptor.
#[test]
fn spec_gap_binary_padding_bits_must_be_zero() {
    let b = tiny_blob(Precision::Binary, RealDtype::F32);
    let l = Layout::of(&b);
    for i in 6..l.layers {
        let c_in = u32_at(&b, l.rec(i, rec::C_IN)) as usize;
        assert_ne!(c_in % 32, 0, "the tiny model has padding bits");
        let x = mutated(&b, |x| {
            let off = u32_at(x, l.rec(i, rec::WEIGHT_OFF)) as usize;
            let w = u32_at(x, off) | 1 << 31;
            set_u32(x, off, w);
        });
        let got = parse(&format!("padding bit in layer {i}"), &x);
        assert!(got.is_err(), "layer {i}: a padding bit set is accepted");
    }
}

/// FORMAT.md: "A section of length 0 has offset 0."
#[test]
fn spec_gap_empty_section_offset_must_be_zero() {
    let b = tiny_blob(Precision::Binary, RealDtype::F32);
    let l = Layout::of(&b);
    let x = mutated(&b, |x| set_u32(x, l.rec(0, rec::SCALE_OFF), 0xFFFF_FFF0));
    assert!(parse("scale_off of an empty section", &x).is_err());
}

/// FORMAT.md: the padding after the configuration and after the layer table is zero.
#[test]
fn spec_gap_padding_bytes_must_be_zero() {
    let b = tiny_blob(Precision::Binary, RealDtype::F32);
    let l = Layout::of(&b);
    assert!(HEADER_LEN + l.config_len < l.table_off);
    let x = mutated(&b, |x| x[HEADER_LEN + l.config_len] = 0xAA);
    assert!(parse("config padding", &x).is_err());
}
