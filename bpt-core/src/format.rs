//! The model blob: layout constants, the layer table and the validated,
//! zero-copy [`Blob`] view. The byte-level specification is `docs/FORMAT.md`.
//!
//! ```text
//! 0      Header (32 bytes, little-endian)
//! 32     ModelConfig, postcard-encoded (config_len bytes)
//! ...    zero padding to 16
//! T      layer_count x LayerRecord (48 bytes each)
//! ...    zero padding to 16
//! D      sections, each 16-byte aligned, zero padding between them
//! L-4    CRC-32 of bytes [0, L-4)
//! ```

use crate::bits;
use crate::config::{ModelConfig, Precision, RealDtype, MAX_SA};
use crate::crc32::crc32;
use crate::error::FormatError;
use bytemuck::{Pod, Zeroable};

#[cfg(target_endian = "big")]
compile_error!(
    "bpt-core reads little-endian blobs in place and supports little-endian targets only"
);

/// The four bytes every blob starts with.
pub const MAGIC: [u8; 4] = *b"BPTM";
/// The format version this crate writes and reads.
pub const VERSION: u16 = 1;
/// Size of the fixed header.
pub const HEADER_LEN: usize = 32;
/// Alignment of the layer table and of every section, relative to the blob start.
pub const SECTION_ALIGN: usize = 16;
/// Largest encoded configuration accepted.
pub const MAX_CONFIG_LEN: usize = 256;
/// Size of one [`LayerRecord`].
pub const RECORD_LEN: usize = core::mem::size_of::<LayerRecord>();
/// Largest number of layer records: 8 fixed layers, 3 per attention block, fuse, head.
pub const MAX_LAYERS: usize = 8 + 3 * MAX_SA + 2;

/// Rounds `x` up to a multiple of [`SECTION_ALIGN`].
pub const fn align_up(x: usize) -> usize {
    x.div_ceil(SECTION_ALIGN) * SECTION_ALIGN
}

/// The fixed header at offset 0.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq, Eq)]
pub struct Header {
    /// [`MAGIC`].
    pub magic: [u8; 4],
    /// [`VERSION`].
    pub version: u16,
    /// Reserved, zero.
    pub flags: u16,
    /// Length of the whole blob including the trailing CRC.
    pub total_len: u32,
    /// Length of the postcard configuration that follows the header.
    pub config_len: u32,
    /// Number of layer records.
    pub layer_count: u32,
    /// Offset of the layer table.
    pub layer_table_off: u32,
    /// Offset of the first section; every section lies in `[data_off, total_len - 4)`.
    pub data_off: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// Which layer of the network a record holds (its order in the table is fixed).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum LayerKind {
    /// `conv1` + `bn1` of the embedding (3 -> c_emb).
    Embed1 = 0,
    /// `conv2` + `bn2` of the embedding.
    Embed2 = 1,
    /// `gather_local_0.conv1` + `bn1` (2 c_emb -> c1).
    Local0A = 2,
    /// `gather_local_0.conv2` + `bn2`.
    Local0B = 3,
    /// `gather_local_1.conv1` + `bn1` (2 c1 -> c2).
    Local1A = 4,
    /// `gather_local_1.conv2` + `bn2`.
    Local1B = 5,
    /// `pt_last.conv1` + `bn1`.
    Pt1 = 6,
    /// `pt_last.conv2` + `bn2`.
    Pt2 = 7,
    /// `pt_last.sa{i}.q_conv` (= k_conv).
    SaQ = 8,
    /// `pt_last.sa{i}.v_conv`.
    SaV = 9,
    /// `pt_last.sa{i}.trans_conv` + `after_norm`.
    SaT = 10,
    /// `conv_fuse.0` + `conv_fuse.1`.
    Fuse = 11,
    /// `head`.
    Head = 12,
}

/// How a record's weights are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Encoding {
    /// f32, `[c_in][c_out]` (transposed), bias in the shift section.
    RealF32 = 0,
    /// f16, `[c_in][c_out]`, bias (f32) in the shift section.
    RealF16 = 1,
    /// i8, `[c_in][c_out]`, f32 scale per output channel, f32 bias.
    RealI8 = 2,
    /// Sign bits of `W - mean(W)`, `[c_out][words(c_in)]` u32 words; f32
    /// BatchNorm scale and shift per output channel.
    Binary = 3,
}

/// How a binary layer binarizes its input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Binarizer {
    /// Real input (real layers).
    None = 0,
    /// `sign(x)`, `x >= 0` is `+1`.
    Sign = 1,
    /// `H(x) = 1 if x >= threshold else 0`.
    Step = 2,
}

/// One entry of the layer table (little-endian, 48 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable, PartialEq)]
pub struct LayerRecord {
    /// [`LayerKind`] code.
    pub kind: u8,
    /// Attention block index (0-based) for `SaQ`/`SaV`/`SaT`, else 0.
    pub block: u8,
    /// [`Encoding`] code.
    pub encoding: u8,
    /// [`Binarizer`] code.
    pub binarizer: u8,
    /// Input channels.
    pub c_in: u32,
    /// Output channels.
    pub c_out: u32,
    /// Offset of the weight section.
    pub weight_off: u32,
    /// Length of the weight section in bytes.
    pub weight_len: u32,
    /// Offset of the scale section (binary: BN scale; i8: dequantisation scale).
    pub scale_off: u32,
    /// Length of the scale section in bytes (0 if none).
    pub scale_len: u32,
    /// Offset of the shift section (binary: folded shift; real: folded bias).
    pub shift_off: u32,
    /// Length of the shift section in bytes.
    pub shift_len: u32,
    /// Binary layers: `alpha = mean |W|` of the latent weight. Real: 0.
    pub alpha: f32,
    /// Binary layers with a step binarizer: its threshold. Else 0.
    pub threshold: f32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// The layer the table must hold at position `index`, with its sizes, for `cfg`.
/// Returns `None` past the last layer.
pub fn expected_layer(cfg: &ModelConfig, index: usize) -> Option<(LayerKind, u8, u32, u32)> {
    use LayerKind::*;
    let (e, c1, c2) = (cfg.c_emb, cfg.c1, cfg.c2);
    let fixed = [
        (Embed1, 3, e),
        (Embed2, e, e),
        (Local0A, 2 * e, c1),
        (Local0B, c1, c1),
        (Local1A, 2 * c1, c2),
        (Local1B, c2, c2),
        (Pt1, c2, c2),
        (Pt2, c2, c2),
    ];
    if let Some(&(k, i, o)) = fixed.get(index) {
        return Some((k, 0, i, o));
    }
    let sa_end = fixed.len() + 3 * cfg.n_sa as usize;
    if index < sa_end {
        let r = index - fixed.len();
        let block = (r / 3) as u8;
        return Some(match r % 3 {
            0 => (SaQ, block, c2, cfg.c_qk),
            1 => (SaV, block, c2, c2),
            _ => (SaT, block, c2, c2),
        });
    }
    match index - sa_end {
        0 => Some((Fuse, 0, cfg.z_channels() as u32, cfg.c_fuse)),
        1 if cfg.has_head => Some((Head, 0, cfg.c_fuse, cfg.d_out)),
        _ => None,
    }
}

/// Number of layer records a blob with `cfg` holds.
pub fn layer_count(cfg: &ModelConfig) -> usize {
    8 + 3 * cfg.n_sa as usize + 1 + usize::from(cfg.has_head)
}

/// Whether the layer of `kind` is binary under `precision`.
pub fn is_binary(kind: LayerKind, precision: Precision) -> bool {
    use LayerKind::*;
    precision == Precision::Binary && matches!(kind, Pt1 | Pt2 | SaQ | SaV | SaT | Fuse)
}

/// The binarizer a binary layer of `kind` uses (model contract, "Binary linear").
pub fn binarizer_of(kind: LayerKind) -> Binarizer {
    match kind {
        LayerKind::SaT => Binarizer::Sign,
        _ => Binarizer::Step,
    }
}

/// Byte lengths `(weight, scale, shift)` of a layer's sections.
pub fn section_lens(encoding: Encoding, c_in: usize, c_out: usize) -> (usize, usize, usize) {
    match encoding {
        Encoding::RealF32 => (4 * c_in * c_out, 0, 4 * c_out),
        Encoding::RealF16 => (2 * c_in * c_out, 0, 4 * c_out),
        Encoding::RealI8 => (c_in * c_out, 4 * c_out, 4 * c_out),
        Encoding::Binary => (4 * c_out * bits::words(c_in), 4 * c_out, 4 * c_out),
    }
}

/// The encoding the real layers of `cfg` use.
pub fn real_encoding(dtype: RealDtype) -> Encoding {
    match dtype {
        RealDtype::F32 => Encoding::RealF32,
        RealDtype::F16 => Encoding::RealF16,
        RealDtype::I8 => Encoding::RealI8,
    }
}

/// Weights of a real layer, stored `[c_in][c_out]`.
#[derive(Clone, Copy, Debug)]
pub enum RealWeights<'a> {
    /// f32 values.
    F32(&'a [f32]),
    /// IEEE binary16 bit patterns.
    F16(&'a [u16]),
    /// i8 values times `scale[o]` for output channel `o`.
    I8 {
        /// Quantised values.
        q: &'a [i8],
        /// One scale per output channel.
        scale: &'a [f32],
    },
}

impl<'a> RealWeights<'a> {
    /// The weights of input channels `start .. start + count` (rows of the
    /// `[c_in][c_out]` layout); empty if out of range.
    pub fn input_rows(&self, start: usize, count: usize, c_out: usize) -> RealWeights<'a> {
        let r = start * c_out..(start + count) * c_out;
        match *self {
            RealWeights::F32(w) => RealWeights::F32(w.get(r).unwrap_or(&[])),
            RealWeights::F16(w) => RealWeights::F16(w.get(r).unwrap_or(&[])),
            RealWeights::I8 { q, scale } => RealWeights::I8 {
                q: q.get(r).unwrap_or(&[]),
                scale,
            },
        }
    }
}

/// A real-valued 1x1 conv with BatchNorm folded: `y = W x + bias`.
#[derive(Clone, Copy, Debug)]
pub struct RealLayer<'a> {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Weights, `[c_in][c_out]`.
    pub w: RealWeights<'a>,
    /// Folded bias, `c_out` values.
    pub bias: &'a [f32],
}

impl Default for RealLayer<'_> {
    fn default() -> Self {
        RealLayer {
            c_in: 0,
            c_out: 0,
            w: RealWeights::F32(&[]),
            bias: &[],
        }
    }
}

/// A binary linear: `y = scale[o] * (alpha * beta * dot(x_b, w_b[o])) + shift[o]`.
#[derive(Clone, Copy, Debug)]
pub struct BinaryLayer<'a> {
    /// Input channels (bits per weight row).
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Words per packed weight row: `bits::words(c_in)`.
    pub stride: usize,
    /// Sign bits of `W - mean(W)`, `c_out` rows of `stride` words.
    pub bits: &'a [u32],
    /// `mean |W|` of the latent weight.
    pub alpha: f32,
    /// Threshold of the step binarizer (unused for sign inputs).
    pub threshold: f32,
    /// How the input is binarized.
    pub binarizer: Binarizer,
    /// BatchNorm scale per output channel (1 where the layer has no BN).
    pub scale: &'a [f32],
    /// BatchNorm shift (bias folded in) per output channel.
    pub shift: &'a [f32],
}

impl Default for BinaryLayer<'_> {
    fn default() -> Self {
        BinaryLayer {
            c_in: 0,
            c_out: 0,
            stride: 0,
            bits: &[],
            alpha: 0.0,
            threshold: 0.0,
            binarizer: Binarizer::Step,
            scale: &[],
            shift: &[],
        }
    }
}

/// The three linears of one offset-attention block.
#[derive(Clone, Copy, Debug, Default)]
pub struct SaLayers<L> {
    /// `q_conv` (= `k_conv`), no bias.
    pub q: L,
    /// `v_conv`, with bias.
    pub v: L,
    /// `trans_conv` + `after_norm`.
    pub t: L,
}

/// The layers of the transformer module and conv_fuse, binary or real.
#[derive(Clone, Copy, Debug, Default)]
pub struct TransformerLayers<L> {
    /// `pt_last.conv1`, `pt_last.conv2`.
    pub pt: [L; 2],
    /// The attention blocks; the first `n_sa` are used.
    pub sa: [SaLayers<L>; MAX_SA],
    /// `conv_fuse`.
    pub fuse: L,
}

/// The transformer module in the blob's precision.
#[derive(Clone, Copy, Debug)]
#[allow(clippy::large_enum_variant)] // both variants are large; the blob view is built once
pub enum Transformer<'a> {
    /// BPT.
    Binary(TransformerLayers<BinaryLayer<'a>>),
    /// PCT (full precision).
    Fp(TransformerLayers<RealLayer<'a>>),
}

/// A validated blob: every view below is a checked, zero-copy borrow.
#[derive(Clone, Copy, Debug)]
pub struct Blob<'a> {
    /// The configuration from the header.
    pub config: ModelConfig,
    /// Embedding `conv1`, `conv2`.
    pub embed: [RealLayer<'a>; 2],
    /// Grouping stages: `[stage][conv a, conv b]`.
    pub local: [[RealLayer<'a>; 2]; 2],
    /// Transformer module and conv_fuse.
    pub transformer: Transformer<'a>,
    /// The optional head.
    pub head: Option<RealLayer<'a>>,
    /// The blob's bytes.
    pub bytes: &'a [u8],
}

fn read_u32(b: &[u8], off: usize) -> u32 {
    let mut w = [0u8; 4];
    if let Some(s) = b.get(off..off + 4) {
        w.copy_from_slice(s);
    }
    u32::from_le_bytes(w)
}

/// Checks the fixed header, the length and the CRC.
pub fn parse_header(bytes: &[u8]) -> Result<Header, FormatError> {
    if bytes.len() < HEADER_LEN + 4 {
        return Err(FormatError::TooShort { len: bytes.len() });
    }
    if bytes[0..4] != MAGIC {
        return Err(FormatError::BadMagic);
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version != VERSION {
        return Err(FormatError::UnsupportedVersion { found: version });
    }
    let h = Header {
        magic: MAGIC,
        version,
        flags: u16::from_le_bytes([bytes[6], bytes[7]]),
        total_len: read_u32(bytes, 8),
        config_len: read_u32(bytes, 12),
        layer_count: read_u32(bytes, 16),
        layer_table_off: read_u32(bytes, 20),
        data_off: read_u32(bytes, 24),
        reserved: read_u32(bytes, 28),
    };
    if h.total_len as usize != bytes.len() {
        return Err(FormatError::LengthMismatch {
            declared: h.total_len as usize,
            actual: bytes.len(),
        });
    }
    let body = bytes.len() - 4;
    let stored = read_u32(bytes, body);
    let computed = crc32(&bytes[..body]);
    if stored != computed {
        return Err(FormatError::Checksum { stored, computed });
    }
    if h.flags != 0 || h.reserved != 0 {
        return Err(FormatError::BadHeader {
            what: "reserved field not zero",
        });
    }
    Ok(h)
}

struct Sections<'a> {
    bytes: &'a [u8],
    data: core::ops::Range<usize>,
}

impl<'a> Sections<'a> {
    fn get(&self, off: u32, len: u32, want: usize, index: u8) -> Result<&'a [u8], FormatError> {
        let (off, len) = (off as usize, len as usize);
        let err = FormatError::SectionOutOfRange { index };
        if len != want {
            return Err(FormatError::BadLayerTable {
                index,
                what: "section length differs from the layer's sizes",
            });
        }
        if len == 0 {
            // An empty section has offset 0 (docs/FORMAT.md).
            return if off == 0 { Ok(&[]) } else { Err(err) };
        }
        let end = off.checked_add(len).ok_or(err)?;
        if off % SECTION_ALIGN != 0 || off < self.data.start || end > self.data.end {
            return Err(err);
        }
        self.bytes.get(off..end).ok_or(err)
    }

    fn f32s(&self, off: u32, len: u32, want: usize, index: u8) -> Result<&'a [f32], FormatError> {
        let s: &[f32] = cast(self.get(off, len, want, index)?)?;
        if s.iter().any(|v| !v.is_finite()) {
            return Err(FormatError::NonFinite { index });
        }
        Ok(s)
    }
}

fn cast<T: Pod>(b: &[u8]) -> Result<&[T], FormatError> {
    bytemuck::try_cast_slice(b).map_err(|_| FormatError::Misaligned)
}

fn f16_is_finite(h: u16) -> bool {
    h & 0x7C00 != 0x7C00
}

impl<'a> Blob<'a> {
    /// Validates `bytes` completely (header, CRC, configuration, layer table,
    /// every section's bounds, alignment and finiteness) and returns the view.
    /// After this, no access through the view can fail or panic.
    pub fn parse(bytes: &'a [u8]) -> Result<Blob<'a>, FormatError> {
        if !(bytes.as_ptr() as usize).is_multiple_of(4) {
            return Err(FormatError::Misaligned);
        }
        let h = parse_header(bytes)?;
        let config_len = h.config_len as usize;
        if config_len == 0 || config_len > MAX_CONFIG_LEN {
            return Err(FormatError::BadHeader {
                what: "config length",
            });
        }
        let cfg_bytes =
            bytes
                .get(HEADER_LEN..HEADER_LEN + config_len)
                .ok_or(FormatError::BadHeader {
                    what: "config length",
                })?;
        let (config, rest): (ModelConfig, &[u8]) =
            postcard::take_from_bytes(cfg_bytes).map_err(|_| FormatError::BadConfig)?;
        if !rest.is_empty() {
            return Err(FormatError::BadConfig);
        }
        config.validate()?;
        let n_layers = layer_count(&config);
        if h.layer_count as usize != n_layers {
            return Err(FormatError::BadHeader {
                what: "layer count disagrees with the configuration",
            });
        }
        let table_off = h.layer_table_off as usize;
        if table_off != align_up(HEADER_LEN + config_len) {
            return Err(FormatError::BadHeader {
                what: "layer table offset",
            });
        }
        let table_end = table_off + n_layers * RECORD_LEN;
        let data_off = h.data_off as usize;
        let body_end = bytes.len() - 4;
        if data_off != align_up(table_end) || data_off > body_end {
            return Err(FormatError::BadHeader {
                what: "data offset",
            });
        }
        let zero =
            |r: core::ops::Range<usize>| bytes.get(r).is_some_and(|b| b.iter().all(|&x| x == 0));
        if !zero(HEADER_LEN + config_len..table_off) || !zero(table_end..data_off) {
            return Err(FormatError::BadHeader {
                what: "padding not zero",
            });
        }
        let table: &[LayerRecord] = cast(bytes.get(table_off..table_end).ok_or(
            FormatError::BadHeader {
                what: "layer table",
            },
        )?)?;
        let sections = Sections {
            bytes,
            data: data_off..body_end,
        };

        let mut blob = Blob {
            config,
            embed: [RealLayer::default(); 2],
            local: [[RealLayer::default(); 2]; 2],
            transformer: match config.precision {
                Precision::Binary => Transformer::Binary(TransformerLayers::default()),
                Precision::Fp => Transformer::Fp(TransformerLayers::default()),
            },
            head: None,
            bytes,
        };
        for (i, rec) in table.iter().enumerate() {
            let index = i as u8;
            let bad = |what| FormatError::BadLayerTable { index, what };
            let (kind, block, c_in, c_out) =
                expected_layer(&config, i).ok_or(bad("unexpected layer"))?;
            if rec.kind != kind as u8 || rec.block != block {
                return Err(bad("layer kind or order differs from the configuration"));
            }
            if rec.c_in != c_in || rec.c_out != c_out {
                return Err(bad("layer sizes differ from the configuration"));
            }
            if rec.reserved != 0 {
                return Err(bad("reserved field not zero"));
            }
            if !rec.alpha.is_finite() || !rec.threshold.is_finite() {
                return Err(FormatError::NonFinite { index });
            }
            let (ci, co) = (c_in as usize, c_out as usize);
            if is_binary(kind, config.precision) {
                if rec.encoding != Encoding::Binary as u8 {
                    return Err(bad("a binary layer must be binary-encoded"));
                }
                let binarizer = binarizer_of(kind);
                if rec.binarizer != binarizer as u8 {
                    return Err(bad("binarizer differs from the model contract"));
                }
                if rec.alpha < 0.0 {
                    return Err(bad("negative alpha"));
                }
                let (wl, sl, hl) = section_lens(Encoding::Binary, ci, co);
                let stride = bits::words(ci);
                let words: &[u32] =
                    cast(sections.get(rec.weight_off, rec.weight_len, wl, index)?)?;
                // The popcount forms rely on zero padding bits past c_in.
                if ci % 32 != 0 {
                    let mask = !0u32 << (ci % 32);
                    if words
                        .chunks_exact(stride)
                        .any(|r| r.last().is_some_and(|w| w & mask != 0))
                    {
                        return Err(bad("padding bits of a binary weight row not zero"));
                    }
                }
                let layer = BinaryLayer {
                    c_in: ci,
                    c_out: co,
                    stride,
                    bits: words,
                    alpha: rec.alpha,
                    threshold: rec.threshold,
                    binarizer,
                    scale: sections.f32s(rec.scale_off, rec.scale_len, sl, index)?,
                    shift: sections.f32s(rec.shift_off, rec.shift_len, hl, index)?,
                };
                if let Transformer::Binary(t) = &mut blob.transformer {
                    place(t, kind, block, layer);
                }
            } else {
                let encoding = if matches!(
                    kind,
                    LayerKind::Embed1
                        | LayerKind::Embed2
                        | LayerKind::Local0A
                        | LayerKind::Local0B
                        | LayerKind::Local1A
                        | LayerKind::Local1B
                        | LayerKind::Head
                ) {
                    real_encoding(config.real_dtype)
                } else {
                    Encoding::RealF32
                };
                if rec.encoding != encoding as u8 {
                    return Err(bad("real layer encoding differs from the configuration"));
                }
                if rec.binarizer != Binarizer::None as u8
                    || rec.alpha != 0.0
                    || rec.threshold != 0.0
                {
                    return Err(bad("a real layer has binary parameters"));
                }
                let (wl, sl, hl) = section_lens(encoding, ci, co);
                let wbytes = sections.get(rec.weight_off, rec.weight_len, wl, index)?;
                let w = match encoding {
                    Encoding::RealF16 => {
                        let h: &[u16] = cast(wbytes)?;
                        if !h.iter().all(|&x| f16_is_finite(x)) {
                            return Err(FormatError::NonFinite { index });
                        }
                        RealWeights::F16(h)
                    }
                    Encoding::RealI8 => RealWeights::I8 {
                        q: cast(wbytes)?,
                        scale: sections.f32s(rec.scale_off, rec.scale_len, sl, index)?,
                    },
                    _ => {
                        let f: &[f32] = cast(wbytes)?;
                        if f.iter().any(|v| !v.is_finite()) {
                            return Err(FormatError::NonFinite { index });
                        }
                        RealWeights::F32(f)
                    }
                };
                if encoding != Encoding::RealI8 && (rec.scale_len != 0 || rec.scale_off != 0) {
                    return Err(bad("unexpected scale section"));
                }
                let layer = RealLayer {
                    c_in: ci,
                    c_out: co,
                    w,
                    bias: sections.f32s(rec.shift_off, rec.shift_len, hl, index)?,
                };
                match kind {
                    LayerKind::Embed1 => blob.embed[0] = layer,
                    LayerKind::Embed2 => blob.embed[1] = layer,
                    LayerKind::Local0A => blob.local[0][0] = layer,
                    LayerKind::Local0B => blob.local[0][1] = layer,
                    LayerKind::Local1A => blob.local[1][0] = layer,
                    LayerKind::Local1B => blob.local[1][1] = layer,
                    LayerKind::Head => blob.head = Some(layer),
                    _ => {
                        if let Transformer::Fp(t) = &mut blob.transformer {
                            place(t, kind, block, layer);
                        }
                    }
                }
            }
        }
        Ok(blob)
    }
}

fn place<L>(t: &mut TransformerLayers<L>, kind: LayerKind, block: u8, layer: L) {
    let b = block as usize;
    match kind {
        LayerKind::Pt1 => t.pt[0] = layer,
        LayerKind::Pt2 => t.pt[1] = layer,
        LayerKind::Fuse => t.fuse = layer,
        LayerKind::SaQ | LayerKind::SaV | LayerKind::SaT => {
            if let Some(sa) = t.sa.get_mut(b) {
                match kind {
                    LayerKind::SaQ => sa.q = layer,
                    LayerKind::SaV => sa.v = layer,
                    _ => sa.t = layer,
                }
            }
        }
        _ => {}
    }
}

/// Widens an IEEE binary16 bit pattern to f32 (exact).
#[inline]
pub fn f16_to_f32(h: u16) -> f32 {
    // Normal numbers (the common case) with one range check and a rebias
    // of the exponent (15 -> 127); zeros, subnormals, infinities and NaNs
    // out of line. Exact for every input: checked against
    // `kernels::naive::f16_to_f32` on all 65 536 (bpt-core's tests and the
    // device self-test).
    let h = u32::from(h);
    let sign = (h & 0x8000) << 16;
    let em = h & 0x7FFF;
    let bits = if em.wrapping_sub(0x0400) < 0x7800 {
        (em << 13) + ((127 - 15) << 23)
    } else {
        f16_special(em)
    };
    f32::from_bits(sign | bits)
}

/// The f32 bits (without sign) of a binary16 zero, subnormal, infinity or
/// NaN, `em` being its bits without sign.
#[cold]
#[inline(never)]
fn f16_special(em: u32) -> u32 {
    if em >= 0x7C00 {
        // Infinity or NaN (payload kept).
        0x7F80_0000 | ((em & 0x3FF) << 13)
    } else if em == 0 {
        0
    } else {
        // Subnormal: shift the leading one to bit 10, lowering the exponent.
        let lz = em.leading_zeros() - 21;
        ((127 - 15 + 1 - lz) << 23) | (((em << lz) & 0x3FF) << 13)
    }
}

impl<'a> Blob<'a> {
    /// The layer table of this (validated) blob.
    pub fn records(&self) -> &'a [LayerRecord] {
        let h = parse_header(self.bytes).ok();
        let table = h.and_then(|h| {
            let off = h.layer_table_off as usize;
            self.bytes
                .get(off..off + h.layer_count as usize * RECORD_LEN)
        });
        table
            .and_then(|t| bytemuck::try_cast_slice(t).ok())
            .unwrap_or(&[])
    }
}

/// A layer's name in the checkpoint's terms (`pt_last.sa1.q_conv`, ...).
pub fn layer_name(kind: u8, block: u8) -> (&'static str, Option<u8>) {
    let name = match kind {
        0 => "conv1",
        1 => "conv2",
        2 => "gather_local_0.conv1",
        3 => "gather_local_0.conv2",
        4 => "gather_local_1.conv1",
        5 => "gather_local_1.conv2",
        6 => "pt_last.conv1",
        7 => "pt_last.conv2",
        8 => "q_conv",
        9 => "v_conv",
        10 => "trans_conv",
        11 => "conv_fuse",
        12 => "head",
        _ => "?",
    };
    (
        name,
        if (8..=10).contains(&kind) {
            Some(block + 1)
        } else {
            None
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_is_48_bytes() {
        assert_eq!(RECORD_LEN, 48);
        assert_eq!(core::mem::size_of::<Header>(), HEADER_LEN);
    }

    #[test]
    fn f16_widening() {
        assert_eq!(f16_to_f32(0x3C00), 1.0);
        assert_eq!(f16_to_f32(0xC000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 5.960_464_5e-8);
        assert_eq!(f16_to_f32(0x7BFF), 65504.0);
        assert!(f16_to_f32(0x7C00).is_infinite());
        assert_eq!(f16_to_f32(0x8000).to_bits(), 0x8000_0000);
        assert_eq!(f16_to_f32(0x0400), 6.103_515_6e-5); // smallest normal
        assert_eq!(f16_to_f32(0x03FF), 6.097_555e-5); // largest subnormal
        assert_eq!(f16_to_f32(0x7E01).to_bits(), 0x7FC0_2000); // NaN payload kept
        for h in 0..=u16::MAX {
            assert_eq!(
                f16_to_f32(h).to_bits(),
                crate::kernels::naive::f16_to_f32(h).to_bits(),
                "{h:#06x}"
            );
        }
    }

    #[test]
    fn layer_order_default() {
        let c = ModelConfig::DEFAULT;
        assert_eq!(layer_count(&c), 8 + 12 + 2);
        assert_eq!(expected_layer(&c, 8), Some((LayerKind::SaQ, 0, 256, 64)));
        assert_eq!(
            expected_layer(&c, 20),
            Some((LayerKind::Fuse, 0, 1280, 1024))
        );
        assert_eq!(
            expected_layer(&c, 21),
            Some((LayerKind::Head, 0, 1024, 256))
        );
        assert_eq!(expected_layer(&c, 22), None);
    }
}
