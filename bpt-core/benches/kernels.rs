//! Criterion benchmarks of the kernels at BPT's shapes, each next to its
//! peak, then a table of fractions of peak computed from criterion's own
//! estimates:
//!
//! ```text
//! cargo bench -p bpt-core --bench kernels                  # short default
//! cargo bench -p bpt-core --bench kernels -- --warm-up-time 1 --measurement-time 2
//! ```
//!
//! - `popcount_peak/<path>`: the path's popcount over 16 KiB of L1-resident
//!   words; throughput in binary ops (2 per bit). The practical binary peak.
//! - `binary/<shape>/<path>`: `xor_dots` / `and_dots` over every row of the
//!   layer; throughput in binary ops (2 per bit of `x op w`).
//! - `fma_peak`, `mul_add_peak`: vector FMA / mul+add throughput loops;
//!   throughput in flops. The kernels never use FMA (determinism), so
//!   mul+add is their own ceiling; both are reported.
//! - `gemm/<shape>/<path>`: the f32 GEMM; throughput in flops (2 per MAC).
//!
//! Time is per-thread CPU time (`CLOCK_THREAD_CPUTIME_ID`), so a shared
//! machine's descheduling is not counted.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Duration;

use bpt_core::kernels::{self, selftest::Rng, Kernels, Path};
use criterion::measurement::{Measurement, ValueFormatter, WallTime};
use criterion::{BenchmarkId, Criterion, Throughput};

mod common;
use common::shapes::{BINARY_SHAPES, GEMM_SHAPES};

/// Per-thread CPU time as a criterion measurement (values in ns).
struct CpuTime;

static WALL: WallTime = WallTime;

impl Measurement for CpuTime {
    type Intermediate = cpu_time::ThreadTime;
    type Value = Duration;
    fn start(&self) -> Self::Intermediate {
        cpu_time::ThreadTime::now()
    }
    fn end(&self, i: Self::Intermediate) -> Self::Value {
        i.elapsed()
    }
    fn add(&self, a: &Self::Value, b: &Self::Value) -> Self::Value {
        *a + *b
    }
    fn zero(&self) -> Self::Value {
        Duration::ZERO
    }
    fn to_f64(&self, v: &Self::Value) -> f64 {
        v.as_nanos() as f64
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        WALL.formatter()
    }
}

fn words(n: usize, seed: u64) -> Vec<u32> {
    let mut r = Rng::new(seed);
    (0..n).map(|_| r.next_u32()).collect()
}

fn floats(n: usize, seed: u64) -> Vec<f32> {
    let mut r = Rng::new(seed);
    (0..n).map(|_| r.float(0)).collect()
}

fn paths() -> Vec<Kernels> {
    Path::ALL.iter().filter_map(|p| p.kernels()).collect()
}

const PEAK_WORDS: usize = 4096;

fn bench_binary(c: &mut Criterion<CpuTime>) {
    let mut g = c.benchmark_group("popcount_peak");
    let buf = words(PEAK_WORDS, 1);
    g.throughput(Throughput::Elements(2 * 32 * PEAK_WORDS as u64));
    for k in paths() {
        g.bench_function(k.path.name(), |b| b.iter(|| (k.popcount)(black_box(&buf))));
    }
    g.finish();

    let mut g = c.benchmark_group("binary");
    for (name, xor, bits, c_out, rows) in BINARY_SHAPES {
        let stride = bits.div_ceil(32);
        let x = words(rows * stride, 2);
        let w = words(c_out * stride, 3);
        let mut out = vec![0i32; c_out];
        g.throughput(Throughput::Elements(2 * (rows * c_out * bits) as u64));
        for k in paths() {
            g.bench_function(BenchmarkId::new(name, k.path.name()), |b| {
                b.iter(|| {
                    for xr in x.chunks_exact(stride) {
                        if xor {
                            (k.xor_dots)(xr, &w, stride, bits, &mut out);
                        } else {
                            (k.and_dots)(xr, &w, stride, &mut out);
                        }
                        black_box(&mut out);
                    }
                })
            });
        }
    }
    g.finish();
}

const PROBE_ITERS: usize = 10_000;

fn bench_f32(c: &mut Criterion<CpuTime>) {
    let mut g = c.benchmark_group("f32_peak");
    for (name, f) in [
        ("fma", kernels::peak_fma as fn(usize) -> Option<(u64, f32)>),
        ("mul_add", kernels::peak_mul_add),
    ] {
        if let Some((flops, _)) = f(PROBE_ITERS) {
            g.throughput(Throughput::Elements(flops));
            g.bench_function(name, |b| b.iter(|| f(black_box(PROBE_ITERS))));
        }
    }
    g.finish();

    let mut g = c.benchmark_group("gemm");
    for (rows, c_in, c_out) in GEMM_SHAPES {
        let x = floats(rows * c_in, 4);
        let w = floats(c_in * c_out, 5);
        let bias = floats(c_out, 6);
        let mut out = vec![0f32; rows * c_out];
        g.throughput(Throughput::Elements(2 * (rows * c_in * c_out) as u64));
        let id = format!("r{rows}_{c_in}-{c_out}");
        for k in paths() {
            if matches!(k.path, Path::Swar | Path::Popcnt) {
                continue; // the scalar GEMM
            }
            g.bench_function(BenchmarkId::new(&id, k.path.name()), |b| {
                b.iter(|| {
                    (k.gemm_f32)(black_box(&x), rows, c_in, &w, c_out, Some(&bias), &mut out);
                    black_box(&mut out);
                })
            });
        }
    }
    g.finish();
}

fn out_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target"))
        .join("criterion")
}

/// The fastest sample criterion recorded for a benchmark (ns per
/// iteration): on a shared machine the least-disturbed sample is the best
/// estimate of what the code can do, for the kernels and the peaks alike.
fn best_ns(id: &str) -> Option<f64> {
    let p = out_dir().join(id).join("new/sample.json");
    let s = std::fs::read_to_string(p).ok()?;
    let list = |key: &str| -> Option<Vec<f64>> {
        let m = &s[s.find(key)? + key.len()..];
        let m = &m[m.find('[')? + 1..];
        let m = &m[..m.find(']')?];
        m.split(',').map(|v| v.trim().parse().ok()).collect()
    };
    let (iters, times) = (list("\"iters\"")?, list("\"times\"")?);
    iters
        .iter()
        .zip(&times)
        .map(|(i, t)| t / i)
        .min_by(|a, b| a.total_cmp(b))
}

/// The fractions of peak, from the estimates criterion just wrote.
fn summary() {
    println!("\n== fraction of peak (fastest criterion sample, per-thread CPU time)");
    for k in paths() {
        let p = k.path.name();
        let Some(peak_ns) = best_ns(&format!("popcount_peak/{p}")) else {
            continue;
        };
        let peak = 2.0 * 32.0 * PEAK_WORDS as f64 / peak_ns; // Gbinop/s
        println!("[{p}] popcount peak {peak:.1} Gbinop/s");
        for (name, _, bits, c_out, rows) in BINARY_SHAPES {
            if let Some(ns) = best_ns(&format!("binary/{name}/{p}")) {
                let r = 2.0 * (rows * c_out * bits) as f64 / ns;
                println!(
                    "[{p}]   {name:<26} {r:7.1} Gbinop/s {:5.1}% of peak",
                    100.0 * r / peak
                );
            }
        }
    }
    let probe = |n: &str| {
        let ns = best_ns(&format!("f32_peak/{n}"))?;
        let flops = kernels::peak_fma(PROBE_ITERS)?.0 as f64;
        Some(flops / ns)
    };
    let (Some(fma), mul_add) = (probe("fma"), probe("mul_add")) else {
        return;
    };
    println!(
        "f32: FMA peak {fma:.1} GFLOP/s, mul+add loop {:.1} GFLOP/s",
        mul_add.unwrap_or(0.0)
    );
    for k in paths() {
        let p = k.path.name();
        for (rows, c_in, c_out) in GEMM_SHAPES {
            if let Some(ns) = best_ns(&format!("gemm/r{rows}_{c_in}-{c_out}/{p}")) {
                let r = 2.0 * (rows * c_in * c_out) as f64 / ns;
                println!(
                    "[{p}]   rows {rows:>3} {c_in:>4}->{c_out:<4} {r:7.2} GFLOP/s {:5.1}% of FMA peak",
                    100.0 * r / fma
                );
            }
        }
    }
}

fn main() {
    let mut c = Criterion::default()
        .with_measurement(CpuTime)
        .output_directory(&out_dir())
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(1))
        .sample_size(10)
        .configure_from_args();
    bench_binary(&mut c);
    bench_f32(&mut c);
    c.final_summary();
    summary();
}
