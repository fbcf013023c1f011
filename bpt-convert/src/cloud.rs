//! Point-cloud file readers (and two writers) for the host tools.
//!
//! Supported inputs, all producing `Vec<[f32; 3]>` (x, y, z):
//!
//! | format | file | content |
//! |---|---|---|
//! | [`CloudFormat::Npy`] | `.npy` v1/v2/v3 | `<f4`/`<f8`/`<f2` (and `>` big-endian), shape `(N, M >= 3)`, C or Fortran order; the first three columns are used |
//! | [`CloudFormat::PnvBin`] | `.bin` (PointNetVLAD) | raw little-endian `f64` x, y, z triples |
//! | [`CloudFormat::KittiBin`] | `.bin` (KITTI) | raw little-endian `f32` x, y, z, intensity |
//! | [`CloudFormat::Pcd`] | `.pcd` | `DATA ascii`, `binary` or `binary_compressed` (LZF); `x`, `y`, `z` `F4`/`F8` fields in any position among others |
//!
//! Every reader is strict: the claimed sizes must match the bytes present
//! exactly (no silent truncation, no trailing garbage), an empty cloud is an
//! error, and so is any NaN or infinite coordinate (including an `f64` that
//! overflows `f32`). Claimed sizes are checked (with checked arithmetic)
//! against the actual input length before anything is allocated, so a
//! hostile header cannot cause a large allocation; the parsers never panic.

use std::fmt;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// One point: x, y, z.
pub type Point = [f32; 3];

/// Which file format to read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CloudFormat {
    /// Pick by extension in [`read_cloud`] (`.npy`, `.pcd`, `.bin` =
    /// PointNetVLAD); by magic bytes in [`parse_cloud`] (`.npy` and `.pcd`
    /// only, raw `.bin` files have no signature).
    Auto,
    /// NumPy `.npy` array of shape `(N, M >= 3)`.
    Npy,
    /// PointNetVLAD `.bin`: little-endian `f64` x, y, z triples.
    PnvBin,
    /// KITTI velodyne `.bin`: little-endian `f32` x, y, z, intensity.
    KittiBin,
    /// PCL `.pcd` (ascii, binary, binary_compressed).
    Pcd,
}

impl CloudFormat {
    /// The format implied by a path's extension (case-insensitive):
    /// `.npy` → [`Npy`](Self::Npy), `.pcd` → [`Pcd`](Self::Pcd), `.bin` →
    /// [`PnvBin`](Self::PnvBin). KITTI `.bin` files must be requested
    /// explicitly.
    pub fn from_path(path: &Path) -> Result<CloudFormat, CloudError> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("npy") => Ok(CloudFormat::Npy),
            Some("pcd") => Ok(CloudFormat::Pcd),
            Some("bin") => Ok(CloudFormat::PnvBin),
            _ => Err(CloudError::UnknownExtension {
                path: path.to_path_buf(),
            }),
        }
    }

    /// Short human-readable name.
    pub fn name(self) -> &'static str {
        match self {
            CloudFormat::Auto => "auto",
            CloudFormat::Npy => "npy",
            CloudFormat::PnvBin => "PointNetVLAD bin",
            CloudFormat::KittiBin => "KITTI bin",
            CloudFormat::Pcd => "pcd",
        }
    }
}

impl fmt::Display for CloudFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Why a cloud could not be read.
#[derive(Debug)]
#[non_exhaustive]
pub enum CloudError {
    /// Reading the file failed.
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// [`CloudFormat::Auto`] with an extension other than `.npy`, `.pcd`, `.bin`.
    UnknownExtension {
        /// The file.
        path: PathBuf,
    },
    /// [`parse_cloud`] with [`CloudFormat::Auto`] on bytes that carry no
    /// recognisable signature.
    UndetectedFormat,
    /// The header is malformed or inconsistent.
    BadHeader {
        /// Format being parsed.
        format: CloudFormat,
        /// What is wrong.
        reason: String,
    },
    /// A dtype / field type this reader does not handle.
    UnsupportedDtype {
        /// Format being parsed.
        format: CloudFormat,
        /// The offending type, as written in the file.
        dtype: String,
    },
    /// The array shape (or field layout) is not usable as a point cloud.
    BadShape {
        /// Format being parsed.
        format: CloudFormat,
        /// What is wrong.
        reason: String,
    },
    /// Fewer data bytes than the header claims.
    Truncated {
        /// Format being parsed.
        format: CloudFormat,
        /// Bytes the header implies.
        expected: usize,
        /// Bytes present.
        got: usize,
    },
    /// More data bytes than the header claims.
    TrailingData {
        /// Format being parsed.
        format: CloudFormat,
        /// Bytes the header implies.
        expected: usize,
        /// Bytes present.
        got: usize,
    },
    /// A raw file whose length is not a whole number of records.
    NotMultiple {
        /// Format being parsed.
        format: CloudFormat,
        /// File length in bytes.
        len: usize,
        /// Record size in bytes.
        multiple: usize,
    },
    /// An ASCII PCD whose number of data lines differs from `POINTS`.
    PointCount {
        /// Format being parsed.
        format: CloudFormat,
        /// Points the header declares.
        expected: usize,
        /// Point records present.
        got: usize,
    },
    /// Malformed point data (an ASCII value that is not a number, corrupt
    /// LZF stream, ...).
    BadData {
        /// Format being parsed.
        format: CloudFormat,
        /// What is wrong.
        reason: String,
    },
    /// The cloud has zero points.
    Empty {
        /// Format being parsed.
        format: CloudFormat,
    },
    /// A coordinate is NaN or infinite (after conversion to `f32`).
    NonFinite {
        /// Format being parsed.
        format: CloudFormat,
        /// Index of the first point with a non-finite coordinate.
        point: usize,
        /// Its first non-finite axis: 0 = x, 1 = y, 2 = z.
        axis: usize,
        /// The value (as `f32`).
        value: f32,
    },
}

impl fmt::Display for CloudError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CloudError::Io { path, source } => {
                write!(f, "cannot read {}: {source}", path.display())
            }
            CloudError::UnknownExtension { path } => write!(
                f,
                "{}: unknown point-cloud extension (expected .npy, .pcd or .bin)",
                path.display()
            ),
            CloudError::UndetectedFormat => f.write_str(
                "cannot detect the point-cloud format from the content (only .npy and .pcd \
                 have a signature); specify the format",
            ),
            CloudError::BadHeader { format, reason } => {
                write!(f, "{format}: bad header: {reason}")
            }
            CloudError::UnsupportedDtype { format, dtype } => {
                write!(f, "{format}: unsupported data type {dtype:?}")
            }
            CloudError::BadShape { format, reason } => write!(f, "{format}: bad shape: {reason}"),
            CloudError::Truncated {
                format,
                expected,
                got,
            } => write!(
                f,
                "{format}: truncated: expected {expected} bytes of data, got {got}"
            ),
            CloudError::TrailingData {
                format,
                expected,
                got,
            } => write!(
                f,
                "{format}: {} unexpected trailing bytes (expected {expected} bytes of data, got {got})",
                got.saturating_sub(*expected)
            ),
            CloudError::NotMultiple {
                format,
                len,
                multiple,
            } => write!(
                f,
                "{format}: file length {len} is not a multiple of the {multiple}-byte record size"
            ),
            CloudError::PointCount {
                format,
                expected,
                got,
            } => write!(
                f,
                "{format}: header declares {expected} points but the data holds {got}"
            ),
            CloudError::BadData { format, reason } => write!(f, "{format}: bad data: {reason}"),
            CloudError::Empty { format } => write!(f, "{format}: the cloud has no points"),
            CloudError::NonFinite {
                format,
                point,
                axis,
                value,
            } => write!(
                f,
                "{format}: point {point} has a non-finite {} coordinate ({value})",
                ["x", "y", "z"].get(*axis).copied().unwrap_or("?")
            ),
        }
    }
}

impl std::error::Error for CloudError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            CloudError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Read a point cloud from `path`.
///
/// With [`CloudFormat::Auto`] the format is chosen by extension (see
/// [`CloudFormat::from_path`]).
pub fn read_cloud(path: &Path, format: CloudFormat) -> Result<Vec<Point>, CloudError> {
    let format = match format {
        CloudFormat::Auto => CloudFormat::from_path(path)?,
        f => f,
    };
    let bytes = std::fs::read(path).map_err(|source| CloudError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_cloud(&bytes, format)
}

/// Parse a point cloud from memory (no I/O; the entry point for fuzzing).
///
/// [`CloudFormat::Auto`] detects `.npy` (magic `\x93NUMPY`) and `.pcd`
/// (first keyword line); raw `.bin` data has no signature and yields
/// [`CloudError::UndetectedFormat`].
pub fn parse_cloud(bytes: &[u8], format: CloudFormat) -> Result<Vec<Point>, CloudError> {
    match format {
        CloudFormat::Auto => parse_cloud(bytes, sniff(bytes)?),
        CloudFormat::Npy => parse_npy(bytes),
        CloudFormat::PnvBin => parse_pnv_bin(bytes),
        CloudFormat::KittiBin => parse_kitti_bin(bytes),
        CloudFormat::Pcd => parse_pcd(bytes),
    }
}

/// Write `points` as a v1.0 `.npy` file: dtype `<f4`, C order, shape `(N, 3)`.
///
/// Written as given: an empty or non-finite cloud is written, but
/// [`read_cloud`] will reject it.
pub fn write_npy(path: &Path, points: &[Point]) -> io::Result<()> {
    let mut w = io::BufWriter::new(std::fs::File::create(path)?);
    w.write_all(&npy_header(points.len()))?;
    for p in points {
        for v in p {
            w.write_all(&v.to_le_bytes())?;
        }
    }
    w.flush()
}

/// Write `points` as a PointNetVLAD `.bin`: little-endian `f64` x, y, z.
///
/// Written as given: an empty or non-finite cloud is written, but
/// [`read_cloud`] will reject it.
pub fn write_pnv_bin(path: &Path, points: &[Point]) -> io::Result<()> {
    let mut w = io::BufWriter::new(std::fs::File::create(path)?);
    for p in points {
        for &v in p {
            w.write_all(&f64::from(v).to_le_bytes())?;
        }
    }
    w.flush()
}

/// Header bytes of a v1.0 `<f4` `(n, 3)` C-order `.npy`, padded so the data
/// starts on a 64-byte boundary (as NumPy does).
fn npy_header(n: usize) -> Vec<u8> {
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({n}, 3), }}");
    let unpadded = 10 + dict.len() + 1; // magic+version+len, dict, '\n'
    let pad = (64 - unpadded % 64) % 64;
    let hlen = dict.len() + pad + 1;
    let mut out = Vec::with_capacity(10 + hlen);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    // A (usize, 3) shape dict is < 100 bytes, far below u16::MAX.
    out.extend_from_slice(&(hlen as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.resize(out.len() + pad, b' ');
    out.push(b'\n');
    out
}

fn sniff(bytes: &[u8]) -> Result<CloudFormat, CloudError> {
    if bytes.starts_with(NPY_MAGIC) {
        return Ok(CloudFormat::Npy);
    }
    // First non-blank line that is not a comment must be a PCD keyword; a
    // leading `# .PCD` comment is what PCL writes.
    if bytes.starts_with(b"# .PCD") {
        return Ok(CloudFormat::Pcd);
    }
    for line in bytes.split(|&b| b == b'\n').take(64) {
        let line = trim_ascii(line);
        if line.is_empty() || line.starts_with(b"#") {
            continue;
        }
        let kw = line
            .split(|b| b.is_ascii_whitespace())
            .next()
            .unwrap_or(b"");
        if PCD_KEYWORDS
            .iter()
            .any(|k| kw.eq_ignore_ascii_case(k.as_bytes()))
        {
            return Ok(CloudFormat::Pcd);
        }
        break;
    }
    Err(CloudError::UndetectedFormat)
}

fn trim_ascii(mut s: &[u8]) -> &[u8] {
    while let [first, rest @ ..] = s {
        if first.is_ascii_whitespace() {
            s = rest;
        } else {
            break;
        }
    }
    while let [rest @ .., last] = s {
        if last.is_ascii_whitespace() {
            s = rest;
        } else {
            break;
        }
    }
    s
}

// ---------------------------------------------------------------------------
// Scalar decoding and the shared finiteness check.

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    F16 { big: bool },
    F32 { big: bool },
    F64 { big: bool },
}

impl Scalar {
    fn size(self) -> usize {
        match self {
            Scalar::F16 { .. } => 2,
            Scalar::F32 { .. } => 4,
            Scalar::F64 { .. } => 8,
        }
    }

    /// Decode one value from the first `size()` bytes of `b` (callers
    /// guarantee the length; a short slice decodes as NaN, never panics).
    fn decode(self, b: &[u8]) -> f32 {
        fn arr<const N: usize>(b: &[u8]) -> Option<[u8; N]> {
            b.get(..N).and_then(|s| s.try_into().ok())
        }
        match self {
            Scalar::F16 { big } => arr::<2>(b).map_or(f32::NAN, |a| {
                let bits = if big {
                    u16::from_be_bytes(a)
                } else {
                    u16::from_le_bytes(a)
                };
                half::f16::from_bits(bits).to_f32()
            }),
            Scalar::F32 { big } => arr::<4>(b).map_or(f32::NAN, |a| {
                if big {
                    f32::from_be_bytes(a)
                } else {
                    f32::from_le_bytes(a)
                }
            }),
            Scalar::F64 { big } => arr::<8>(b).map_or(f32::NAN, |a| {
                let v = if big {
                    f64::from_be_bytes(a)
                } else {
                    f64::from_le_bytes(a)
                };
                v as f32
            }),
        }
    }
}

fn check_point(format: CloudFormat, index: usize, p: &Point) -> Result<(), CloudError> {
    match p.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(axis) => Err(CloudError::NonFinite {
            format,
            point: index,
            axis,
            value: p[axis],
        }),
    }
}

/// `expected` data bytes must be exactly `got`.
fn check_len(format: CloudFormat, expected: usize, got: usize) -> Result<(), CloudError> {
    use std::cmp::Ordering::*;
    match got.cmp(&expected) {
        Less => Err(CloudError::Truncated {
            format,
            expected,
            got,
        }),
        Greater => Err(CloudError::TrailingData {
            format,
            expected,
            got,
        }),
        Equal => Ok(()),
    }
}

// ---------------------------------------------------------------------------
// Raw .bin files.

fn parse_raw(
    bytes: &[u8],
    format: CloudFormat,
    record: usize,
    scalar: Scalar,
) -> Result<Vec<Point>, CloudError> {
    if !bytes.len().is_multiple_of(record) {
        return Err(CloudError::NotMultiple {
            format,
            len: bytes.len(),
            multiple: record,
        });
    }
    if bytes.is_empty() {
        return Err(CloudError::Empty { format });
    }
    let s = scalar.size();
    let mut out = Vec::with_capacity(bytes.len() / record);
    for (i, rec) in bytes.chunks_exact(record).enumerate() {
        let p = [
            scalar.decode(&rec[0..]),
            scalar.decode(&rec[s..]),
            scalar.decode(&rec[2 * s..]),
        ];
        check_point(format, i, &p)?;
        out.push(p);
    }
    Ok(out)
}

fn parse_pnv_bin(bytes: &[u8]) -> Result<Vec<Point>, CloudError> {
    parse_raw(bytes, CloudFormat::PnvBin, 24, Scalar::F64 { big: false })
}

fn parse_kitti_bin(bytes: &[u8]) -> Result<Vec<Point>, CloudError> {
    parse_raw(bytes, CloudFormat::KittiBin, 16, Scalar::F32 { big: false })
}

// ---------------------------------------------------------------------------
// .npy

const NPY_MAGIC: &[u8] = b"\x93NUMPY";

/// A Python literal, the subset `repr()` of a NumPy header dict uses.
#[derive(Debug, Clone, PartialEq)]
enum Py {
    Str(String),
    Bool(bool),
    None,
    /// `None` inside when the literal does not fit an `i128`.
    Int(Option<i128>),
    Tuple(Vec<Py>),
    List(Vec<Py>),
    Dict(Vec<(Py, Py)>),
}

struct PyParser<'a> {
    s: &'a [u8],
    pos: usize,
}

const PY_MAX_DEPTH: usize = 16;

impl<'a> PyParser<'a> {
    fn peek(&self) -> Option<u8> {
        self.s.get(self.pos).copied()
    }

    fn skip_ws(&mut self) {
        while matches!(self.peek(), Some(b' ' | b'\t' | b'\n' | b'\r')) {
            self.pos += 1;
        }
    }

    fn err<T>(&self, what: &str) -> Result<T, String> {
        Err(format!("{what} at header offset {}", self.pos))
    }

    fn expect(&mut self, c: u8) -> Result<(), String> {
        self.skip_ws();
        if self.peek() == Some(c) {
            self.pos += 1;
            Ok(())
        } else {
            self.err(&format!("expected {:?}", c as char))
        }
    }

    fn value(&mut self, depth: usize) -> Result<Py, String> {
        if depth > PY_MAX_DEPTH {
            return self.err("literal nested too deeply");
        }
        self.skip_ws();
        match self.peek() {
            None => self.err("unexpected end of header"),
            Some(b'{') => {
                self.pos += 1;
                let mut items = Vec::new();
                loop {
                    self.skip_ws();
                    if self.peek() == Some(b'}') {
                        self.pos += 1;
                        return Ok(Py::Dict(items));
                    }
                    let k = self.value(depth + 1)?;
                    self.expect(b':')?;
                    let v = self.value(depth + 1)?;
                    items.push((k, v));
                    self.skip_ws();
                    match self.peek() {
                        Some(b',') => self.pos += 1,
                        Some(b'}') => {}
                        _ => return self.err("expected ',' or '}' in dict"),
                    }
                }
            }
            Some(open @ (b'(' | b'[')) => {
                self.pos += 1;
                let close = if open == b'(' { b')' } else { b']' };
                let mut items = Vec::new();
                let mut saw_comma = false;
                loop {
                    self.skip_ws();
                    if self.peek() == Some(close) {
                        self.pos += 1;
                        break;
                    }
                    items.push(self.value(depth + 1)?);
                    self.skip_ws();
                    match self.peek() {
                        Some(b',') => {
                            self.pos += 1;
                            saw_comma = true;
                        }
                        Some(c) if c == close => {}
                        _ => return self.err("expected ',' or closing bracket"),
                    }
                }
                if open == b'[' {
                    Ok(Py::List(items))
                } else if items.len() == 1 && !saw_comma {
                    // `(x)` is just a parenthesised `x` in Python.
                    Ok(items.pop().unwrap_or(Py::None))
                } else {
                    Ok(Py::Tuple(items))
                }
            }
            Some(q @ (b'\'' | b'"')) => {
                self.pos += 1;
                let mut out = Vec::new();
                loop {
                    match self.peek() {
                        None => return self.err("unterminated string"),
                        Some(b'\\') => {
                            self.pos += 1;
                            match self.peek() {
                                Some(c) => out.push(c),
                                None => return self.err("unterminated string"),
                            }
                            self.pos += 1;
                        }
                        Some(c) if c == q => {
                            self.pos += 1;
                            break;
                        }
                        Some(c) => {
                            out.push(c);
                            self.pos += 1;
                        }
                    }
                }
                match String::from_utf8(out) {
                    Ok(s) => Ok(Py::Str(s)),
                    Err(_) => self.err("string is not UTF-8"),
                }
            }
            Some(c) if c == b'-' || c == b'+' || c.is_ascii_digit() => {
                let neg = c == b'-';
                if c == b'-' || c == b'+' {
                    self.pos += 1;
                }
                let start = self.pos;
                let mut v: Option<i128> = Some(0);
                while let Some(d) = self.peek().filter(u8::is_ascii_digit) {
                    v = v
                        .and_then(|v| v.checked_mul(10))
                        .and_then(|v| v.checked_add(i128::from(d - b'0')));
                    self.pos += 1;
                }
                if self.pos == start {
                    return self.err("sign without digits");
                }
                // Python 2 long suffix, as in `(100L, 3L)`.
                if matches!(self.peek(), Some(b'L' | b'l')) {
                    self.pos += 1;
                }
                if matches!(self.peek(), Some(c) if c.is_ascii_alphanumeric() || c == b'.' || c == b'_')
                {
                    return self.err("malformed integer");
                }
                Ok(Py::Int(if neg { v.map(|v| -v) } else { v }))
            }
            Some(c) if c.is_ascii_alphabetic() => {
                let start = self.pos;
                while matches!(self.peek(), Some(c) if c.is_ascii_alphanumeric() || c == b'_') {
                    self.pos += 1;
                }
                match &self.s[start..self.pos] {
                    b"True" => Ok(Py::Bool(true)),
                    b"False" => Ok(Py::Bool(false)),
                    b"None" => Ok(Py::None),
                    _ => {
                        self.pos = start;
                        self.err("unknown identifier")
                    }
                }
            }
            Some(_) => self.err("unexpected character"),
        }
    }
}

fn npy_dtype(descr: &str) -> Result<Scalar, CloudError> {
    let unsupported = || CloudError::UnsupportedDtype {
        format: CloudFormat::Npy,
        dtype: descr.to_string(),
    };
    let b = descr.as_bytes();
    let (big, kind) = match b {
        [b'<', rest @ ..] => (false, rest),
        [b'>', rest @ ..] => (true, rest),
        [b'=', rest @ ..] => (cfg!(target_endian = "big"), rest),
        [b'|', rest @ ..] => (false, rest),
        _ => return Err(unsupported()),
    };
    match kind {
        b"f2" if b[0] != b'|' => Ok(Scalar::F16 { big }),
        b"f4" if b[0] != b'|' => Ok(Scalar::F32 { big }),
        b"f8" if b[0] != b'|' => Ok(Scalar::F64 { big }),
        _ => Err(unsupported()),
    }
}

fn parse_npy(bytes: &[u8]) -> Result<Vec<Point>, CloudError> {
    const F: CloudFormat = CloudFormat::Npy;
    let bad = |reason: String| CloudError::BadHeader { format: F, reason };
    let shape_err = |reason: String| CloudError::BadShape { format: F, reason };

    if bytes.len() < 8 {
        return Err(if NPY_MAGIC.starts_with(bytes) {
            bad(format!(
                "file too short for a header ({} bytes)",
                bytes.len()
            ))
        } else {
            bad("missing \\x93NUMPY magic".into())
        });
    }
    if !bytes.starts_with(NPY_MAGIC) {
        return Err(bad("missing \\x93NUMPY magic".into()));
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let len_size = match (major, minor) {
        (1, 0) => 2,
        (2, 0) | (3, 0) => 4,
        _ => return Err(bad(format!("unsupported format version {major}.{minor}"))),
    };
    let Some(len_bytes) = bytes.get(8..8 + len_size) else {
        return Err(bad("file too short for the header length".into()));
    };
    let header_len = if len_size == 2 {
        usize::from(u16::from_le_bytes([len_bytes[0], len_bytes[1]]))
    } else {
        let v = u32::from_le_bytes([len_bytes[0], len_bytes[1], len_bytes[2], len_bytes[3]]);
        usize::try_from(v).map_err(|_| bad("header length too large".into()))?
    };
    let header_start = 8 + len_size;
    let avail = bytes.len() - header_start;
    if header_len > avail {
        return Err(bad(format!(
            "header length {header_len} exceeds the {avail} bytes after the preamble"
        )));
    }
    let header = &bytes[header_start..header_start + header_len];
    let data = &bytes[header_start + header_len..];

    let mut p = PyParser { s: header, pos: 0 };
    let dict = match p.value(0).map_err(bad)? {
        Py::Dict(items) => items,
        other => return Err(bad(format!("header is not a dict but {other:?}"))),
    };
    p.skip_ws();
    if p.pos != header.len() {
        // NumPy pads with spaces and ends with '\n'; tolerate NUL padding too.
        if header[p.pos..]
            .iter()
            .any(|&b| b != 0 && !b.is_ascii_whitespace())
        {
            return Err(bad(format!(
                "unexpected bytes after the header dict at offset {}",
                p.pos
            )));
        }
    }

    let (mut descr, mut fortran, mut shape) = (None, None, None);
    for (k, v) in dict {
        let Py::Str(k) = k else {
            return Err(bad(format!("non-string dict key {k:?}")));
        };
        let slot = match k.as_str() {
            "descr" => &mut descr,
            "fortran_order" => &mut fortran,
            "shape" => &mut shape,
            _ => continue, // future NumPy keys: ignore
        };
        if slot.replace(v).is_some() {
            return Err(bad(format!("duplicate key {k:?}")));
        }
    }
    let scalar = match descr {
        None => return Err(bad("missing 'descr'".into())),
        Some(Py::Str(s)) => npy_dtype(&s)?,
        Some(Py::List(_)) => {
            return Err(CloudError::UnsupportedDtype {
                format: F,
                dtype: "structured (record) dtype".into(),
            })
        }
        Some(other) => return Err(bad(format!("'descr' is not a string: {other:?}"))),
    };
    let fortran = match fortran {
        None => return Err(bad("missing 'fortran_order'".into())),
        Some(Py::Bool(b)) => b,
        Some(other) => return Err(bad(format!("'fortran_order' is not a bool: {other:?}"))),
    };
    let dims = match shape {
        None => return Err(bad("missing 'shape'".into())),
        Some(Py::Tuple(d) | Py::List(d)) => d,
        Some(other) => return Err(shape_err(format!("'shape' is not a tuple: {other:?}"))),
    };
    let mut shape = Vec::with_capacity(dims.len().min(8));
    for d in &dims {
        match d {
            Py::Int(Some(v)) if *v < 0 => return Err(shape_err(format!("negative dimension {v}"))),
            Py::Int(Some(v)) => shape.push(
                usize::try_from(*v).map_err(|_| shape_err(format!("dimension {v} too large")))?,
            ),
            Py::Int(None) => return Err(shape_err("dimension does not fit 128 bits".into())),
            other => return Err(shape_err(format!("dimension is not an integer: {other:?}"))),
        }
    }
    let [n, m] = shape[..] else {
        return Err(shape_err(format!(
            "expected 2 dimensions (N, M>=3), got {shape:?}"
        )));
    };
    if m < 3 {
        return Err(shape_err(format!(
            "({n}, {m}): need at least 3 columns (x, y, z)"
        )));
    }
    let isz = scalar.size();
    let need = n
        .checked_mul(m)
        .and_then(|e| e.checked_mul(isz))
        .ok_or_else(|| shape_err(format!("({n}, {m}) x {isz} bytes overflows")))?;
    if n == 0 {
        check_len(F, 0, data.len())?;
        return Err(CloudError::Empty { format: F });
    }
    check_len(F, need, data.len())?;

    // Sizes are verified: `need == data.len()`, so every offset below is in
    // bounds and `n <= data.len()` bounds the allocation.
    let mut out = Vec::with_capacity(n);
    if fortran {
        // Column-major: element (i, c) at (c * n + i).
        let col = n * isz;
        for i in 0..n {
            let at = |c: usize| scalar.decode(&data[c * col + i * isz..]);
            let pt = [at(0), at(1), at(2)];
            check_point(F, i, &pt)?;
            out.push(pt);
        }
    } else {
        for (i, row) in data.chunks_exact(m * isz).enumerate() {
            let pt = [
                scalar.decode(row),
                scalar.decode(&row[isz..]),
                scalar.decode(&row[2 * isz..]),
            ];
            check_point(F, i, &pt)?;
            out.push(pt);
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------------------
// .pcd

const PCD_KEYWORDS: &[&str] = &[
    "VERSION",
    "FIELDS",
    "SIZE",
    "TYPE",
    "COUNT",
    "WIDTH",
    "HEIGHT",
    "VIEWPOINT",
    "POINTS",
    "DATA",
];

#[derive(Debug, Clone)]
struct PcdField {
    name: String,
    size: usize,
    ty: u8,
    count: usize,
    /// Byte offset inside one (AoS) point record.
    offset: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PcdData {
    Ascii,
    Binary,
    Compressed,
}

struct PcdHeader {
    fields: Vec<PcdField>,
    points: usize,
    point_size: usize,
    /// Field index of x, y, z.
    xyz: [usize; 3],
    data: PcdData,
}

fn parse_pcd_header(bytes: &[u8]) -> Result<(PcdHeader, &[u8]), CloudError> {
    const F: CloudFormat = CloudFormat::Pcd;
    let bad = |reason: String| CloudError::BadHeader { format: F, reason };

    let mut rest = bytes;
    let mut line_no = 0usize;
    let mut seen: Vec<&'static str> = Vec::new();
    let mut names: Option<Vec<String>> = None;
    let mut sizes: Option<Vec<usize>> = None;
    let mut types: Option<Vec<u8>> = None;
    let mut counts: Option<Vec<usize>> = None;
    let (mut width, mut height, mut points) = (None, None, None);
    let data_kind;
    loop {
        let Some(nl) = rest.iter().position(|&b| b == b'\n') else {
            return Err(bad(if rest.is_empty() && line_no == 0 {
                "empty file".into()
            } else {
                "header ends before the DATA line".into()
            }));
        };
        let raw = &rest[..nl];
        rest = &rest[nl + 1..];
        line_no += 1;
        let line = std::str::from_utf8(trim_ascii(raw))
            .map_err(|_| bad(format!("line {line_no} is not text")))?;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut toks = line.split_ascii_whitespace();
        let kw_raw = toks.next().unwrap_or("");
        let Some(&kw) = PCD_KEYWORDS.iter().find(|k| k.eq_ignore_ascii_case(kw_raw)) else {
            return Err(bad(format!("line {line_no}: unknown keyword {kw_raw:?}")));
        };
        if seen.contains(&kw) {
            return Err(bad(format!("line {line_no}: duplicate {kw}")));
        }
        seen.push(kw);
        let vals: Vec<&str> = toks.collect();
        let uint = |s: &str, what: &str| -> Result<usize, CloudError> {
            s.parse::<usize>().map_err(|_| {
                bad(format!(
                    "line {line_no}: {what} {s:?} is not a non-negative integer that fits usize"
                ))
            })
        };
        let one = |what: &str| -> Result<usize, CloudError> {
            match vals[..] {
                [v] => uint(v, what),
                _ => Err(bad(format!("line {line_no}: {what} takes one value"))),
            }
        };
        match kw {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => {
                if vals.is_empty() {
                    return Err(bad("FIELDS is empty".into()));
                }
                names = Some(vals.iter().map(|s| s.to_string()).collect());
            }
            "SIZE" => {
                sizes = Some(
                    vals.iter()
                        .map(|s| uint(s, "SIZE"))
                        .collect::<Result<_, _>>()?,
                )
            }
            "COUNT" => {
                counts = Some(
                    vals.iter()
                        .map(|s| uint(s, "COUNT"))
                        .collect::<Result<_, _>>()?,
                )
            }
            "TYPE" => {
                let mut t = Vec::with_capacity(vals.len());
                for v in &vals {
                    match v.as_bytes() {
                        [c @ (b'F' | b'I' | b'U' | b'f' | b'i' | b'u')] => {
                            t.push(c.to_ascii_uppercase())
                        }
                        _ => {
                            return Err(bad(format!("line {line_no}: TYPE {v:?} is not F, I or U")))
                        }
                    }
                }
                types = Some(t);
            }
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = Some(one("HEIGHT")?),
            "POINTS" => points = Some(one("POINTS")?),
            "DATA" => {
                data_kind = match vals[..] {
                    [v] if v.eq_ignore_ascii_case("ascii") => PcdData::Ascii,
                    [v] if v.eq_ignore_ascii_case("binary") => PcdData::Binary,
                    [v] if v.eq_ignore_ascii_case("binary_compressed") => PcdData::Compressed,
                    _ => {
                        return Err(bad(format!(
                        "line {line_no}: DATA must be ascii, binary or binary_compressed, got {:?}",
                        vals.join(" ")
                    )))
                    }
                };
                break;
            }
            _ => unreachable!("keyword list and match agree"),
        }
    }

    let names = names.ok_or_else(|| bad("missing FIELDS".into()))?;
    let nf = names.len();
    let sizes = sizes.ok_or_else(|| bad("missing SIZE".into()))?;
    let types = types.ok_or_else(|| bad("missing TYPE".into()))?;
    let counts = counts.unwrap_or_else(|| vec![1; nf]);
    for (what, len) in [
        ("SIZE", sizes.len()),
        ("TYPE", types.len()),
        ("COUNT", counts.len()),
    ] {
        if len != nf {
            return Err(bad(format!("{nf} FIELDS but {len} {what} entries")));
        }
    }
    let width = width.ok_or_else(|| bad("missing WIDTH".into()))?;
    let height = height.unwrap_or(1);
    let wh = width
        .checked_mul(height)
        .ok_or_else(|| bad(format!("WIDTH {width} x HEIGHT {height} overflows")))?;
    let points = points.unwrap_or(wh);
    if points != wh {
        return Err(bad(format!(
            "POINTS {points} != WIDTH {width} x HEIGHT {height}"
        )));
    }

    let mut fields = Vec::with_capacity(nf);
    let mut offset = 0usize;
    for (((name, &size), &ty), &count) in names.iter().zip(&sizes).zip(&types).zip(&counts) {
        let ok_size = match ty {
            b'F' => matches!(size, 4 | 8),
            _ => matches!(size, 1 | 2 | 4 | 8),
        };
        if !ok_size {
            return Err(CloudError::UnsupportedDtype {
                format: F,
                dtype: format!("field {name:?}: TYPE {} SIZE {size}", ty as char),
            });
        }
        if count == 0 {
            return Err(bad(format!("field {name:?} has COUNT 0")));
        }
        let bytes = size
            .checked_mul(count)
            .ok_or_else(|| bad(format!("field {name:?} size overflows")))?;
        fields.push(PcdField {
            name: name.clone(),
            size,
            ty,
            count,
            offset,
        });
        offset = offset
            .checked_add(bytes)
            .ok_or_else(|| bad("point size overflows".into()))?;
    }
    let point_size = offset;

    let mut xyz = [0usize; 3];
    for (axis, want) in ["x", "y", "z"].iter().enumerate() {
        let mut it = fields.iter().enumerate().filter(|(_, f)| f.name == *want);
        let Some((i, f)) = it.next() else {
            return Err(CloudError::BadShape {
                format: F,
                reason: format!("no {want:?} field (FIELDS {})", names.join(" ")),
            });
        };
        if it.next().is_some() {
            return Err(bad(format!("field {want:?} appears more than once")));
        }
        if f.ty != b'F' {
            return Err(CloudError::UnsupportedDtype {
                format: F,
                dtype: format!("field {want:?}: TYPE {} SIZE {}", f.ty as char, f.size),
            });
        }
        if f.count != 1 {
            return Err(CloudError::BadShape {
                format: F,
                reason: format!("field {want:?} has COUNT {}", f.count),
            });
        }
        xyz[axis] = i;
    }

    Ok((
        PcdHeader {
            fields,
            points,
            point_size,
            xyz,
            data: data_kind,
        },
        rest,
    ))
}

fn pcd_scalar(f: &PcdField) -> Scalar {
    if f.size == 8 {
        Scalar::F64 { big: false }
    } else {
        Scalar::F32 { big: false }
    }
}

fn parse_pcd(bytes: &[u8]) -> Result<Vec<Point>, CloudError> {
    const F: CloudFormat = CloudFormat::Pcd;
    let (h, data) = parse_pcd_header(bytes)?;
    let n = h.points;
    let sc = h.xyz.map(|i| pcd_scalar(&h.fields[i]));
    match h.data {
        PcdData::Ascii => parse_pcd_ascii(&h, data),
        PcdData::Binary => {
            let need = n
                .checked_mul(h.point_size)
                .ok_or_else(|| CloudError::BadHeader {
                    format: F,
                    reason: format!("{n} points x {} bytes overflows", h.point_size),
                })?;
            if n == 0 {
                check_len(F, 0, data.len())?;
                return Err(CloudError::Empty { format: F });
            }
            check_len(F, need, data.len())?;
            let offs = h.xyz.map(|i| h.fields[i].offset);
            let mut out = Vec::with_capacity(n);
            for (i, rec) in data.chunks_exact(h.point_size).enumerate() {
                let p = [0, 1, 2].map(|a| sc[a].decode(&rec[offs[a]..]));
                check_point(F, i, &p)?;
                out.push(p);
            }
            Ok(out)
        }
        PcdData::Compressed => {
            let Some((sizes, payload)) = data.split_first_chunk::<8>() else {
                return Err(CloudError::Truncated {
                    format: F,
                    expected: 8,
                    got: data.len(),
                });
            };
            let csize = u32::from_le_bytes([sizes[0], sizes[1], sizes[2], sizes[3]]) as usize;
            let usize_ = u32::from_le_bytes([sizes[4], sizes[5], sizes[6], sizes[7]]) as usize;
            let need = n.checked_mul(h.point_size);
            if need != Some(usize_) {
                return Err(CloudError::BadHeader {
                    format: F,
                    reason: format!(
                        "uncompressed size {usize_} != {n} points x {} bytes",
                        h.point_size
                    ),
                });
            }
            if n == 0 {
                return Err(CloudError::Empty { format: F });
            }
            check_len(F, csize.saturating_add(8), data.len())?;
            let raw = lzf_decompress(payload, usize_).map_err(|reason| CloudError::BadData {
                format: F,
                reason: format!("LZF: {reason}"),
            })?;
            // Structure of arrays: field f occupies [n * offset_f, n * (offset_f + size_f)).
            let mut out = Vec::with_capacity(n);
            let base = h.xyz.map(|i| n * h.fields[i].offset);
            let step = h.xyz.map(|i| h.fields[i].size);
            for i in 0..n {
                let p = [0, 1, 2].map(|a| sc[a].decode(&raw[base[a] + i * step[a]..]));
                check_point(F, i, &p)?;
                out.push(p);
            }
            Ok(out)
        }
    }
}

fn parse_pcd_ascii(h: &PcdHeader, data: &[u8]) -> Result<Vec<Point>, CloudError> {
    const F: CloudFormat = CloudFormat::Pcd;
    let n = h.points;
    // Token index of x, y, z in a line.
    let mut tok_of_field = Vec::with_capacity(h.fields.len());
    let mut ntok = 0usize;
    for f in &h.fields {
        tok_of_field.push(ntok);
        ntok = ntok
            .checked_add(f.count)
            .ok_or_else(|| CloudError::BadHeader {
                format: F,
                reason: "COUNT total overflows".into(),
            })?;
    }
    let xyz_tok = h.xyz.map(|i| tok_of_field[i]);
    // Every point needs at least `2 * ntok - 1` bytes of text.
    let mut out = Vec::with_capacity(n.min(data.len() / ntok.saturating_mul(2).max(1) + 1));
    let mut records = 0usize;
    for (line_idx, raw) in data.split(|&b| b == b'\n').enumerate() {
        let line = trim_ascii(raw);
        if line.is_empty() {
            continue;
        }
        let bad_line = |reason: String| CloudError::BadData {
            format: F,
            reason: format!("data line {}: {reason}", line_idx + 1),
        };
        records += 1;
        if records > n {
            continue; // count them all for the error below
        }
        let text = std::str::from_utf8(line).map_err(|_| bad_line("not text".into()))?;
        let mut p = [0f32; 3];
        let mut got = 0usize;
        for (t, tok) in text.split_ascii_whitespace().enumerate() {
            // Validate every token; keep x, y, z (parsed straight to f32:
            // correctly rounded, out-of-range values become ±inf).
            let not_number = || bad_line(format!("{tok:?} is not a number"));
            match xyz_tok.iter().position(|&xt| xt == t) {
                Some(a) => p[a] = tok.parse::<f32>().map_err(|_| not_number())?,
                None => {
                    tok.parse::<f64>().map_err(|_| not_number())?;
                }
            }
            got = t + 1;
        }
        if got != ntok {
            return Err(bad_line(format!("expected {ntok} values, got {got}")));
        }
        check_point(F, records - 1, &p)?;
        out.push(p);
    }
    if records != n {
        return Err(CloudError::PointCount {
            format: F,
            expected: n,
            got: records,
        });
    }
    if n == 0 {
        return Err(CloudError::Empty { format: F });
    }
    Ok(out)
}

/// Decompress an LZF stream (liblzf format, as used by PCL) into exactly
/// `out_len` bytes. Output growth is bounded by the input (at most 264 bytes
/// per 3 input bytes), never by the claimed length alone.
fn lzf_decompress(input: &[u8], out_len: usize) -> Result<Vec<u8>, String> {
    let mut out: Vec<u8> = Vec::with_capacity(out_len.min(input.len().saturating_mul(88)));
    let mut ip = 0usize;
    while ip < input.len() {
        let ctrl = usize::from(input[ip]);
        ip += 1;
        if ctrl < 32 {
            let run = ctrl + 1;
            let Some(lit) = input.get(ip..ip + run) else {
                return Err(format!("literal run of {run} bytes past the end of input"));
            };
            if out.len() + run > out_len {
                return Err(format!("output exceeds the declared {out_len} bytes"));
            }
            out.extend_from_slice(lit);
            ip += run;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                let Some(&ext) = input.get(ip) else {
                    return Err("back-reference length past the end of input".into());
                };
                len += usize::from(ext);
                ip += 1;
            }
            let Some(&lo) = input.get(ip) else {
                return Err("back-reference offset past the end of input".into());
            };
            ip += 1;
            len += 2;
            let dist = ((ctrl & 0x1f) << 8) + usize::from(lo) + 1;
            if dist > out.len() {
                return Err(format!(
                    "back-reference {dist} bytes back, only {} produced",
                    out.len()
                ));
            }
            if out.len() + len > out_len {
                return Err(format!("output exceeds the declared {out_len} bytes"));
            }
            let start = out.len() - dist;
            // Byte by byte: the source may overlap the bytes being written.
            for k in 0..len {
                let b = out[start + k];
                out.push(b);
            }
        }
    }
    if out.len() != out_len {
        return Err(format!(
            "stream produced {} bytes, declared {out_len}",
            out.len()
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    // ---- helpers -----------------------------------------------------------

    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            let mut x = self.0;
            x ^= x >> 12;
            x ^= x << 25;
            x ^= x >> 27;
            self.0 = x;
            x.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next() % n as u64) as usize
        }
        fn f32(&mut self) -> f32 {
            ((self.next() >> 40) as f32 / (1u64 << 24) as f32) * 200.0 - 100.0
        }
    }

    fn sample(n: usize, seed: u64) -> Vec<Point> {
        let mut r = Rng(seed | 1);
        (0..n).map(|_| [r.f32(), r.f32(), r.f32()]).collect()
    }

    fn tmp_path(name: &str) -> PathBuf {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static N: AtomicUsize = AtomicUsize::new(0);
        let k = N.fetch_add(1, Ordering::Relaxed);
        std::env::temp_dir().join(format!("bpt-cloud-{}-{k}-{name}", std::process::id()))
    }

    /// Build a .npy file by hand.
    fn npy(version: u8, dict: &str, data: &[u8]) -> Vec<u8> {
        let mut h = dict.as_bytes().to_vec();
        let pre = if version == 1 { 10 } else { 12 };
        while !(pre + h.len() + 1).is_multiple_of(64) {
            h.push(b' ');
        }
        h.push(b'\n');
        let mut out = NPY_MAGIC.to_vec();
        out.extend_from_slice(&[version, 0]);
        if version == 1 {
            out.extend_from_slice(&(h.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(h.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(&h);
        out.extend_from_slice(data);
        out
    }

    fn npy_dict(descr: &str, fortran: bool, shape: &str) -> String {
        let fo = if fortran { "True" } else { "False" };
        format!("{{'descr': '{descr}', 'fortran_order': {fo}, 'shape': {shape}, }}")
    }

    fn npy_bytes(points: &[Point]) -> Vec<u8> {
        let mut v = npy_header(points.len());
        for p in points {
            for x in p {
                v.extend_from_slice(&x.to_le_bytes());
            }
        }
        v
    }

    fn pnv_bytes(points: &[Point]) -> Vec<u8> {
        points
            .iter()
            .flat_map(|p| p.iter().flat_map(|&v| f64::from(v).to_le_bytes()))
            .collect()
    }

    fn kitti_bytes(points: &[Point]) -> Vec<u8> {
        points
            .iter()
            .enumerate()
            .flat_map(|(i, p)| {
                [p[0], p[1], p[2], i as f32 * 0.01]
                    .into_iter()
                    .flat_map(f32::to_le_bytes)
            })
            .collect()
    }

    /// Field spec for the PCD builder: (name, size, type, count).
    type FieldSpec = (&'static str, usize, char, usize);

    /// Test-side value of field `f`, element `e` of point `i`.
    fn field_value(points: &[Point], i: usize, name: &str, e: usize) -> f64 {
        match name {
            "x" => f64::from(points[i][0]),
            "y" => f64::from(points[i][1]),
            "z" => f64::from(points[i][2]),
            _ => (i * 7 + e) as f64 % 100.0,
        }
    }

    fn field_bytes(v: f64, size: usize, ty: char) -> Vec<u8> {
        match (ty, size) {
            ('F', 4) => (v as f32).to_le_bytes().to_vec(),
            ('F', 8) => v.to_le_bytes().to_vec(),
            (_, 1) => vec![v as u8],
            (_, 2) => (v as u16).to_le_bytes().to_vec(),
            (_, 4) => (v as u32).to_le_bytes().to_vec(),
            (_, 8) => (v as u64).to_le_bytes().to_vec(),
            _ => unreachable!(),
        }
    }

    fn pcd_header(fields: &[FieldSpec], n: usize, data: &str) -> String {
        let col =
            |f: &dyn Fn(&FieldSpec) -> String| fields.iter().map(f).collect::<Vec<_>>().join(" ");
        format!(
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {}\nSIZE {}\n\
             TYPE {}\nCOUNT {}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n",
            col(&|f| f.0.to_string()),
            col(&|f| f.1.to_string()),
            col(&|f| f.2.to_string()),
            col(&|f| f.3.to_string()),
        )
    }

    fn pcd(fields: &[FieldSpec], points: &[Point], mode: &str) -> Vec<u8> {
        let n = points.len();
        let mut out = pcd_header(fields, n, mode).into_bytes();
        match mode {
            "ascii" => {
                for i in 0..n {
                    let mut toks = Vec::new();
                    for f in fields {
                        for e in 0..f.3 {
                            let v = field_value(points, i, f.0, e);
                            toks.push(if f.2 == 'F' {
                                if f.1 == 4 {
                                    format!("{}", v as f32)
                                } else {
                                    format!("{v}")
                                }
                            } else {
                                format!("{}", v as u64)
                            });
                        }
                    }
                    out.extend_from_slice(toks.join(" ").as_bytes());
                    out.push(b'\n');
                }
            }
            "binary" => {
                for i in 0..n {
                    for f in fields {
                        for e in 0..f.3 {
                            out.extend(field_bytes(field_value(points, i, f.0, e), f.1, f.2));
                        }
                    }
                }
            }
            "binary_compressed" => {
                let mut soa = Vec::new();
                for f in fields {
                    for i in 0..n {
                        for e in 0..f.3 {
                            soa.extend(field_bytes(field_value(points, i, f.0, e), f.1, f.2));
                        }
                    }
                }
                let c = lzf_compress(&soa);
                out.extend_from_slice(&(c.len() as u32).to_le_bytes());
                out.extend_from_slice(&(soa.len() as u32).to_le_bytes());
                out.extend_from_slice(&c);
            }
            _ => unreachable!(),
        }
        out
    }

    /// Naive greedy LZF compressor (test only) producing literal runs and
    /// both short and long back-references.
    fn lzf_compress(input: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut lit: Vec<u8> = Vec::new();
        let flush = |out: &mut Vec<u8>, lit: &mut Vec<u8>| {
            for chunk in lit.chunks(32) {
                out.push((chunk.len() - 1) as u8);
                out.extend_from_slice(chunk);
            }
            lit.clear();
        };
        let mut i = 0;
        while i < input.len() {
            let (mut best_len, mut best_dist) = (0, 0);
            for j in i.saturating_sub(8192)..i {
                let mut l = 0;
                while i + l < input.len() && l < 264 && input[j + l] == input[i + l] {
                    l += 1;
                }
                if l > best_len {
                    (best_len, best_dist) = (l, i - j);
                }
            }
            if best_len >= 3 {
                flush(&mut out, &mut lit);
                let off = best_dist - 1;
                let len = best_len - 2;
                if len < 7 {
                    out.push(((len << 5) | (off >> 8)) as u8);
                } else {
                    out.push(((7 << 5) | (off >> 8)) as u8);
                    out.push((len - 7) as u8);
                }
                out.push((off & 0xff) as u8);
                i += best_len;
            } else {
                lit.push(input[i]);
                i += 1;
            }
        }
        flush(&mut out, &mut lit);
        out
    }

    const XYZI: &[FieldSpec] = &[
        ("x", 4, 'F', 1),
        ("y", 4, 'F', 1),
        ("z", 4, 'F', 1),
        ("intensity", 4, 'F', 1),
    ];
    /// Reordered, mixed types, an F8 coordinate, a COUNT > 1 field, padding.
    const MIXED: &[FieldSpec] = &[
        ("ring", 2, 'U', 1),
        ("z", 8, 'F', 1),
        ("normal", 4, 'F', 3),
        ("x", 4, 'F', 1),
        ("t", 8, 'I', 1),
        ("_", 1, 'U', 3),
        ("y", 4, 'F', 1),
        ("label", 1, 'U', 1),
    ];

    // ---- round trips -------------------------------------------------------

    #[test]
    fn npy_write_read_roundtrip() {
        let pts = sample(50, 1);
        let path = tmp_path("a.npy");
        write_npy(&path, &pts).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(bytes.len() % 4, 0);
        // Header padded so that data starts on a 64-byte boundary.
        assert_eq!((bytes.len() - 50 * 12) % 64, 0);
        assert_eq!(read_cloud(&path, CloudFormat::Auto).unwrap(), pts);
        assert_eq!(read_cloud(&path, CloudFormat::Npy).unwrap(), pts);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn npy_dtypes_versions_orders() {
        let pts = sample(7, 2);
        let n = pts.len();
        for version in [1u8, 2, 3] {
            for m in [3usize, 4, 6] {
                for (descr, isz) in [("<f4", 4), ("<f8", 8), (">f4", 4), (">f8", 8)] {
                    for fortran in [false, true] {
                        // value (i, c): the point for c < 3, a junk value beyond
                        let val = |i: usize, c: usize| -> f64 {
                            if c < 3 {
                                f64::from(pts[i][c])
                            } else {
                                1e3 + c as f64
                            }
                        };
                        let mut data = Vec::new();
                        let mut push = |v: f64| match (descr.as_bytes()[0], isz) {
                            (b'<', 4) => data.extend((v as f32).to_le_bytes()),
                            (b'>', 4) => data.extend((v as f32).to_be_bytes()),
                            (b'<', 8) => data.extend(v.to_le_bytes()),
                            _ => data.extend(v.to_be_bytes()),
                        };
                        if fortran {
                            for c in 0..m {
                                for i in 0..n {
                                    push(val(i, c));
                                }
                            }
                        } else {
                            for i in 0..n {
                                for c in 0..m {
                                    push(val(i, c));
                                }
                            }
                        }
                        let d = npy_dict(descr, fortran, &format!("({n}, {m})"));
                        let f = npy(version, &d, &data);
                        assert_eq!(
                            parse_cloud(&f, CloudFormat::Npy).unwrap(),
                            pts,
                            "v{version} m{m} {descr} fortran {fortran}"
                        );
                        assert_eq!(parse_cloud(&f, CloudFormat::Auto).unwrap(), pts);
                    }
                }
            }
        }
    }

    #[test]
    fn npy_header_syntax_variants() {
        let pts = [[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]];
        let data: Vec<u8> = pts.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        for dict in [
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }",
            "{'descr':'<f4','fortran_order':False,'shape':(2,3)}",
            "{\"shape\": (2L, 3L), \"fortran_order\": False, \"descr\": \"<f4\"}",
            "{ 'descr' : '<f4' ,\n 'fortran_order' : False , 'shape' : [2, 3] , 'extra': None }",
            "{'descr': '=f4', 'fortran_order': False, 'shape': (+2, 3,), }",
        ] {
            assert_eq!(
                parse_cloud(&npy(1, dict, &data), CloudFormat::Npy).unwrap(),
                pts,
                "{dict}"
            );
        }
        // half precision
        let h: Vec<u8> = pts
            .iter()
            .flatten()
            .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
            .collect();
        let f = npy(1, &npy_dict("<f2", false, "(2, 3)"), &h);
        assert_eq!(parse_cloud(&f, CloudFormat::Npy).unwrap(), pts);
        // NUL padding after the dict is tolerated
        let mut f = npy(1, &npy_dict("<f4", false, "(2, 3)"), &data);
        let nl = f.iter().position(|&b| b == b'\n').unwrap();
        f[nl - 1] = 0;
        assert_eq!(parse_cloud(&f, CloudFormat::Npy).unwrap(), pts);
    }

    #[test]
    fn pnv_and_kitti_roundtrip() {
        let pts = sample(33, 3);
        let path = tmp_path("b.bin");
        write_pnv_bin(&path, &pts).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), pnv_bytes(&pts));
        assert_eq!(read_cloud(&path, CloudFormat::Auto).unwrap(), pts);
        assert_eq!(read_cloud(&path, CloudFormat::PnvBin).unwrap(), pts);
        std::fs::write(&path, kitti_bytes(&pts)).unwrap();
        assert_eq!(read_cloud(&path, CloudFormat::KittiBin).unwrap(), pts);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn pcd_roundtrip_all_modes() {
        let pts = sample(40, 4);
        for fields in [XYZI, MIXED] {
            for mode in ["ascii", "binary", "binary_compressed"] {
                let f = pcd(fields, &pts, mode);
                // (ascii goes through `Display`, which round-trips exactly)
                let got = parse_cloud(&f, CloudFormat::Pcd).unwrap();
                assert_eq!(got, pts, "{mode} {fields:?}");
                assert_eq!(parse_cloud(&f, CloudFormat::Auto).unwrap(), pts);
            }
        }
        let path = tmp_path("c.PCD");
        std::fs::write(&path, pcd(MIXED, &pts, "binary")).unwrap();
        assert_eq!(read_cloud(&path, CloudFormat::Auto).unwrap(), pts);
        std::fs::remove_file(&path).unwrap();
    }

    /// A PCL-style binary file built byte by byte (what `pcl::io::savePCDFileBinary`
    /// writes for `PointXYZI`), including the padding `_` field PCL emits for
    /// SSE alignment in some point types and CRLF line ends.
    #[test]
    fn pcd_handmade_binary_file() {
        let mut f = b"# .PCD v0.7 - Point Cloud Data file format\r\n\
VERSION 0.7\r\nFIELDS x y z _ intensity\r\nSIZE 4 4 4 1 4\r\nTYPE F F F U F\r\n\
COUNT 1 1 1 4 1\r\nWIDTH 2\r\nHEIGHT 1\r\nVIEWPOINT 0 0 0 1 0 0 0\r\nPOINTS 2\r\nDATA binary\r\n"
            .to_vec();
        for (x, y, z, i) in [(1.5f32, -2.0f32, 3.25f32, 7.0f32), (0.0, 1e-3, -1e4, 0.5)] {
            f.extend(x.to_le_bytes());
            f.extend(y.to_le_bytes());
            f.extend(z.to_le_bytes());
            f.extend([0xAA; 4]);
            f.extend(i.to_le_bytes());
        }
        assert_eq!(
            f.len() - f.windows(12).position(|w| w == b"DATA binary\r").unwrap() - 13,
            40
        );
        let path = tmp_path("real.pcd");
        std::fs::write(&path, &f).unwrap();
        assert_eq!(
            read_cloud(&path, CloudFormat::Auto).unwrap(),
            vec![[1.5, -2.0, 3.25], [0.0, 1e-3, -1e4]]
        );
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn pcd_organized_and_defaults() {
        // HEIGHT > 1, no POINTS, no COUNT, lowercase DATA value, comments.
        let f = b"# comment\nVERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n\
WIDTH 2\nHEIGHT 2\n# another\nDATA ASCII\n1 2 3\n4 5 6\n\n7 8 9\n10 11 12e0\n";
        assert_eq!(
            parse_cloud(f, CloudFormat::Pcd).unwrap(),
            vec![[1., 2., 3.], [4., 5., 6.], [7., 8., 9.], [10., 11., 12.]]
        );
    }

    // ---- LZF ---------------------------------------------------------------

    #[test]
    fn lzf_known_streams() {
        // literal 'a', then a long back-reference (len 9) at distance 1
        assert_eq!(
            lzf_decompress(&[0x00, b'a', 0xE0, 0x00, 0x00], 10).unwrap(),
            b"aaaaaaaaaa"
        );
        // literals "abc", short back-reference len 3 distance 3
        assert_eq!(
            lzf_decompress(&[0x02, b'a', b'b', b'c', 0x20, 0x02], 6).unwrap(),
            b"abcabc"
        );
        assert_eq!(lzf_decompress(&[], 0).unwrap(), b"");
        // errors
        assert!(lzf_decompress(&[0x00, b'a', 0xE0, 0x00, 0x00], 9).is_err()); // overflow
        assert!(lzf_decompress(&[0x00, b'a', 0xE0, 0x00, 0x00], 11).is_err()); // short
        assert!(lzf_decompress(&[0x20, 0x00], 3).is_err()); // ref before start
        assert!(lzf_decompress(&[0x00, b'a', 0x20, 0x01], 4).is_err()); // distance 2 > 1
        assert!(lzf_decompress(&[0x05, b'a'], 6).is_err()); // literal past input
        assert!(lzf_decompress(&[0x00, b'a', 0xE0], 10).is_err()); // missing ext
        assert!(lzf_decompress(&[0x00, b'a', 0xE0, 0x00], 10).is_err()); // missing offset
        assert!(lzf_decompress(&[0x00, b'a', 0x20], 4).is_err());
        // A hostile claim does not make us allocate it.
        assert!(lzf_decompress(&[0x00, b'a'], usize::MAX).is_err());
    }

    #[test]
    fn lzf_roundtrip_random() {
        let mut r = Rng(99);
        for len in [0usize, 1, 2, 3, 31, 32, 33, 100, 300, 1000, 5000] {
            let alphabet = 1 + r.below(8);
            let data: Vec<u8> = (0..len).map(|_| r.below(alphabet) as u8).collect();
            let c = lzf_compress(&data);
            assert_eq!(lzf_decompress(&c, len).unwrap(), data, "len {len}");
        }
        // long runs use the extended-length form
        let zeros = vec![0u8; 4000];
        let c = lzf_compress(&zeros);
        assert!(c.len() < 60, "{}", c.len());
        assert_eq!(lzf_decompress(&c, 4000).unwrap(), zeros);
    }

    // ---- errors ------------------------------------------------------------

    fn err(bytes: &[u8], f: CloudFormat) -> CloudError {
        match parse_cloud(bytes, f) {
            Ok(p) => panic!("expected an error, got {} points", p.len()),
            Err(e) => {
                // Display never panics and is informative
                assert!(!e.to_string().is_empty());
                e
            }
        }
    }

    #[test]
    fn auto_and_io_errors() {
        let e = read_cloud(Path::new("/nonexistent/x.npy"), CloudFormat::Auto).unwrap_err();
        assert!(matches!(e, CloudError::Io { .. }), "{e}");
        assert!(std::error::Error::source(&e).is_some());
        for p in ["a.txt", "a", "a.ply", "dir.npy/a.xyz"] {
            let e = read_cloud(Path::new(p), CloudFormat::Auto).unwrap_err();
            assert!(matches!(e, CloudError::UnknownExtension { .. }), "{e}");
        }
        assert_eq!(
            CloudFormat::from_path(Path::new("a.NPY")).unwrap(),
            CloudFormat::Npy
        );
        assert_eq!(
            CloudFormat::from_path(Path::new("a.Bin")).unwrap(),
            CloudFormat::PnvBin
        );
        assert!(matches!(
            err(&[0u8; 24], CloudFormat::Auto),
            CloudError::UndetectedFormat
        ));
        assert!(matches!(
            err(b"", CloudFormat::Auto),
            CloudError::UndetectedFormat
        ));
    }

    #[test]
    fn raw_bin_errors() {
        let pts = sample(3, 5);
        let e = err(&pnv_bytes(&pts)[..71], CloudFormat::PnvBin);
        assert!(
            matches!(
                e,
                CloudError::NotMultiple {
                    len: 71,
                    multiple: 24,
                    ..
                }
            ),
            "{e}"
        );
        let e = err(&kitti_bytes(&pts)[..47], CloudFormat::KittiBin);
        assert!(
            matches!(
                e,
                CloudError::NotMultiple {
                    len: 47,
                    multiple: 16,
                    ..
                }
            ),
            "{e}"
        );
        assert!(matches!(
            err(b"", CloudFormat::PnvBin),
            CloudError::Empty { .. }
        ));
        assert!(matches!(
            err(b"", CloudFormat::KittiBin),
            CloudError::Empty { .. }
        ));
        // NaN / inf / f64 overflow to f32 inf
        for (bad, axis) in [(f32::NAN, 1), (f32::INFINITY, 2), (f32::NEG_INFINITY, 0)] {
            let mut p = pts.clone();
            p[2][axis] = bad;
            for (bytes, f) in [
                (pnv_bytes(&p), CloudFormat::PnvBin),
                (kitti_bytes(&p), CloudFormat::KittiBin),
            ] {
                let e = err(&bytes, f);
                assert!(
                    matches!(e, CloudError::NonFinite { point: 2, axis: a, .. } if a == axis),
                    "{e}"
                );
            }
        }
        let mut b = pnv_bytes(&pts);
        b[24..32].copy_from_slice(&1e300f64.to_le_bytes());
        assert!(matches!(
            err(&b, CloudFormat::PnvBin),
            CloudError::NonFinite {
                point: 1,
                axis: 0,
                ..
            }
        ));
        // NaN intensity in KITTI is irrelevant
        let mut b = kitti_bytes(&pts);
        b[12..16].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(parse_cloud(&b, CloudFormat::KittiBin).unwrap(), pts);
    }

    #[test]
    fn npy_errors() {
        use CloudError as E;
        let d3 = |n: usize| vec![0u8; n * 12];
        let ok = npy(1, &npy_dict("<f4", false, "(2, 3)"), &d3(2));
        assert!(parse_cloud(&ok, CloudFormat::Npy).is_ok());

        let case = |dict: &str, data: &[u8]| err(&npy(1, dict, data), CloudFormat::Npy);
        // bad header syntax / content
        for dict in [
            "",
            "{",
            "[1, 2]",
            "{'descr': '<f4', 'fortran_order': False}",
            "{'descr': '<f4', 'shape': (2, 3)}",
            "{'fortran_order': False, 'shape': (2, 3)}",
            "{'descr': '<f4', 'fortran_order': 0, 'shape': (2, 3)}",
            "{'descr': 4, 'fortran_order': False, 'shape': (2, 3)}",
            "{'descr': '<f4', 'descr': '<f4', 'fortran_order': False, 'shape': (2, 3)}",
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3)} junk",
            "{'descr': '<f4', 'fortran_order': Maybe, 'shape': (2, 3)}",
            "{'descr': '<f4, 'fortran_order': False, 'shape': (2, 3)}",
            "{'descr': '<f4' 'fortran_order': False, 'shape': (2, 3)}",
            "{1: '<f4', 'fortran_order': False, 'shape': (2, 3)}",
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3x)}",
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, -)}",
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3.0)}",
            "((((((((((((((((((((((((((((((((((((((((((((((((((",
        ] {
            let e = case(dict, &d3(2));
            assert!(matches!(e, E::BadHeader { .. }), "{dict}: {e}");
        }
        // dtypes
        for descr in ["<i4", "<u1", "|u1", "<c8", "f4", "<f16", "|f4", "<U3", "O"] {
            let e = case(&npy_dict(descr, false, "(2, 3)"), &d3(2));
            assert!(matches!(e, E::UnsupportedDtype { .. }), "{descr}: {e}");
        }
        let e = case(
            "{'descr': [('x', '<f4')], 'fortran_order': False, 'shape': (2,)}",
            &d3(2),
        );
        assert!(matches!(e, E::UnsupportedDtype { .. }), "{e}");
        // shapes, including hostile ones
        for shape in [
            "()",
            "(6,)",
            "6",
            "(2, 2)",
            "(3, 0)",
            "(1, 2, 3)",
            "(-1, 3)",
            "(2, -3)",
            "(18446744073709551616, 3)",
            "(99999999999999999999999999999999999999999999999, 3)",
            "(4611686018427387904, 3)",
            "(1537228672809129302, 3)",
            "(3, 6148914691236517206)",
            "('2', 3)",
            "(None, 3)",
        ] {
            let e = case(&npy_dict("<f4", false, shape), &d3(2));
            assert!(matches!(e, E::BadShape { .. }), "{shape}: {e}");
        }
        // huge but non-overflowing claims: truncated, without allocating
        let e = case(&npy_dict("<f4", false, "(1000000000000, 3)"), &d3(2));
        assert!(
            matches!(
                e,
                E::Truncated {
                    expected: 12_000_000_000_000,
                    got: 24,
                    ..
                }
            ),
            "{e}"
        );
        let e = case(&npy_dict("<f4", false, "(3, 3)"), &d3(2));
        assert!(
            matches!(
                e,
                E::Truncated {
                    expected: 36,
                    got: 24,
                    ..
                }
            ),
            "{e}"
        );
        let e = case(&npy_dict("<f4", false, "(1, 3)"), &d3(2));
        assert!(
            matches!(
                e,
                E::TrailingData {
                    expected: 12,
                    got: 24,
                    ..
                }
            ),
            "{e}"
        );
        let e = case(&npy_dict("<f4", false, "(0, 3)"), &[]);
        assert!(matches!(e, E::Empty { .. }), "{e}");
        // NaN with Fortran order: point index is still the row
        let mut data = d3(3);
        data[4 * (2 * 3 + 1)..][..4].copy_from_slice(&f32::NAN.to_le_bytes()); // (i=1, c=2)
        let e = case(&npy_dict("<f4", true, "(3, 3)"), &data);
        assert!(
            matches!(
                e,
                E::NonFinite {
                    point: 1,
                    axis: 2,
                    ..
                }
            ),
            "{e}"
        );
        let e = case(&npy_dict("<f4", false, "(3, 3)"), &data);
        assert!(
            matches!(
                e,
                E::NonFinite {
                    point: 2,
                    axis: 1,
                    ..
                }
            ),
            "{e}"
        );

        // preamble problems
        for bytes in [
            &b""[..],
            b"\x93NUM",
            b"\x93NUMPY\x01",
            b"\x93NUMPY\x01\x00\x10",
            b"\x93NUMPX\x01\x00\x10\x00",
            b"\x93NUMPY\x04\x00\x10\x00",
            b"\x93NUMPY\x01\x01\x10\x00",
            b"\x93NUMPY\x02\x00\xff\xff\xff\xff{}",
            b"\x93NUMPY\x01\x00\xff\xff{}",
        ] {
            let e = err(bytes, CloudFormat::Npy);
            assert!(matches!(e, E::BadHeader { .. }), "{bytes:?}: {e}");
        }
    }

    #[test]
    fn pcd_errors() {
        use CloudError as E;
        let pts = sample(4, 6);
        let good = String::from_utf8(pcd(XYZI, &pts, "ascii")).unwrap();
        let subst = |from: &str, to: &str| -> Vec<u8> {
            assert!(good.contains(from), "{from}");
            good.replacen(from, to, 1).into_bytes()
        };
        let header_cases = [
            ("FIELDS x y z intensity\n", ""),
            ("SIZE 4 4 4 4\n", ""),
            ("TYPE F F F F\n", ""),
            ("WIDTH 4\n", ""),
            ("DATA ascii\n", ""),
            ("DATA ascii", "DATA text"),
            ("DATA ascii", "DATA"),
            ("SIZE 4 4 4 4", "SIZE 4 4 4"),
            ("TYPE F F F F", "TYPE F F F"),
            ("COUNT 1 1 1 1", "COUNT 1 1 1 1 1"),
            ("COUNT 1 1 1 1", "COUNT 1 1 1 0"),
            ("TYPE F F F F", "TYPE F F F X"),
            ("TYPE F F F F", "TYPE F F F FF"),
            ("SIZE 4 4 4 4", "SIZE 4 4 4 -4"),
            ("SIZE 4 4 4 4", "SIZE 4 4 4 four"),
            ("WIDTH 4", "WIDTH -4"),
            ("WIDTH 4", "WIDTH 4 4"),
            ("WIDTH 4", "WIDTH 99999999999999999999999"),
            ("POINTS 4", "POINTS 5"),
            ("HEIGHT 1", "HEIGHT 4611686018427387904"),
            ("VERSION 0.7", "VERSION 0.7\nWIDTH 4"),
            ("VERSION 0.7", "COLOR red"),
            ("FIELDS x y z intensity", "FIELDS x y x intensity"),
            ("FIELDS x y z intensity", "FIELDS"),
            ("COUNT 1 1 1 1", "COUNT 1 1 1 18446744073709551615"),
        ];
        for (from, to) in header_cases {
            let e = err(&subst(from, to), CloudFormat::Pcd);
            assert!(matches!(e, E::BadHeader { .. }), "{from:?} -> {to:?}: {e}");
        }
        for (from, to) in [
            ("FIELDS x y z intensity", "FIELDS x y q intensity"),
            ("COUNT 1 1 1 1", "COUNT 1 2 1 1"),
        ] {
            let e = err(&subst(from, to), CloudFormat::Pcd);
            assert!(matches!(e, E::BadShape { .. }), "{from:?} -> {to:?}: {e}");
        }
        for (from, to) in [
            ("SIZE 4 4 4 4", "SIZE 4 4 2 4"),
            ("SIZE 4 4 4 4", "SIZE 4 4 4 3"),
            ("TYPE F F F F", "TYPE F I F F"),
        ] {
            let e = err(&subst(from, to), CloudFormat::Pcd);
            assert!(
                matches!(e, E::UnsupportedDtype { .. }),
                "{from:?} -> {to:?}: {e}"
            );
        }
        // a COUNT so large that twice the token count overflows
        let f = b"FIELDS x y z pad\nSIZE 4 4 4 1\nTYPE F F F U\nCOUNT 1 1 1 9223372036854775807\n\
WIDTH 1\nDATA ascii\n1 2 3 4\n";
        assert!(matches!(err(f, CloudFormat::Pcd), E::BadData { .. }));
        let f = b"FIELDS x y z pad\nSIZE 4 4 4 1\nTYPE F F F U\nCOUNT 1 1 1 9223372036854775807\n\
WIDTH 1\nDATA binary\n1234567890123";
        assert!(matches!(
            err(f, CloudFormat::Pcd),
            E::Truncated { got: 13, .. }
        ));
        // header that never reaches DATA
        assert!(matches!(
            err(b"VERSION 0.7\nFIELDS x y z\n", CloudFormat::Pcd),
            E::BadHeader { .. }
        ));
        assert!(matches!(err(b"", CloudFormat::Pcd), E::BadHeader { .. }));
        assert!(matches!(
            err(b"\xff\xfe\n", CloudFormat::Pcd),
            E::BadHeader { .. }
        ));

        // ascii data problems
        let lines: Vec<&str> = good.lines().collect();
        let body_start = lines.iter().position(|l| l.starts_with("DATA")).unwrap() + 1;
        let with_body = |body: &[&str]| {
            let mut s = lines[..body_start].join("\n");
            s.push('\n');
            s.push_str(&body.join("\n"));
            s.into_bytes()
        };
        let e = err(
            &with_body(&lines[body_start..body_start + 3]),
            CloudFormat::Pcd,
        );
        assert!(
            matches!(
                e,
                E::PointCount {
                    expected: 4,
                    got: 3,
                    ..
                }
            ),
            "{e}"
        );
        let mut more: Vec<&str> = lines[body_start..].to_vec();
        more.push("1 2 3 4");
        more.push("1 2 3 4");
        let e = err(&with_body(&more), CloudFormat::Pcd);
        assert!(
            matches!(
                e,
                E::PointCount {
                    expected: 4,
                    got: 6,
                    ..
                }
            ),
            "{e}"
        );
        for bad in [
            "1 2 3",
            "1 2 3 4 5",
            "1 2 x 4",
            "1 2 3 0x4",
            "1 2 3 \u{fffd}",
        ] {
            let mut b: Vec<&str> = lines[body_start..].to_vec();
            b[1] = bad;
            let e = err(&with_body(&b), CloudFormat::Pcd);
            assert!(matches!(e, E::BadData { .. }), "{bad}: {e}");
        }
        for (bad, axis) in [
            ("nan 2 3 4", 0),
            ("1 inf 3 4", 1),
            ("1 2 -inf 4", 2),
            ("1 2 1e39 4", 2),
        ] {
            let mut b: Vec<&str> = lines[body_start..].to_vec();
            b[2] = bad;
            let e = err(&with_body(&b), CloudFormat::Pcd);
            assert!(
                matches!(e, E::NonFinite { point: 2, axis: a, .. } if a == axis),
                "{bad}: {e}"
            );
        }
        // NaN in a non-coordinate field is fine
        let mut b: Vec<&str> = lines[body_start..].to_vec();
        b[0] = "1 2 3 nan";
        assert!(parse_cloud(&with_body(&b), CloudFormat::Pcd).is_ok());
        // empty clouds
        let e0 = pcd(XYZI, &[], "ascii");
        assert!(matches!(err(&e0, CloudFormat::Pcd), E::Empty { .. }));
        let e0 = pcd(XYZI, &[], "binary");
        assert!(matches!(err(&e0, CloudFormat::Pcd), E::Empty { .. }));

        // binary
        let bin = pcd(XYZI, &pts, "binary");
        let e = err(&bin[..bin.len() - 1], CloudFormat::Pcd);
        assert!(
            matches!(
                e,
                E::Truncated {
                    expected: 64,
                    got: 63,
                    ..
                }
            ),
            "{e}"
        );
        let mut long = bin.clone();
        long.push(0);
        assert!(matches!(
            err(&long, CloudFormat::Pcd),
            E::TrailingData {
                expected: 64,
                got: 65,
                ..
            }
        ));
        let mut nan = bin.clone();
        let at = nan.len() - 16 + 4; // last point, y
        nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            err(&nan, CloudFormat::Pcd),
            E::NonFinite {
                point: 3,
                axis: 1,
                ..
            }
        ));
        // hostile POINTS claim against a tiny body
        let huge = pcd_header(XYZI, 1, "binary")
            .replace("WIDTH 1", "WIDTH 4611686018427387903")
            .replace("POINTS 1", "POINTS 4611686018427387903");
        let e = err(huge.as_bytes(), CloudFormat::Pcd);
        assert!(matches!(e, E::BadHeader { .. }), "{e}"); // n * 16 overflows
        let big = pcd_header(XYZI, 1, "binary")
            .replace("WIDTH 1", "WIDTH 1000000000000")
            .replace("POINTS 1", "POINTS 1000000000000");
        let e = err(big.as_bytes(), CloudFormat::Pcd);
        assert!(
            matches!(
                e,
                E::Truncated {
                    expected: 16_000_000_000_000,
                    got: 0,
                    ..
                }
            ),
            "{e}"
        );

        // binary_compressed
        let c = pcd(MIXED, &pts, "binary_compressed");
        let hl = c
            .windows(23)
            .position(|w| w == b"DATA binary_compressed\n")
            .unwrap()
            + 23;
        let e = err(&c[..hl + 7], CloudFormat::Pcd);
        assert!(
            matches!(
                e,
                E::Truncated {
                    expected: 8,
                    got: 7,
                    ..
                }
            ),
            "{e}"
        );
        let e = err(&c[..c.len() - 1], CloudFormat::Pcd);
        assert!(matches!(e, E::Truncated { .. }), "{e}");
        let mut long = c.clone();
        long.push(0);
        assert!(matches!(
            err(&long, CloudFormat::Pcd),
            E::TrailingData { .. }
        ));
        let mut wrong = c.clone();
        wrong[hl + 4..hl + 8].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(err(&wrong, CloudFormat::Pcd), E::BadHeader { .. }));
        let mut corrupt = c.clone();
        corrupt[hl + 8] = 0xFF; // first op becomes a back-reference into nothing
        assert!(matches!(err(&corrupt, CloudFormat::Pcd), E::BadData { .. }));
        // claimed size consistent with a huge header, tiny payload
        let mut hostile = pcd_header(XYZI, 1, "binary_compressed")
            .replace("WIDTH 1", "WIDTH 268435455")
            .replace("POINTS 1", "POINTS 268435455")
            .into_bytes();
        hostile.extend(2u32.to_le_bytes());
        hostile.extend((268435455u32 * 16).to_le_bytes());
        hostile.extend([0x00, 0x00]);
        assert!(matches!(err(&hostile, CloudFormat::Pcd), E::BadData { .. }));
    }

    // ---- robustness ----------------------------------------------------------

    fn samples() -> Vec<(CloudFormat, Vec<u8>)> {
        let pts = sample(5, 7);
        let data: Vec<u8> = pts
            .iter()
            .flatten()
            .flat_map(|v| f64::from(*v).to_be_bytes())
            .collect();
        vec![
            (CloudFormat::Npy, npy_bytes(&pts)),
            (
                CloudFormat::Npy,
                npy(3, &npy_dict(">f8", false, "(5, 3)"), &data),
            ),
            (CloudFormat::PnvBin, pnv_bytes(&pts)),
            (CloudFormat::KittiBin, kitti_bytes(&pts)),
            (CloudFormat::Pcd, pcd(XYZI, &pts, "ascii")),
            (CloudFormat::Pcd, pcd(MIXED, &pts, "binary")),
            (CloudFormat::Pcd, pcd(MIXED, &pts, "binary_compressed")),
        ]
    }

    #[test]
    fn truncation_at_every_byte() {
        for (fmt, full) in samples() {
            let want = parse_cloud(&full, fmt).unwrap();
            assert_eq!(want.len(), 5);
            for cut in 0..full.len() {
                let r = parse_cloud(&full[..cut], fmt);
                match (fmt, r) {
                    (_, Err(_)) => {}
                    // a whole number of records of a raw format is a valid, shorter cloud
                    (CloudFormat::PnvBin, Ok(p)) => {
                        assert_eq!(cut % 24, 0);
                        assert_eq!(p[..], want[..cut / 24]);
                    }
                    (CloudFormat::KittiBin, Ok(p)) => {
                        assert_eq!(cut % 16, 0);
                        assert_eq!(p[..], want[..cut / 16]);
                    }
                    // ascii: cutting inside the last number may still parse
                    (CloudFormat::Pcd, Ok(p))
                        if full[..cut].ends_with(b"\n") || !full[..cut].contains(&b'\n') =>
                    {
                        panic!("{fmt} cut {cut}: unexpected Ok ({} points)", p.len())
                    }
                    (CloudFormat::Pcd, Ok(p)) => {
                        let last_line = full[..cut].iter().rposition(|&b| b == b'\n').unwrap();
                        assert!(
                            full[last_line + 1..]
                                .iter()
                                .filter(|&&b| b == b'\n')
                                .count()
                                == 1,
                            "{fmt} cut {cut}"
                        );
                        assert_eq!(p[..4], want[..4]);
                    }
                    (_, Ok(p)) => panic!("{fmt} cut {cut}: unexpected Ok ({} points)", p.len()),
                }
            }
        }
    }

    #[test]
    fn random_bytes_and_mutations_never_panic() {
        let formats = [
            CloudFormat::Auto,
            CloudFormat::Npy,
            CloudFormat::PnvBin,
            CloudFormat::KittiBin,
            CloudFormat::Pcd,
        ];
        let mut r = Rng(0xDEAD_BEEF);
        // pure noise, with and without a valid-looking prefix
        for i in 0..3000 {
            let len = r.below(300);
            let mut b: Vec<u8> = (0..len).map(|_| r.next() as u8).collect();
            match i % 3 {
                0 => b
                    .splice(0..0, b"\x93NUMPY\x01\x00".iter().copied())
                    .for_each(drop),
                1 => b
                    .splice(
                        0..0,
                        b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nDATA binary_compressed\n"
                            .iter()
                            .copied(),
                    )
                    .for_each(drop),
                _ => {}
            }
            for f in formats {
                let _ = parse_cloud(&b, f);
            }
        }
        // mutations of valid files: flip bytes, splice digits/keywords
        let samples = samples();
        let tokens: [&[u8]; 8] = [
            b"9999999999999999999999",
            b"-1",
            b"0",
            b"\n",
            b" ",
            b"(",
            b",",
            b"nan",
        ];
        for i in 0..6000 {
            let (fmt, base) = &samples[i % samples.len()];
            let mut b = base.clone();
            for _ in 0..1 + r.below(4) {
                if b.is_empty() {
                    break;
                }
                let at = r.below(b.len());
                match r.below(3) {
                    0 => b[at] = r.next() as u8,
                    1 => {
                        let t = tokens[r.below(tokens.len())];
                        b.splice(at..at, t.iter().copied()).for_each(drop);
                    }
                    _ => {
                        let end = (at + 1 + r.below(8)).min(b.len());
                        b.drain(at..end);
                    }
                }
            }
            let _ = parse_cloud(&b, *fmt);
            let _ = parse_cloud(&b, CloudFormat::Auto);
        }
    }

    #[test]
    fn error_display_messages() {
        let e = CloudError::Truncated {
            format: CloudFormat::Npy,
            expected: 36,
            got: 24,
        };
        assert_eq!(
            e.to_string(),
            "npy: truncated: expected 36 bytes of data, got 24"
        );
        let e = CloudError::NonFinite {
            format: CloudFormat::Pcd,
            point: 3,
            axis: 1,
            value: f32::NAN,
        };
        assert_eq!(
            e.to_string(),
            "pcd: point 3 has a non-finite y coordinate (NaN)"
        );
        let e = CloudError::NotMultiple {
            format: CloudFormat::PnvBin,
            len: 71,
            multiple: 24,
        };
        assert_eq!(
            e.to_string(),
            "PointNetVLAD bin: file length 71 is not a multiple of the 24-byte record size"
        );
        let e = CloudError::TrailingData {
            format: CloudFormat::Pcd,
            expected: 64,
            got: 65,
        };
        assert!(e
            .to_string()
            .starts_with("pcd: 1 unexpected trailing bytes"));
        assert!(std::error::Error::source(&e).is_none());
    }
}
