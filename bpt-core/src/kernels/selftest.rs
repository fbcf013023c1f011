//! The one kernel test runner: every path available on the running target
//! against the [`naive`] twins, on random data and edge shapes.
//!
//! `no_std`, no `alloc`, no panics: fixed stack buffers (about 5 KiB in the
//! deepest frame) and a xorshift PRNG with a fixed seed, so the same cases run
//! on a host, under `qemu-aarch64` and inside Cortex-M firmware. Host tests
//! (`bpt-core/tests/kernels.rs`) call [`run_all_with`] and add larger cases.
//!
//! Shapes covered: binary strides 0..=9 and around the SIMD blocks and the
//! chunk sizes (11, 12, 15, 16, 17, 24, 29..33, 40, 41 words), 0..17 outputs
//! (around the 4-output tiles and the 8-output packed blocks), full and
//! partial last words, inputs starting one word into the buffer, short `x`
//! and short `w`; popcount over 0..=41 words; f32 GEMM with rows 0..9, c_in
//! in {0, 1, 2, 3, 7, 12} and c_out around every column block (0..72), with
//! and without bias, compared bit for bit.

use super::naive;
use super::{GemmRealFn, Kernels, Path};
use crate::attention;
use crate::format::{f16_to_f32, RealWeights};

/// A kernel result that differs from its naive twin.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SelftestFailure {
    /// The path (`"scalar"`, `"avx2"`, ..., or `"dispatch"` for the entry points).
    pub path: &'static str,
    /// The kernel (`"xor_dots"`, `"and_dots"`, `"popcount"`, `"gemm_f32"`, ...).
    pub kernel: &'static str,
    /// The shape: `[stride, outputs, nbits, offset]` for binary kernels,
    /// `[rows, c_in, c_out, offset]` for GEMM.
    pub shape: [usize; 4],
    /// The first differing output.
    pub index: usize,
    /// Expected value (an `i32` as `u32`, or the bits of an `f32`).
    pub expected: u32,
    /// Value computed by the path.
    pub got: u32,
}

impl core::fmt::Display for SelftestFailure {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "{}::{} shape {:?} output {}: expected {:#010x}, got {:#010x}",
            self.path, self.kernel, self.shape, self.index, self.expected, self.got
        )
    }
}

/// Progress reported by [`run_all_with`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Event {
    /// Every case passed on this path.
    Passed {
        /// The path.
        path: Path,
        /// Cases run.
        cases: usize,
    },
    /// The path does not exist on this target or CPU; not run.
    Skipped {
        /// The path.
        path: Path,
    },
    /// The dispatching entry points (which use `path`), including the
    /// f16/i8 GEMM, passed.
    Dispatch {
        /// The path the entry points dispatch to.
        path: Path,
        /// Cases run.
        cases: usize,
    },
}

/// Runs every available path and the entry points; the number of cases.
pub fn run_all() -> Result<usize, SelftestFailure> {
    run_all_with(&mut |_| {})
}

/// [`run_all`], telling `report` what ran and what was skipped.
pub fn run_all_with(report: &mut dyn FnMut(Event)) -> Result<usize, SelftestFailure> {
    let mut total = 0;
    for path in Path::ALL {
        match path.kernels() {
            Some(k) => {
                let cases = run_path(&k, path.name())?;
                report(Event::Passed { path, cases });
                total += cases;
            }
            None => report(Event::Skipped { path }),
        }
    }
    // The entry points `debug_assert!` consistent lengths: no short inputs.
    let cases = run_cases(&DISPATCH, "dispatch", false)?
        + attention_thresholds("dispatch")?
        + f16_widening("dispatch")?;
    report(Event::Dispatch {
        path: super::active().path,
        cases,
    });
    Ok(total + cases)
}

/// Runs every case on one set of kernels, naming it `name` in failures.
pub fn run_path(k: &Kernels, name: &'static str) -> Result<usize, SelftestFailure> {
    run_cases(k, name, true)
}

fn run_cases(k: &Kernels, name: &'static str, short: bool) -> Result<usize, SelftestFailure> {
    let mut rng = Rng::new(0x9E37_79B9_7F4A_7C15);
    let mut cases = binary(k, name, &mut rng, short)?;
    cases += popcounts(k, name, &mut rng)?;
    cases += gemms(k, name, &mut rng)?;
    cases += real_weights(k.gemm_real, name)?;
    Ok(cases)
}

fn dispatch_gemm_f32(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[f32],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    super::gemm(
        x,
        rows,
        c_in,
        &RealWeights::F32(w),
        c_out,
        bias,
        out,
        &mut [],
    )
}

/// The entry points of `kernels` as a set (its `path` field is not used).
const DISPATCH: Kernels = Kernels {
    path: Path::Scalar,
    xor_dots: super::xor_dots,
    and_dots: super::and_dots,
    popcount: super::popcount,
    gemm_f32: dispatch_gemm_f32,
    gemm_real: super::gemm,
};

/// xorshift64* (Vigna): small, fast, good enough for test data.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed (0 is replaced by a fixed constant).
    pub const fn new(seed: u64) -> Rng {
        Rng(if seed == 0 {
            0x2545_F491_4F6C_DD1D
        } else {
            seed
        })
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Next 32 random bits.
    pub fn next_u32(&mut self) -> u32 {
        (self.next_u64() >> 32) as u32
    }

    /// Uniform in `0 .. n` (`n > 0`; 0 if `n == 0`).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }

    /// A word of test bits: uniform, sparse, dense, all 0 or all 1.
    pub fn word(&mut self, pattern: u32) -> u32 {
        match pattern % 5 {
            0 => self.next_u32(),
            1 => self.next_u32() & self.next_u32() & self.next_u32(),
            2 => self.next_u32() | self.next_u32() | self.next_u32(),
            3 => 0,
            _ => u32::MAX,
        }
    }

    /// A test float: uniform in [-2, 2), or with a wide exponent range, or
    /// an exact small integer / signed zero (to exercise rounding and sign).
    pub fn float(&mut self, pattern: u32) -> f32 {
        let r = self.next_u64();
        match pattern % 3 {
            0 => (r >> 40) as f32 * (4.0 / (1u64 << 24) as f32) - 2.0,
            1 => {
                let sign = ((r >> 63) as u32) << 31;
                let exp = 127 - 20 + ((r >> 32) as u32 % 41);
                f32::from_bits(sign | (exp << 23) | (r as u32 & 0x7F_FFFF))
            }
            _ => match r % 4 {
                0 => 0.0,
                1 => -0.0,
                _ => ((r >> 8) % 7) as f32 - 3.0,
            },
        }
    }
}

const STRIDES: [usize; 23] = [
    0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 15, 16, 17, 24, 29, 30, 31, 32, 33, 40, 41,
];
const OUTPUTS: [usize; 14] = [0, 1, 2, 3, 4, 5, 7, 8, 9, 11, 12, 15, 16, 17];
const MAX_STRIDE: usize = 41;
const MAX_OUT: usize = 17;
const W_CAP: usize = MAX_STRIDE * MAX_OUT + 1;
/// Sentinel for outputs a kernel must leave alone.
const UNTOUCHED: i32 = 0x5A5A_5A5A;

fn fail(
    path: &'static str,
    kernel: &'static str,
    shape: [usize; 4],
    index: usize,
    expected: u32,
    got: u32,
) -> SelftestFailure {
    SelftestFailure {
        path,
        kernel,
        shape,
        index,
        expected,
        got,
    }
}

/// Clears the bits of `row` (`words` words) past `nbits`.
fn mask_row(row: &mut [u32], nbits: usize) {
    for (j, v) in row.iter_mut().enumerate() {
        let lo = j * 32;
        if nbits <= lo {
            *v = 0;
        } else if nbits - lo < 32 {
            *v &= (1u32 << (nbits - lo)) - 1;
        }
    }
}

fn check_ints(
    path: &'static str,
    kernel: &'static str,
    shape: [usize; 4],
    got: &[i32],
    mut expected: impl FnMut(usize) -> i32,
) -> Result<(), SelftestFailure> {
    for (o, &g) in got.iter().enumerate() {
        let e = expected(o);
        if g != e {
            return Err(fail(path, kernel, shape, o, e as u32, g as u32));
        }
    }
    Ok(())
}

fn binary(
    k: &Kernels,
    name: &'static str,
    rng: &mut Rng,
    short: bool,
) -> Result<usize, SelftestFailure> {
    let mut xb = [0u32; MAX_STRIDE + 1];
    let mut wb = [0u32; W_CAP];
    let mut out = [0i32; MAX_OUT];
    let mut cases = 0;
    let mut case = 0u32;
    for &stride in &STRIDES {
        for &n in &OUTPUTS {
            case += 1;
            let off = (case % 2) as usize;
            let nbits = if stride == 0 || !case.is_multiple_of(3) {
                stride * 32
            } else {
                stride * 32 - 1 - rng.below(31)
            };
            let pat = case / 2;
            for v in xb.iter_mut() {
                *v = rng.word(pat);
            }
            for v in wb.iter_mut() {
                *v = rng.word(pat / 3 + case);
            }
            let x = &mut xb[off..off + stride];
            mask_row(x, nbits);
            let ww = &mut wb[off..off + n * stride];
            if stride > 0 {
                for row in ww.chunks_exact_mut(stride) {
                    mask_row(row, nbits);
                }
            }
            let x = &xb[off..off + stride];
            let w = &wb[off..off + n * stride];
            let row = |o: usize| &w[o * stride..o * stride + stride];
            let shape = [stride, n, nbits, off];

            let o = &mut out[..n];
            (k.xor_dots)(x, w, stride, nbits, o);
            check_ints(name, "xor_dots", shape, o, |i| {
                naive::xor_dot(x, row(i), nbits)
            })?;
            (k.and_dots)(x, w, stride, o);
            check_ints(name, "and_dots", shape, o, |i| {
                naive::and_dot(x, row(i), nbits)
            })?;
            cases += 2;

            if short && stride > 0 && n > 0 {
                // Short w: only the complete rows are written.
                let short = &w[..(n - 1) * stride + stride / 2];
                o.fill(UNTOUCHED);
                (k.xor_dots)(x, short, stride, nbits, o);
                check_ints(name, "xor_dots/short-w", shape, o, |i| {
                    if i + 1 < n {
                        naive::xor_dot(x, row(i), nbits)
                    } else {
                        UNTOUCHED
                    }
                })?;
                // Short x: the words present only.
                let kx = stride - 1;
                let xs = &x[..kx];
                (k.xor_dots)(xs, w, stride, nbits, o);
                check_ints(name, "xor_dots/short-x", shape, o, |i| {
                    naive::xor_dot(xs, row(i), kx * 32) + nbits as i32 - (kx * 32) as i32
                })?;
                (k.and_dots)(xs, w, stride, o);
                check_ints(name, "and_dots/short-x", shape, o, |i| {
                    naive::and_dot(xs, row(i), kx * 32)
                })?;
                cases += 3;
            }
        }
    }
    Ok(cases)
}

fn popcounts(k: &Kernels, name: &'static str, rng: &mut Rng) -> Result<usize, SelftestFailure> {
    let mut xb = [0u32; MAX_STRIDE + 1];
    let mut cases = 0;
    for len in 0..=MAX_STRIDE {
        let off = len % 2;
        for v in xb.iter_mut() {
            *v = rng.word(len as u32);
        }
        let x = &xb[off..off + len];
        let got = (k.popcount)(x);
        let exp = naive::popcount(x, len * 32);
        if got != exp {
            return Err(fail(name, "popcount", [len, 0, len * 32, off], 0, exp, got));
        }
        cases += 1;
    }
    Ok(cases)
}

const G_ROWS: [usize; 9] = [0, 1, 2, 3, 4, 5, 6, 7, 9];
const G_CIN: [usize; 6] = [0, 1, 2, 3, 7, 12];
const G_COUT: [usize; 17] = [0, 1, 3, 7, 8, 9, 15, 16, 17, 24, 31, 32, 33, 63, 64, 65, 72];
const GX_CAP: usize = 9 * 12 + 1;
const GW_CAP: usize = 300 + 1;
const GO_CAP: usize = 200;
const GB_CAP: usize = 72;

/// The shapes of the GEMM cases that fit the buffers.
fn gemm_shapes() -> impl Iterator<Item = (usize, usize, usize)> {
    G_ROWS.iter().flat_map(|&r| {
        G_CIN.iter().flat_map(move |&ci| {
            G_COUT
                .iter()
                .map(move |&co| (r, ci, co))
                .filter(|&(r, ci, co)| r * co <= GO_CAP && ci * co < GW_CAP)
        })
    })
}

fn check_floats(
    path: &'static str,
    kernel: &'static str,
    shape: [usize; 4],
    got: &[f32],
    expected: &[f32],
) -> Result<(), SelftestFailure> {
    for (i, (g, e)) in got.iter().zip(expected).enumerate() {
        if g.to_bits() != e.to_bits() {
            return Err(fail(path, kernel, shape, i, e.to_bits(), g.to_bits()));
        }
    }
    Ok(())
}

fn gemms(k: &Kernels, name: &'static str, rng: &mut Rng) -> Result<usize, SelftestFailure> {
    let mut xb = [0f32; GX_CAP];
    let mut wb = [0f32; GW_CAP];
    let mut bb = [0f32; GB_CAP];
    let mut got = [0f32; GO_CAP];
    let mut exp = [0f32; GO_CAP];
    let mut cases = 0;
    for (case, (rows, c_in, c_out)) in gemm_shapes().enumerate() {
        let off = case % 2;
        let pat = (case / 2) as u32;
        for v in xb.iter_mut() {
            *v = rng.float(pat);
        }
        for v in wb.iter_mut() {
            *v = rng.float(pat + 1);
        }
        for v in bb.iter_mut() {
            *v = rng.float(pat + 2);
        }
        let x = &xb[off..off + rows * c_in];
        let w = &wb[off..off + c_in * c_out];
        let bias = if case % 3 == 1 {
            None
        } else {
            Some(&bb[..c_out])
        };
        let m = rows * c_out;
        got[..m].fill(f32::NAN);
        (k.gemm_f32)(x, rows, c_in, w, c_out, bias, &mut got[..m]);
        naive::gemm(x, rows, c_in, w, c_out, bias, &mut exp[..m]);
        check_floats(
            name,
            "gemm_f32",
            [rows, c_in, c_out, off],
            &got[..m],
            &exp[..m],
        )?;
        cases += 1;
    }
    Ok(cases)
}

/// The f16 and i8 weight forms of a path's `gemm_real` (or of the
/// dispatching [`super::gemm`]).
fn real_weights(gemm: GemmRealFn, name: &'static str) -> Result<usize, SelftestFailure> {
    let mut rng = Rng::new(0xD1B5_4A32_D192_ED03);
    let mut xb = [0f32; GX_CAP];
    let mut wf = [0f32; GW_CAP];
    let mut wh = [0u16; GW_CAP];
    let mut wq = [0i8; GW_CAP];
    let mut sc = [0f32; GB_CAP];
    let mut bb = [0f32; GB_CAP];
    let mut wrow = [0f32; GB_CAP];
    let mut got = [0f32; GO_CAP];
    let mut exp = [0f32; GO_CAP];
    let mut cases = 0;
    for (case, (rows, c_in, c_out)) in gemm_shapes().enumerate().filter(|(c, _)| c % 4 == 0) {
        let pat = (case / 4) as u32;
        for v in xb.iter_mut() {
            *v = rng.float(pat);
        }
        for v in bb.iter_mut() {
            *v = rng.float(pat + 1);
        }
        let x = &xb[..rows * c_in];
        let bias = Some(&bb[..c_out]);
        let m = rows * c_out;
        let nw = c_in * c_out;
        let shape = [rows, c_in, c_out, 0];

        // f16: sign, exponent 2^-7 .. 2^7, random mantissa.
        for (h, f) in wh[..nw].iter_mut().zip(wf.iter_mut()) {
            let r = rng.next_u32();
            *h = (((r >> 31) << 15) | ((8 + (r >> 10) % 15) << 10) | (r & 0x3FF)) as u16;
            *f = f16_to_f32(*h);
        }
        // `gemm` on `wts` against the naive GEMM on their widened values `wf`.
        let mut check = |wts: &RealWeights<'_>, wf: &[f32], kernel| {
            gemm(
                x,
                rows,
                c_in,
                wts,
                c_out,
                bias,
                &mut got[..m],
                &mut wrow[..c_out],
            );
            naive::gemm(x, rows, c_in, wf, c_out, bias, &mut exp[..m]);
            check_floats(name, kernel, shape, &got[..m], &exp[..m])
        };
        check(&RealWeights::F16(&wh[..nw]), &wf[..nw], "gemm_f16")?;

        // i8 with a per-output scale.
        for v in sc.iter_mut() {
            *v = rng.float(1).abs() * 0.01;
        }
        for (i, (q, f)) in wq[..nw].iter_mut().zip(wf.iter_mut()).enumerate() {
            *q = rng.next_u32() as i8;
            *f = *q as f32 * sc[i % c_out.max(1)];
        }
        let wts = RealWeights::I8 {
            q: &wq[..nw],
            scale: &sc[..c_out],
        };
        check(&wts, &wf[..nw], "gemm_i8")?;
        cases += 2;
    }
    Ok(cases)
}

/// [`f16_to_f32`] against [`naive::f16_to_f32`] on every bit pattern (shape
/// `[pattern, 0, 0, 0]`, values as bits).
fn f16_widening(name: &'static str) -> Result<usize, SelftestFailure> {
    for h in 0..=u16::MAX {
        let (got, exp) = (f16_to_f32(h).to_bits(), naive::f16_to_f32(h).to_bits());
        if got != exp {
            return Err(fail(name, "f16_to_f32", [h as usize, 0, 0, 0], 0, exp, got));
        }
    }
    Ok(1 << 16)
}

/// [`attention::column_threshold`] against its f64 twin [`attention::bit`]:
/// for random thresholds and column sums, the entries at the f32 quotient
/// the contract computes, at the threshold, and one ulp either side of each
/// decide alike. Shape `[case, 0, 0, 0]`, output the entry's bits; expected
/// is the f64 rule's bit, got the threshold comparison's.
fn attention_thresholds(name: &'static str) -> Result<usize, SelftestFailure> {
    const CASES: usize = 4096;
    let mut rng = Rng::new(0x6A09_E667_F3BC_C909);
    for case in 0..CASES {
        let r = rng.next_u64();
        let t = ((r >> 40) | 1) as f32 / (1u64 << 24) as f32; // (0, 1)
        let c = f32::from_bits(((r as u32) & 0x3fff_ffff) | 0x3000_0000); // (~5e-10, 4)
        let th = attention::column_threshold(t, c);
        let q = (1e-9f32 + c) * t; // > 0, as th
        for v in [q, th] {
            for s in [
                v,
                f32::from_bits(v.to_bits() + 1),
                f32::from_bits(v.to_bits() - 1),
            ] {
                let (want, got) = (attention::bit(s, t, c), s >= th);
                if want != got {
                    let shape = [case, 0, 0, 0];
                    let (want, got) = (u32::from(want), u32::from(got));
                    return Err(fail(
                        name,
                        "attention_threshold",
                        shape,
                        s.to_bits() as usize,
                        want,
                        got,
                    ));
                }
            }
        }
    }
    Ok(CASES)
}
