//! Kernel throughput as a fraction of the measured peak, in one go (a quick
//! stand-in for `cargo bench -p bpt-core --bench kernels`):
//!
//! ```text
//! cargo run --release -p bpt-core --example peak
//! ```
//!
//! - Binary: every available path's kernels at BPT's shapes, in binary ops/s
//!   (a binary op is one bit of `x op w` counted: 2 ops per bit, like a MAC),
//!   next to the same path's pure popcount loop over 16 KiB of L1-resident
//!   words (2 ops per bit popcounted): the practical peak of that path.
//! - f32: every available path's GEMM at the grouping / transformer shapes
//!   in GFLOP/s, next to an FMA-throughput loop (the hardware peak; the
//!   kernels themselves use mul + add, never FMA, whose own peak is shown too).

use std::hint::black_box;
use std::time::Duration;

use bpt_core::kernels::{self, Kernels, Path};

#[path = "../benches/common/shapes.rs"]
mod shapes;
use shapes::{BINARY_SHAPES, GEMM_SHAPES};

/// On-CPU nanoseconds of this thread (`CLOCK_THREAD_CPUTIME_ID`), so time
/// the thread spends descheduled on a shared machine is not counted.
fn cpu_ns(t0: cpu_time::ThreadTime) -> u64 {
    t0.elapsed().as_nanos() as u64
}

/// Seconds per call of `f`: the best of many short samples (about `min` of
/// calls in all), each timed in on-CPU time.
fn time_per_call(min: Duration, mut f: impl FnMut()) -> f64 {
    let t0 = cpu_time::ThreadTime::now();
    // Calibrate: calls per ~2 ms sample.
    let mut n = 1u64;
    loop {
        let a = cpu_ns(t0);
        for _ in 0..n {
            f();
        }
        if cpu_ns(t0) - a > 2_000_000 || n > 1 << 30 {
            break;
        }
        n *= 2;
    }
    let samples = (min.as_millis() as u64 / 2).max(3);
    let mut best = f64::INFINITY;
    for _ in 0..samples {
        let a = cpu_ns(t0);
        for _ in 0..n {
            f();
        }
        let dt = (cpu_ns(t0) - a) as f64 * 1e-9;
        best = best.min(dt / n as f64);
    }
    best
}

fn rng_words(n: usize, seed: u64) -> Vec<u32> {
    let mut r = kernels::selftest::Rng::new(seed);
    (0..n).map(|_| r.next_u32()).collect()
}

fn rng_floats(n: usize, seed: u64) -> Vec<f32> {
    let mut r = kernels::selftest::Rng::new(seed);
    (0..n).map(|_| r.float(0)).collect()
}

fn popcount_peak(k: &Kernels, min: Duration) -> f64 {
    let buf = rng_words(4096, 1);
    let t = time_per_call(min, || {
        black_box((k.popcount)(black_box(&buf)));
    });
    2.0 * (buf.len() * 32) as f64 / t
}

fn binary_rate(k: &Kernels, shape: (&str, bool, usize, usize, usize), min: Duration) -> f64 {
    let (_, xor, bits, c_out, rows) = shape;
    let stride = bits.div_ceil(32);
    let x = rng_words(rows * stride, 2);
    let w = rng_words(c_out * stride, 3);
    let mut out = vec![0i32; c_out];
    let t = time_per_call(min, || {
        for r in 0..rows {
            let xr = &x[r * stride..(r + 1) * stride];
            if xor {
                (k.xor_dots)(xr, &w, stride, bits, &mut out);
            } else {
                (k.and_dots)(xr, &w, stride, &mut out);
            }
            black_box(&mut out);
        }
    });
    2.0 * (rows * c_out * bits) as f64 / t
}

fn gemm_rate(k: &Kernels, (rows, c_in, c_out): (usize, usize, usize), min: Duration) -> f64 {
    let x = rng_floats(rows * c_in, 4);
    let w = rng_floats(c_in * c_out, 5);
    let b = rng_floats(c_out, 6);
    let mut out = vec![0f32; rows * c_out];
    let t = time_per_call(min, || {
        (k.gemm_f32)(black_box(&x), rows, c_in, &w, c_out, Some(&b), &mut out);
        black_box(&mut out);
    });
    2.0 * (rows * c_in * c_out) as f64 / t
}

fn probe(f: fn(usize) -> Option<(u64, f32)>, min: Duration) -> Option<f64> {
    let iters = 10_000;
    f(1)?;
    let mut flops = 0;
    let t = time_per_call(min, || {
        let (n, s) = f(black_box(iters)).unwrap_or((0, 0.0));
        flops = n;
        black_box(s);
    });
    Some(flops as f64 / t)
}

fn main() {
    let min = Duration::from_millis(
        std::env::var("PEAK_MS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(40),
    );
    let paths: Vec<Kernels> = Path::ALL.iter().filter_map(|p| p.kernels()).collect();
    println!(
        "active path: {}; paths here: {}",
        kernels::active().path.name(),
        paths
            .iter()
            .map(|k| k.path.name())
            .collect::<Vec<_>>()
            .join(", ")
    );

    println!("\n== binary kernels (Gbinop/s = 1e9 x 2 x bits x outputs x rows / s)");
    for k in &paths {
        let peak = popcount_peak(k, min);
        println!(
            "[{}] popcount peak (16 KiB L1 loop): {:.1} Gbinop/s",
            k.path.name(),
            peak / 1e9
        );
        for s in BINARY_SHAPES {
            let r = binary_rate(k, s, min);
            println!(
                "[{}]   {:<28} {:7.1} Gbinop/s  {:5.1}% of peak",
                k.path.name(),
                s.0,
                r / 1e9,
                100.0 * r / peak
            );
        }
    }

    println!("\n== f32 GEMM (GFLOP/s = 1e9 x 2 x rows x c_in x c_out / s)");
    let fma = probe(kernels::peak_fma, min);
    let mul_add = probe(kernels::peak_mul_add, min);
    match (fma, mul_add) {
        (Some(f), Some(m)) => println!(
            "FMA peak (vector FMA loop): {:.1} GFLOP/s; mul+add loop: {:.1} GFLOP/s ({:.0}% of FMA)",
            f / 1e9,
            m / 1e9,
            100.0 * m / f
        ),
        _ => println!("no vector FMA probe on this target"),
    }
    for k in &paths {
        if matches!(k.path, Path::Swar | Path::Popcnt) {
            continue; // same GEMM as scalar
        }
        for s in GEMM_SHAPES {
            let r = gemm_rate(k, s, min);
            let frac = fma.map_or(String::new(), |f| {
                format!("{:5.1}% of FMA peak", 100.0 * r / f)
            });
            println!(
                "[{}]   rows {:>3} {:>4}->{:<4} {:7.2} GFLOP/s  {}",
                k.path.name(),
                s.0,
                s.1,
                s.2,
                r / 1e9,
                frac
            );
        }
    }
}
