//! The CLI against damaged input: blobs, clouds and checkpoints damaged in
//! many ways (bit flips at random offsets, truncations at random lengths,
//! garbage, hostile sizes in headers: npy shape, pcd POINTS / WIDTH / SIZE /
//! COUNT, LZF sizes, safetensors header length and shapes) are fed to the
//! `bpt-convert describe` and `bpt-convert convert` binaries.
//!
//! Every damaged input must end with exit code 1 and a one-line `error: ...`
//! message on stderr (nothing on stdout, no output file left behind by
//! `convert`); none may exit 101 (a panic), die by a signal, or use more
//! than 10 s of CPU (it is killed then, and that is a failure). On Linux the
//! limit counts the child's CPU time (`/proc/PID/schedstat`), so a loaded
//! machine cannot fail a fast run; a wall-clock backstop of 300 s catches a
//! child that blocks without using CPU. Elsewhere the limit is 10 s of wall
//! time.
//!
//! A blob is protected by its CRC, so every damaged blob is an error. A bit
//! flip inside the *data* of a cloud or a checkpoint can leave a perfectly
//! valid file (other coordinates, other weights): for those cases the
//! expected exit code (0 or 1) is what the library says in-process
//! (`parse_cloud` + `Model::describe`, `Checkpoint::parse` + `convert`), and
//! a 0 must come with a descriptor (or a blob that loads). Hostile headers,
//! truncations and garbage must always be errors.
//!
//! Afterwards the intact model and cloud still give the right descriptor:
//! the same bits as in-process, and the golden descriptor of the NumPy
//! reference within its tolerance.

mod common;

use bpt_convert::blobfile::AlignedBytes;
use bpt_convert::checkpoint::Checkpoint;
use bpt_convert::cloud::{parse_cloud, CloudFormat};
use bpt_core::crc32::crc32;
use bpt_core::Precision;
use common::*;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// CPU time a run may use (wall time where the CPU time cannot be read).
const TIME_LIMIT: Duration = Duration::from_secs(10);
/// Wall time any run may take.
const WALL_BACKSTOP: Duration = Duration::from_secs(300);
const CLOUD: &str = "tests/fixtures/clouds/small_uniform_256.npy";

/// CPU time used so far by process `pid` (Linux: the first field of
/// `/proc/PID/schedstat`, nanoseconds on the CPU), or `None`. It is the main
/// thread's time; `describe` and `convert`, the commands run here, are
/// single-threaded (a multi-threaded one would be caught by the backstop).
fn cpu_time(pid: u32) -> Option<Duration> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/schedstat")).ok()?;
    let ns: u64 = s.split_whitespace().next()?.parse().ok()?;
    Some(Duration::from_nanos(ns))
}

/// SplitMix64, for reproducible damage.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("bpt-damage-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
    fn write(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let p = self.0.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// How a run of the binary ended.
struct Outcome {
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

/// Runs `bpt-convert args...`, killing it after [`TIME_LIMIT`] of CPU time
/// (or of wall time where that cannot be read), or after [`WALL_BACKSTOP`]:
/// a failure.
fn run(case: &str, dir: &Path, args: &[&std::ffi::OsStr]) -> Outcome {
    let (out_path, err_path) = (dir.join("stdout.txt"), dir.join("stderr.txt"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_bpt-convert"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out_path).unwrap())
        .stderr(std::fs::File::create(&err_path).unwrap())
        .spawn()
        .expect("spawn bpt-convert");
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        let wall = start.elapsed();
        let (used, what) = cpu_time(child.id()).map_or((wall, "wall"), |cpu| (cpu, "CPU"));
        if used > TIME_LIMIT || wall > WALL_BACKSTOP {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{case}: still running after {used:?} of {what} time, {wall:?} of wall time (killed)");
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            panic!("{case}: killed by signal {sig}");
        }
    }
    Outcome {
        code: status.code(),
        stdout: std::fs::read_to_string(&out_path).unwrap_or_default(),
        stderr: std::fs::read_to_string(&err_path).unwrap_or_default(),
    }
}

/// Exit 1 with one `error:` line on stderr and nothing on stdout.
fn assert_clean_error(case: &str, o: &Outcome) {
    assert_ne!(o.code, Some(101), "{case}: panicked: {}", o.stderr);
    assert_eq!(o.code, Some(1), "{case}: exit code, stderr: {}", o.stderr);
    let err = o.stderr.trim_end();
    assert!(
        err.starts_with("error: ") && err.lines().count() == 1,
        "{case}: not a one-line message: {:?}",
        o.stderr
    );
    assert!(
        !err.chars().any(|c| c.is_control()),
        "{case}: control character in the message: {err:?}"
    );
    assert!(
        o.stdout.is_empty(),
        "{case}: output on failure: {}",
        o.stdout
    );
}

/// Counts of what the damage did, for the summary line.
#[derive(Default)]
struct Tally {
    errors: usize,
    still_valid: usize,
}

impl Tally {
    /// Checks `o` against the expected result (`ok`: the library accepts the input).
    fn check(&mut self, case: &str, o: &Outcome, ok: bool) {
        if ok {
            assert_eq!(
                o.code,
                Some(0),
                "{case}: the library accepts it, the CLI says {}",
                o.stderr
            );
            self.still_valid += 1;
        } else {
            assert_clean_error(case, o);
            self.errors += 1;
        }
    }
}

// ---------------------------------------------------------------------------
// Inputs.

fn small_model() -> Vec<u8> {
    blob("small.safetensors", &small_opts(Precision::Binary))
        .bytes()
        .to_vec()
}

fn fix_crc(b: &mut [u8]) {
    let n = b.len();
    let c = crc32(&b[..n - 4]);
    b[n - 4..].copy_from_slice(&c.to_le_bytes());
}

fn set_u32(b: &mut [u8], off: usize, v: u32) {
    b[off..off + 4].copy_from_slice(&v.to_le_bytes());
}

fn npy(dict: &str, data: &[u8]) -> Vec<u8> {
    let mut h = dict.as_bytes().to_vec();
    let pad = (64 - (10 + h.len() + 1) % 64) % 64;
    h.resize(h.len() + pad, b' ');
    h.push(b'\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(data);
    out
}

fn f32s(points: &[[f32; 3]]) -> Vec<u8> {
    points
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect()
}

fn npy_f4(points: &[[f32; 3]]) -> Vec<u8> {
    let dict = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, 3), }}",
        points.len()
    );
    npy(&dict, &f32s(points))
}

fn pcd_header(
    fields: &str,
    size: &str,
    ty: &str,
    count: &str,
    w: &str,
    points: &str,
    data: &str,
) -> String {
    format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\n\
         TYPE {ty}\nCOUNT {count}\nWIDTH {w}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n"
    )
}

fn pcd_ascii(points: &[[f32; 3]]) -> Vec<u8> {
    let n = points.len().to_string();
    let mut s = pcd_header("x y z", "4 4 4", "F F F", "1 1 1", &n, &n, "ascii");
    for p in points {
        s += &format!("{} {} {}\n", p[0], p[1], p[2]);
    }
    s.into_bytes()
}

fn pcd_binary(points: &[[f32; 3]]) -> Vec<u8> {
    let n = points.len().to_string();
    let mut b = pcd_header("x y z", "4 4 4", "F F F", "1 1 1", &n, &n, "binary").into_bytes();
    b.extend_from_slice(&f32s(points));
    b
}

/// binary_compressed with literal-only LZF runs (structure of arrays).
fn pcd_lzf(points: &[[f32; 3]], csize: Option<u32>, usize_: Option<u32>) -> Vec<u8> {
    let n = points.len().to_string();
    let mut b = pcd_header(
        "x y z",
        "4 4 4",
        "F F F",
        "1 1 1",
        &n,
        &n,
        "binary_compressed",
    )
    .into_bytes();
    let soa: Vec<u8> = (0..3)
        .flat_map(|a| points.iter().flat_map(move |p| p[a].to_le_bytes()))
        .collect();
    let mut lzf = Vec::new();
    for chunk in soa.chunks(32) {
        lzf.push((chunk.len() - 1) as u8);
        lzf.extend_from_slice(chunk);
    }
    b.extend_from_slice(&csize.unwrap_or(lzf.len() as u32).to_le_bytes());
    b.extend_from_slice(&usize_.unwrap_or(soa.len() as u32).to_le_bytes());
    b.extend_from_slice(&lzf);
    b
}

fn pnv_bin(points: &[[f32; 3]]) -> Vec<u8> {
    points
        .iter()
        .flatten()
        .flat_map(|&v| f64::from(v).to_le_bytes())
        .collect()
}

fn kitti_bin(points: &[[f32; 3]]) -> Vec<u8> {
    points
        .iter()
        .flat_map(|p| [p[0], p[1], p[2], 0.5])
        .flat_map(|v| v.to_le_bytes())
        .collect()
}

/// Whether the library describes `cloud` (in `format`) with `model`: the
/// oracle for damage that may leave a valid file.
fn library_describes(model: &[u8], cloud: &[u8], format: CloudFormat) -> bool {
    let blob = AlignedBytes::new(model);
    let Ok(m) = bpt_rt::Model::from_bytes(blob.bytes()) else {
        return false;
    };
    let Ok(points) = parse_cloud(cloud, format) else {
        return false;
    };
    let mut arena = vec![0u8; m.arena_bytes(points.len())];
    let mut out = vec![0f32; m.d_out()];
    m.describe(&points, &mut arena, &mut out).is_ok()
}

/// Flips `bits` random bits in `range`.
fn flipped(
    rng: &mut Rng,
    base: &[u8],
    range: std::ops::Range<usize>,
    bits: usize,
) -> (Vec<u8>, Vec<usize>) {
    let mut b = base.to_vec();
    let mut at = Vec::new();
    for _ in 0..bits {
        let i = range.start + rng.below(range.len());
        b[i] ^= 1 << rng.below(8);
        at.push(i);
    }
    (b, at)
}

// ---------------------------------------------------------------------------
// describe: damaged blobs.

#[test]
fn describe_rejects_every_damaged_blob() {
    let dir = Dir::new("blob");
    let model = small_model();
    let cloud = root().join(CLOUD);
    let mut rng = Rng(0xB10B);
    let mut cases: Vec<(String, Vec<u8>)> = Vec::new();
    let len = model.len();
    for k in 0..40 {
        let (b, at) = flipped(&mut rng, &model, 0..len, 1 + k % 3);
        cases.push((format!("bit flips at {at:?}"), b));
    }
    for _ in 0..6 {
        let mut b = model.clone();
        let at = rng.below(len - 8);
        let n = 1 + rng.below(8);
        let burst = rng.bytes(n);
        b[at..at + burst.len()].copy_from_slice(&burst);
        cases.push((format!("random bytes at {at}"), b));
    }
    let mut cuts = vec![0, 1, 4, 35, 36, 37, len / 2, len - 4, len - 1];
    cuts.extend((0..12).map(|_| rng.below(len)));
    for c in cuts {
        cases.push((format!("truncated to {c} bytes"), model[..c].to_vec()));
    }
    let mut longer = model.clone();
    longer.extend_from_slice(b"trailing");
    cases.push(("trailing bytes".into(), longer));
    for n in [1, 100, 5000, len] {
        cases.push((format!("{n} random bytes"), rng.bytes(n)));
    }
    cases.push(("all zero".into(), vec![0; len]));
    cases.push(("all 0xff".into(), vec![0xFF; len]));
    cases.push(("text".into(), b"BPTM is not a model\n".to_vec()));
    let mut magic_only = model[..36].to_vec();
    set_u32(&mut magic_only, 8, 36);
    cases.push(("a header and a CRC of garbage".into(), magic_only));
    // Hostile sizes behind a valid CRC.
    let table = u32::from_le_bytes(model[20..24].try_into().unwrap()) as usize;
    for (what, off, v) in [
        ("total_len u32::MAX", 8, u32::MAX),
        ("config_len u32::MAX", 12, u32::MAX),
        ("config_len 200", 12, 200),
        ("layer_count u32::MAX", 16, u32::MAX),
        ("layer_table_off u32::MAX", 20, u32::MAX),
        ("data_off 0xFFFF_FFF0", 24, 0xFFFF_FFF0),
        ("c_in of layer 0 u32::MAX", table + 4, u32::MAX),
        (
            "weight_off of layer 3 0xFFFF_FFF0",
            table + 3 * 48 + 12,
            0xFFFF_FFF0,
        ),
        (
            "weight_len of layer 7 0x7FFF_FFFF",
            table + 7 * 48 + 16,
            0x7FFF_FFFF,
        ),
        (
            "shift_off of layer 9 misaligned",
            table + 9 * 48 + 28,
            0x1004,
        ),
    ] {
        let mut b = model.clone();
        set_u32(&mut b, off, v);
        fix_crc(&mut b);
        cases.push((format!("{what} (CRC fixed)"), b));
    }
    // A configuration the cloud cannot satisfy: s1_points 65536 (the
    // postcard varint of 64 is one byte; re-encode the whole blob).
    let (cfg, mut layers) = {
        let a = AlignedBytes::new(&model);
        let m = bpt_core::Blob::parse(a.bytes()).unwrap();
        let sec = |o: u32, l: u32| model[o as usize..(o + l) as usize].to_vec();
        let layers: Vec<_> = m
            .records()
            .iter()
            .map(|r| bpt_convert::convert::LayerData {
                record: *r,
                weight: sec(r.weight_off, r.weight_len),
                scale: sec(r.scale_off, r.scale_len),
                shift: sec(r.shift_off, r.shift_len),
            })
            .collect();
        (m.config, layers)
    };
    let mut big = cfg;
    big.s1_points = 65536;
    big.s2_points = 65536;
    big.s1_k = 16384;
    big.s2_k = 16384;
    cases.push((
        "s1_points 65536, k 16384 (valid blob, cloud of 256)".into(),
        bpt_convert::convert::write_blob(&big, &mut layers).unwrap(),
    ));

    let mut tally = Tally::default();
    for (case, bytes) in &cases {
        let m = dir.write("model.bpt", bytes);
        let o = run(
            case,
            &dir.0,
            &["describe".as_ref(), m.as_os_str(), cloud.as_os_str()],
        );
        tally.check(&format!("describe, blob {case}"), &o, false);
    }
    // Not a file at all.
    let o = run(
        "model is a directory",
        &dir.0,
        &["describe".as_ref(), dir.0.as_os_str(), cloud.as_os_str()],
    );
    assert_clean_error("model is a directory", &o);
    let missing = dir.0.join("missing.bpt");
    let o = run(
        "missing model",
        &dir.0,
        &["describe".as_ref(), missing.as_os_str(), cloud.as_os_str()],
    );
    assert_clean_error("missing model", &o);
    eprintln!(
        "damaged blobs: {} cases, every one exit 1",
        tally.errors + 2
    );
    assert_intact_describes(&dir, &model);
}

// ---------------------------------------------------------------------------
// describe: damaged clouds.

struct CloudCase {
    case: String,
    /// File extension (the CLI picks the reader by it).
    ext: &'static str,
    bytes: Vec<u8>,
    /// `Some(format)`: may still be valid, the library decides; `None`: must fail.
    oracle: Option<CloudFormat>,
    /// Pass `--kitti`.
    kitti: bool,
}

#[test]
fn describe_rejects_damaged_clouds() {
    let dir = Dir::new("cloud");
    let model = small_model();
    let mpath = dir.write("model.bpt", &model);
    let points = cloud(CLOUD);
    let mut rng = Rng(0xC10D);
    let mut tally = Tally::default();

    let mut cases: Vec<CloudCase> = Vec::new();
    let mut add = |oracle: Option<CloudFormat>,
                   kitti: bool,
                   case: String,
                   ext: &'static str,
                   bytes: Vec<u8>| {
        cases.push(CloudCase {
            case,
            ext,
            bytes,
            oracle,
            kitti,
        })
    };
    let must_fail =
        |add: &mut dyn FnMut(Option<CloudFormat>, bool, String, &'static str, Vec<u8>),
         case: String,
         ext: &'static str,
         bytes: Vec<u8>| add(None, false, case, ext, bytes);
    let intact: [(&str, Vec<u8>, CloudFormat); 5] = [
        ("npy", npy_f4(&points), CloudFormat::Npy),
        ("pcd", pcd_ascii(&points), CloudFormat::Pcd),
        ("pcd", pcd_binary(&points), CloudFormat::Pcd),
        ("pcd", pcd_lzf(&points, None, None), CloudFormat::Pcd),
        ("bin", pnv_bin(&points), CloudFormat::PnvBin),
    ];

    // Hostile npy headers.
    let data = f32s(&points);
    for shape in [
        "(99999999999999, 3)",
        "(4611686018427387904, 3)",
        "(18446744073709551616, 3)",
        "(340282366920938463463374607431768211456, 3)",
        "(-1, 3)",
        "(256, 2)",
        "(256,)",
        "(256, 3, 1)",
        "(0, 3)",
        "(1, 768)",
        "()",
        "(256, 3",
    ] {
        let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
        must_fail(
            &mut add,
            format!("npy shape {shape}"),
            "npy",
            npy(&dict, &data),
        );
    }
    for descr in ["<i4", "<c8", "|O", "<U1", "f4 ", "", "<f16", "<f4<f4"] {
        let dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': (256, 3), }}");
        must_fail(
            &mut add,
            format!("npy dtype {descr:?}"),
            "npy",
            npy(&dict, &data),
        );
    }
    must_fail(
        &mut add,
        "npy fortran_order 'maybe'".into(),
        "npy",
        npy(
            "{'descr': '<f4', 'fortran_order': 'maybe', 'shape': (256, 3), }",
            &data,
        ),
    );
    let mut hl = npy_f4(&points);
    hl[8..10].copy_from_slice(&0xFFFFu16.to_le_bytes());
    must_fail(&mut add, "npy header length 65535".into(), "npy", hl);
    let mut v9 = npy_f4(&points);
    v9[6] = 9;
    must_fail(&mut add, "npy version 9".into(), "npy", v9);
    let mut v2 = b"\x93NUMPY\x02\x00".to_vec();
    v2.extend_from_slice(&u32::MAX.to_le_bytes());
    v2.extend_from_slice(b"{'descr': '<f4'");
    must_fail(&mut add, "npy v2 header length u32::MAX".into(), "npy", v2);
    for (what, v) in [
        ("NaN", f32::NAN),
        ("inf", f32::INFINITY),
        ("-inf", f32::NEG_INFINITY),
    ] {
        let mut p = points.clone();
        p[17][1] = v;
        must_fail(
            &mut add,
            format!("npy with a {what} coordinate"),
            "npy",
            npy_f4(&p),
        );
    }
    let f8 = npy(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (256, 3), }",
        &pnv_bin(&points)
            .chunks(8)
            .enumerate()
            .flat_map(|(i, c)| {
                if i == 40 {
                    1e300f64.to_le_bytes()
                } else {
                    c.try_into().unwrap()
                }
            })
            .collect::<Vec<u8>>(),
    );
    must_fail(&mut add, "npy f8 value beyond f32".into(), "npy", f8);
    must_fail(
        &mut add,
        "npy with 10 points (< s1_points)".into(),
        "npy",
        npy_f4(&points[..10]),
    );
    must_fail(
        &mut add,
        "npy with 63 points".into(),
        "npy",
        npy_f4(&points[..63]),
    );
    must_fail(&mut add, "empty .npy".into(), "npy", Vec::new());
    must_fail(
        &mut add,
        "pcd content in a .npy".into(),
        "npy",
        pcd_ascii(&points),
    );

    // Hostile pcd headers.
    let n = points.len().to_string();
    let hostile_pcd = [
        (
            "POINTS 4294967295",
            pcd_header(
                "x y z",
                "4 4 4",
                "F F F",
                "1 1 1",
                &n,
                "4294967295",
                "binary",
            ),
        ),
        (
            "WIDTH and POINTS 2^62",
            pcd_header(
                "x y z",
                "4 4 4",
                "F F F",
                "1 1 1",
                "4611686018427387904",
                "4611686018427387904",
                "binary",
            ),
        ),
        (
            "WIDTH 99999999999999999999",
            pcd_header(
                "x y z",
                "4 4 4",
                "F F F",
                "1 1 1",
                "99999999999999999999",
                &n,
                "binary",
            ),
        ),
        (
            "WIDTH -1",
            pcd_header("x y z", "4 4 4", "F F F", "1 1 1", "-1", &n, "binary"),
        ),
        (
            "POINTS != WIDTH",
            pcd_header("x y z", "4 4 4", "F F F", "1 1 1", &n, "255", "binary"),
        ),
        (
            "SIZE 0",
            pcd_header("x y z", "0 4 4", "F F F", "1 1 1", &n, &n, "binary"),
        ),
        (
            "SIZE 3",
            pcd_header("x y z", "3 4 4", "F F F", "1 1 1", &n, &n, "binary"),
        ),
        (
            "COUNT 2^62",
            pcd_header(
                "x y z",
                "4 4 4",
                "F F F",
                "4611686018427387904 1 1",
                &n,
                &n,
                "binary",
            ),
        ),
        (
            "COUNT 0",
            pcd_header("x y z", "4 4 4", "F F F", "1 0 1", &n, &n, "binary"),
        ),
        (
            "no z field",
            pcd_header("x y w", "4 4 4", "F F F", "1 1 1", &n, &n, "binary"),
        ),
        (
            "x as an integer",
            pcd_header("x y z", "4 4 4", "I F F", "1 1 1", &n, &n, "binary"),
        ),
        (
            "fewer SIZE than FIELDS",
            pcd_header("x y z", "4 4", "F F F", "1 1 1", &n, &n, "binary"),
        ),
        (
            "DATA binary_lzma",
            pcd_header("x y z", "4 4 4", "F F F", "1 1 1", &n, &n, "binary_lzma"),
        ),
    ];
    for (what, h) in hostile_pcd {
        let mut b = h.into_bytes();
        b.extend_from_slice(&data);
        must_fail(&mut add, format!("pcd {what}"), "pcd", b);
    }
    for (what, c, u) in [
        ("compressed size u32::MAX", Some(u32::MAX), None),
        ("uncompressed size u32::MAX", None, Some(u32::MAX)),
        ("uncompressed size 0", None, Some(0)),
        ("compressed size 0", Some(0), None),
    ] {
        must_fail(
            &mut add,
            format!("pcd lzf {what}"),
            "pcd",
            pcd_lzf(&points, c, u),
        );
    }
    let mut ascii = pcd_ascii(&points);
    ascii.extend_from_slice(b"nan 0 0\n");
    must_fail(
        &mut add,
        "pcd ascii with an extra point".into(),
        "pcd",
        ascii,
    );
    let mut p = points.clone();
    p[3][0] = f32::NAN;
    must_fail(&mut add, "pcd ascii with NaN".into(), "pcd", pcd_ascii(&p));
    must_fail(
        &mut add,
        "pcd ascii with 10 points".into(),
        "pcd",
        pcd_ascii(&points[..10]),
    );
    must_fail(
        &mut add,
        "pcd header only".into(),
        "pcd",
        pcd_header("x y z", "4 4 4", "F F F", "1 1 1", "0", "0", "binary").into_bytes(),
    );
    must_fail(&mut add, "empty .pcd".into(), "pcd", Vec::new());

    // Raw .bin files.
    must_fail(
        &mut add,
        "pnv bin not a multiple of 24".into(),
        "bin",
        pnv_bin(&points)[..1000].to_vec(),
    );
    must_fail(&mut add, "empty .bin".into(), "bin", Vec::new());
    let mut nan = pnv_bin(&points);
    nan[800..808].copy_from_slice(&f64::NAN.to_le_bytes());
    must_fail(&mut add, "pnv bin with NaN".into(), "bin", nan);
    must_fail(
        &mut add,
        "pnv bin with 60 points".into(),
        "bin",
        pnv_bin(&points[..60]),
    );

    // Random garbage and truncations of every format: always errors.
    for (ext, b, _) in &intact {
        for _ in 0..6 {
            let cut = rng.below(b.len());
            must_fail(
                &mut add,
                format!("{ext} truncated to {cut} of {}", b.len()),
                ext,
                b[..cut].to_vec(),
            );
        }
        let n = 1 + rng.below(4000);
        let g = rng.bytes(n);
        // 24 * k random bytes may be a valid PointNetVLAD cloud; keep it odd.
        let g = if g.len().is_multiple_of(8) {
            g[1..].to_vec()
        } else {
            g
        };
        must_fail(
            &mut add,
            format!("{} random bytes as .{ext}", g.len()),
            ext,
            g,
        );
    }
    // Bit flips anywhere: a flip in a coordinate may leave a valid cloud, so
    // the library decides (a flip in a header almost always makes an error).
    for (ext, b, fmt) in &intact {
        for k in 0..10 {
            let (f, at) = flipped(&mut rng, b, 0..b.len(), 1 + k % 2);
            add(
                Some(*fmt),
                false,
                format!("{ext} bit flips at {at:?}"),
                ext,
                f,
            );
        }
    }
    // KITTI with --kitti: flips are decided by the library, truncations fail.
    let kitti = kitti_bin(&points);
    for k in 0..6 {
        let (f, at) = flipped(&mut rng, &kitti, 0..kitti.len(), 1 + k % 2);
        add(
            Some(CloudFormat::KittiBin),
            true,
            format!("kitti bit flips at {at:?}"),
            "bin",
            f,
        );
        let cut = (rng.below(kitti.len() / 16) * 16 + 1 + rng.below(15)).min(kitti.len() - 1);
        add(
            None,
            true,
            format!("kitti truncated to {cut} (not a multiple of 16)"),
            "bin",
            kitti[..cut].to_vec(),
        );
    }

    for CloudCase {
        case,
        ext,
        bytes,
        oracle,
        kitti,
    } in &cases
    {
        let c = dir.write(&format!("cloud.{ext}"), bytes);
        let mut args = vec!["describe".as_ref(), mpath.as_os_str(), c.as_os_str()];
        if *kitti {
            args.push("--kitti".as_ref());
        }
        let o = run(case, &dir.0, &args);
        let ok = oracle.is_some_and(|f| library_describes(&model, bytes, f));
        let case = format!("describe, cloud {case}");
        tally.check(&case, &o, ok);
        if ok {
            assert_eq!(o.stdout.lines().count(), 1, "{case}: {}", o.stdout);
        }
    }
    eprintln!(
        "damaged clouds: {} cases, {} exit 1, {} still valid clouds (bit flips in the coordinates) exit 0",
        cases.len(),
        tally.errors,
        tally.still_valid
    );
    assert!(tally.errors > 100);
    assert_intact_describes(&dir, &model);
}

// ---------------------------------------------------------------------------
// convert: damaged checkpoints.

const SMALL: [&str; 8] = [
    "--s1-points",
    "64",
    "--s1-k",
    "8",
    "--s2-points",
    "32",
    "--s2-k",
    "8",
];

fn library_converts(bytes: &[u8]) -> bool {
    let Ok(ck) = Checkpoint::parse(bytes) else {
        return false;
    };
    let Ok(out) = bpt_convert::convert::convert(&ck, &small_opts(Precision::Binary)) else {
        return false;
    };
    bpt_rt::Model::from_bytes(AlignedBytes::new(&out.blob).bytes()).is_ok()
}

/// A safetensors file from a header (JSON) and a data buffer.
fn safetensors(header: &str, data: &[u8]) -> Vec<u8> {
    let mut b = (header.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(header.as_bytes());
    b.extend_from_slice(data);
    b
}

#[test]
fn convert_rejects_damaged_checkpoints() {
    let dir = Dir::new("ckpt");
    let good = std::fs::read(root().join("tests/fixtures/ckpt/small.safetensors")).unwrap();
    let hlen = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let mut rng = Rng(0xC4EC);
    // (case, bytes, oracle decides)
    let mut cases: Vec<(String, Vec<u8>, bool)> = Vec::new();
    for v in [
        u64::MAX,
        1 << 40,
        (good.len() as u64) + 1,
        0,
        1,
        7,
        hlen as u64 - 1,
        hlen as u64 + 1,
    ] {
        let mut b = good.clone();
        b[..8].copy_from_slice(&v.to_le_bytes());
        cases.push((format!("header length {v}"), b, false));
    }
    for (what, h, d) in [
        (
            "shape 2^32 x 2^32",
            r#"{"conv1.weight":{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,16]}}"#,
            16,
        ),
        (
            "shape overflowing usize",
            r#"{"conv1.weight":{"dtype":"F32","shape":[18446744073709551615,2],"data_offsets":[0,8]}}"#,
            8,
        ),
        (
            "data_offsets past the end",
            r#"{"conv1.weight":{"dtype":"F32","shape":[4,3],"data_offsets":[0,4800000]}}"#,
            48,
        ),
        (
            "data_offsets reversed",
            r#"{"conv1.weight":{"dtype":"F32","shape":[4,3],"data_offsets":[48,0]}}"#,
            48,
        ),
        (
            "dtype F128",
            r#"{"conv1.weight":{"dtype":"F128","shape":[4,3],"data_offsets":[0,48]}}"#,
            48,
        ),
        (
            "negative shape",
            r#"{"conv1.weight":{"dtype":"F32","shape":[-4,3],"data_offsets":[0,48]}}"#,
            48,
        ),
        ("deeply nested", &("[".repeat(100_000)), 0),
        ("not JSON", "\u{0}\u{1}\u{2}garbage", 0),
        ("empty object", "{}", 0),
        (
            "a valid tiny file with the wrong tensors",
            r#"{"foo":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#,
            8,
        ),
    ] {
        cases.push((
            format!("header {what}"),
            safetensors(h, &vec![0u8; d]),
            false,
        ));
    }
    let mut cuts = vec![0, 1, 7, 8, 9, hlen + 8, hlen + 9, good.len() - 1];
    cuts.extend((0..10).map(|_| rng.below(good.len())));
    for c in cuts {
        cases.push((format!("truncated to {c}"), good[..c].to_vec(), false));
    }
    for n in [3, 100, 10_000] {
        cases.push((format!("{n} random bytes"), rng.bytes(n), false));
    }
    // Bit flips in the header and in the data: the library decides.
    for k in 0..14 {
        let (f, at) = flipped(&mut rng, &good, 0..hlen + 8, 1 + k % 2);
        cases.push((format!("header bit flips at {at:?}"), f, true));
    }
    for k in 0..8 {
        let (f, at) = flipped(&mut rng, &good, hlen + 8..good.len(), 1 + k % 3);
        cases.push((format!("data bit flips at {at:?}"), f, true));
    }
    let mut tally = Tally::default();
    let out = dir.0.join("out.bpt");
    let mut check = |case: &str, bytes: &[u8], ok: bool, extra: &[&str]| {
        let ck = dir.write("ck.safetensors", bytes);
        let _ = std::fs::remove_file(&out);
        let mut args = vec![
            "convert".as_ref(),
            ck.as_os_str(),
            "-o".as_ref(),
            out.as_os_str(),
        ];
        args.extend(SMALL.iter().map(|s| std::ffi::OsStr::new(*s)));
        args.extend(extra.iter().map(|s| std::ffi::OsStr::new(*s)));
        let mut o = run(case, &dir.0, &args);
        let case = format!("convert, checkpoint {case}");
        if o.code == Some(0) {
            // Success prints its summary (and warnings) on stderr.
            o.stderr.clear();
            assert!(
                bpt_rt::Model::from_bytes(AlignedBytes::read(&out).unwrap().bytes()).is_ok(),
                "{case}: the blob written does not load"
            );
        } else {
            assert!(
                !out.exists(),
                "{case}: a failed conversion left {}",
                out.display()
            );
        }
        let leftovers = std::fs::read_dir(&dir.0)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
            .count();
        assert_eq!(leftovers, 0, "{case}: temporary files left behind");
        tally.check(&case, &o, ok);
    };
    for (case, bytes, oracle) in &cases {
        check(case, bytes, *oracle && library_converts(bytes), &[]);
    }
    check("empty file", &[], false, &[]);
    eprintln!(
        "damaged checkpoints: {} cases, {} exit 1, {} still valid (bit flips in the weights) exit 0",
        cases.len() + 1,
        tally.errors,
        tally.still_valid
    );
    assert!(tally.errors > 30);

    // Afterwards the intact checkpoint converts and the blob describes right.
    let ck = dir.write("ck.safetensors", &good);
    let mut args = vec![
        "convert".as_ref(),
        ck.as_os_str(),
        "-o".as_ref(),
        out.as_os_str(),
    ];
    args.extend(SMALL.iter().map(|s| std::ffi::OsStr::new(*s)));
    assert_eq!(run("intact checkpoint", &dir.0, &args).code, Some(0));
    let written = std::fs::read(&out).unwrap();
    assert_eq!(
        written,
        small_model(),
        "the CLI writes the same blob as the library"
    );
    assert_intact_describes(&dir, &written);
}

/// The converter's finding of the fuzzer (docs/FUZZING.md, reproducers in
/// `fuzz/artifacts-found/`): weights that fold past the range of f32
/// (`s * W`), or past f16 with `--real-weights f16`. It used to end in "internal
/// error: written blob does not load: layer N holds a non-finite value",
/// after the unused-tensor warning; now the converter names the tensor.
fn fold_overflow_cases() -> Vec<(&'static str, PathBuf, Vec<&'static str>, &'static str)> {
    let found = root().join("fuzz/artifacts-found");
    vec![
        (
            "small_bf16 mutated by the fuzzer, --precision fp",
            found.join("checkpoint_convert-fp-fold-overflow-crash-25428aef"),
            vec!["--precision", "fp"],
            "pt_last.sa2.trans_conv.weight",
        ),
        (
            "tiny, trans_conv 3e38 with running_var 0.01, --precision fp",
            found.join("checkpoint_convert-fp-fold-overflow-min.safetensors"),
            vec!["--precision", "fp"],
            "pt_last.sa1.trans_conv.weight",
        ),
        (
            "tiny, conv1 1e6, --real-weights f16",
            found.join("checkpoint_convert-f16-overflow-min.safetensors"),
            vec!["--real-weights", "f16"],
            "conv1.weight",
        ),
    ]
}

fn convert_fold_overflow(dir: &Dir, path: &Path, extra: &[&str]) -> Outcome {
    let out = dir.0.join("out.bpt");
    let mut args = vec![
        "convert".as_ref(),
        path.as_os_str(),
        "-o".as_ref(),
        out.as_os_str(),
    ];
    args.extend(SMALL.iter().map(|s| std::ffi::OsStr::new(*s)));
    args.extend(extra.iter().map(|s| std::ffi::OsStr::new(*s)));
    let o = run(&path.display().to_string(), &dir.0, &args);
    assert!(!out.exists(), "{}: output left behind", path.display());
    o
}

#[test]
fn converter_names_the_tensor_that_overflows() {
    let dir = Dir::new("overflow-strict");
    for (case, path, extra, tensor) in fold_overflow_cases() {
        let o = convert_fold_overflow(&dir, &path, &extra);
        assert_clean_error(case, &o);
        assert!(
            o.stderr.contains(tensor),
            "{case}: does not name `{tensor}`: {}",
            o.stderr
        );
    }
}

/// The intact model and cloud give the right descriptor through the CLI:
/// bit-identical to the library, and the NumPy reference's golden within 1e-4.
fn assert_intact_describes(dir: &Dir, model: &[u8]) {
    let m = dir.write("intact.bpt", model);
    let c = root().join(CLOUD);
    let o = run(
        "intact",
        &dir.0,
        &[
            "describe".as_ref(),
            m.as_os_str(),
            c.as_os_str(),
            "--json".as_ref(),
        ],
    );
    assert_eq!(o.code, Some(0), "intact input: {}", o.stderr);
    let v: serde_json::Value = serde_json::from_str(o.stdout.trim()).expect("one JSON line");
    let got = json_descriptor(&v);
    let a = AlignedBytes::new(model);
    let lib = describe(
        &bpt_rt::Model::from_bytes(a.bytes()).unwrap(),
        &cloud(CLOUD),
    );
    let bits = |d: &[f32]| d.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&got), bits(&lib), "CLI and library descriptors differ");
    let (_, want) = golden("small.binary.jsonl")
        .into_iter()
        .find(|(p, _)| p == CLOUD)
        .expect("golden of the cloud");
    assert!(
        rel_l2(&got, &want) <= 1e-4,
        "intact descriptor off the golden"
    );
}
