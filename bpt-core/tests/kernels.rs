//! Kernel tests on the host: the shared no_std self-test (every available
//! path against the naive twins) plus larger randomized cases, BPT's real
//! shapes and long rows that cross the SIMD chunk limits.

use bpt_core::format::{f16_to_f32, RealWeights};
use bpt_core::kernels::selftest::{self, Event, Rng};
use bpt_core::kernels::{self, naive, Kernels, Path};

fn available() -> Vec<Kernels> {
    Path::ALL.iter().filter_map(|p| p.kernels()).collect()
}

#[test]
fn selftest_all_paths() {
    let mut ran = Vec::new();
    let r = selftest::run_all_with(&mut |e| {
        match e {
            Event::Passed { path, cases } => {
                println!("selftest: {:>7} passed {cases} cases", path.name())
            }
            Event::Skipped { path } => {
                println!(
                    "selftest: {:>7} skipped (not on this target/CPU, or not enabled in this build)",
                    path.name()
                )
            }
            Event::Dispatch { path, cases } => {
                println!("selftest: dispatch -> {} passed {cases} cases", path.name())
            }
        }
        ran.push(e);
    });
    let total = r.unwrap_or_else(|f| panic!("selftest failed: {f}"));
    println!("selftest: {total} cases");
    assert!(total > 1000);
    // The portable paths exist everywhere.
    assert!(ran.contains(&Event::Passed {
        path: Path::Scalar,
        cases: total_of(&ran, Path::Scalar)
    }));
    assert!(ran.iter().any(|e| matches!(
        e,
        Event::Passed {
            path: Path::Swar,
            ..
        }
    )));
}

fn total_of(ev: &[Event], p: Path) -> usize {
    ev.iter()
        .find_map(|e| match *e {
            Event::Passed { path, cases } if path == p => Some(cases),
            _ => None,
        })
        .unwrap_or(0)
}

#[test]
fn dispatch_matches_build_configuration() {
    let p = kernels::active().path;
    println!("active path: {}", p.name());
    if cfg!(feature = "force-scalar") {
        assert_eq!(p, Path::Scalar);
        return;
    }
    #[cfg(target_arch = "aarch64")]
    assert_eq!(p, Path::Neon);
    #[cfg(target_arch = "x86_64")]
    {
        // The tests build bpt-core with `std`: run-time detection.
        let avx512 = cfg!(feature = "avx512")
            && std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vpopcntdq");
        if avx512 {
            assert_eq!(p, Path::Avx512);
        } else if std::arch::is_x86_feature_detected!("avx2") {
            assert_eq!(p, Path::Avx2);
        }
    }
}

fn rand_bits(rng: &mut Rng, words: usize, nbits: usize) -> Vec<u32> {
    let mut v: Vec<u32> = (0..words).map(|_| rng.next_u32()).collect();
    for (j, w) in v.iter_mut().enumerate() {
        let lo = j * 32;
        if nbits <= lo {
            *w = 0;
        } else if nbits - lo < 32 {
            *w &= (1 << (nbits - lo)) - 1;
        }
    }
    v
}

fn check_binary(k: &Kernels, stride: usize, n: usize, nbits: usize, rng: &mut Rng) {
    let x = rand_bits(rng, stride, nbits);
    let mut w = Vec::with_capacity(n * stride);
    for _ in 0..n {
        w.extend(rand_bits(rng, stride, nbits));
    }
    let mut out = vec![0i32; n];
    (k.xor_dots)(&x, &w, stride, nbits, &mut out);
    for (o, &g) in out.iter().enumerate() {
        let e = naive::xor_dot(&x, &w[o * stride..], nbits);
        assert_eq!(
            g, e,
            "{:?} xor stride {stride} n {n} nbits {nbits} o {o}",
            k.path
        );
    }
    (k.and_dots)(&x, &w, stride, &mut out);
    for (o, &g) in out.iter().enumerate() {
        let e = naive::and_dot(&x, &w[o * stride..], nbits);
        assert_eq!(
            g, e,
            "{:?} and stride {stride} n {n} nbits {nbits} o {o}",
            k.path
        );
    }
    assert_eq!((k.popcount)(&w), naive::popcount(&w, w.len() * 32));
}

#[test]
fn binary_bpt_shapes() {
    // (bits per row, outputs): pt conv / v_conv / trans_conv, q_conv, energy
    // Q Q^T, R = V^T A, conv_fuse; plus the small variant's widths.
    let shapes = [
        (256, 256),
        (256, 64),
        (64, 256),
        (256, 256),
        (1280, 1024),
        (128, 128),
        (32, 128),
    ];
    let mut rng = Rng::new(7);
    for k in available() {
        for &(bits, n) in &shapes {
            check_binary(&k, bits / 32, n, bits, &mut rng);
        }
    }
}

#[test]
fn binary_long_rows_cross_chunks() {
    // AVX2 flushes its byte counters every 31 vectors (248 words), NEON every
    // 31 vectors (124 words), SWAR every 30 words.
    let mut rng = Rng::new(11);
    for k in available() {
        for stride in [123, 124, 125, 247, 248, 249, 250, 500, 1000] {
            for n in [1, 4, 5, 9] {
                let nbits = stride * 32 - rng.below(32);
                check_binary(&k, stride, n, nbits, &mut rng);
            }
        }
    }
}

#[test]
fn binary_randomized() {
    let mut rng = Rng::new(13);
    for k in available() {
        for _ in 0..300 {
            let stride = rng.below(70);
            let n = rng.below(40);
            let nbits = if stride == 0 {
                0
            } else {
                stride * 32 - rng.below(32)
            };
            check_binary(&k, stride, n, nbits, &mut rng);
        }
    }
}

#[test]
fn binary_all_ones_max_counts() {
    // Every byte counter at its maximum: all bits set on both sides.
    for k in available() {
        for stride in [8, 40, 248, 249, 300] {
            let x = vec![u32::MAX; stride];
            let w = vec![u32::MAX; stride * 5];
            let mut out = vec![0; 5];
            (k.and_dots)(&x, &w, stride, &mut out);
            assert!(
                out.iter().all(|&o| o == (stride * 32) as i32),
                "{:?}",
                k.path
            );
            (k.xor_dots)(&x, &w, stride, stride * 32, &mut out);
            assert!(
                out.iter().all(|&o| o == (stride * 32) as i32),
                "{:?}",
                k.path
            );
            let z = vec![0; stride];
            (k.xor_dots)(&z, &w, stride, stride * 32, &mut out);
            assert!(
                out.iter().all(|&o| o == -((stride * 32) as i32)),
                "{:?}",
                k.path
            );
        }
    }
}

fn rand_floats(rng: &mut Rng, n: usize, pat: u32) -> Vec<f32> {
    (0..n).map(|_| rng.float(pat)).collect()
}

fn check_gemm(k: &Kernels, rows: usize, c_in: usize, c_out: usize, rng: &mut Rng, pat: u32) {
    let x = rand_floats(rng, rows * c_in, pat);
    let w = rand_floats(rng, c_in * c_out, pat + 1);
    let b = rand_floats(rng, c_out, pat + 2);
    for bias in [Some(&b[..]), None] {
        let mut got = vec![f32::NAN; rows * c_out];
        let mut exp = vec![0.0; rows * c_out];
        (k.gemm_f32)(&x, rows, c_in, &w, c_out, bias, &mut got);
        naive::gemm(&x, rows, c_in, &w, c_out, bias, &mut exp);
        for (i, (g, e)) in got.iter().zip(&exp).enumerate() {
            assert_eq!(
                g.to_bits(),
                e.to_bits(),
                "{:?} gemm {rows}x{c_in}x{c_out} at {i}: {g} vs {e}",
                k.path
            );
        }
    }
}

#[test]
fn gemm_bpt_shapes_bit_identical() {
    let shapes = [
        (3, 64),
        (64, 64),
        (64, 128),
        (128, 128),
        (128, 256),
        (256, 256),
        (256, 64),
        (1024, 256),
    ];
    let mut rng = Rng::new(17);
    for k in available() {
        for &(ci, co) in &shapes {
            for rows in [1, 32, 37] {
                check_gemm(&k, rows, ci, co, &mut rng, rows as u32);
            }
        }
        check_gemm(&k, 1, 1280, 1024, &mut rng, 1);
        check_gemm(&k, 256, 256, 256, &mut rng, 0);
    }
}

/// f16 and i8 weights through a path's `gemm_real` against the naive GEMM
/// on the same weights widened.
fn check_gemm_real(k: &Kernels, rows: usize, c_in: usize, c_out: usize, rng: &mut Rng) {
    let x = rand_floats(rng, rows * c_in, 0);
    let b = rand_floats(rng, c_out, 2);
    let nw = c_in * c_out;
    // f16: sign, exponents 2^-7 .. 2^7, any mantissa; and subnormals / zeros.
    let h: Vec<u16> = (0..nw)
        .map(|i| {
            let r = rng.next_u32();
            if i % 97 == 3 {
                (r & 0x83FF) as u16
            } else {
                (((r >> 31) << 15) | ((8 + (r >> 10) % 15) << 10) | (r & 0x3FF)) as u16
            }
        })
        .collect();
    let scale: Vec<f32> = (0..c_out).map(|_| rng.float(1).abs() * 0.01).collect();
    let q: Vec<i8> = (0..nw).map(|_| rng.next_u32() as i8).collect();
    let forms = [
        (
            RealWeights::F16(&h),
            h.iter().map(|&v| f16_to_f32(v)).collect::<Vec<f32>>(),
        ),
        (
            RealWeights::I8 {
                q: &q,
                scale: &scale,
            },
            q.iter()
                .enumerate()
                .map(|(i, &v)| v as f32 * scale[i % c_out])
                .collect(),
        ),
    ];
    let mut wrow = vec![0.0; c_out];
    for (w, wf) in &forms {
        for bias in [Some(&b[..]), None] {
            let mut got = vec![f32::NAN; rows * c_out];
            let mut exp = vec![0.0; rows * c_out];
            (k.gemm_real)(&x, rows, c_in, w, c_out, bias, &mut got, &mut wrow);
            naive::gemm(&x, rows, c_in, wf, c_out, bias, &mut exp);
            for (i, (g, e)) in got.iter().zip(&exp).enumerate() {
                assert_eq!(
                    g.to_bits(),
                    e.to_bits(),
                    "{:?} gemm_real {rows}x{c_in}x{c_out} at {i}: {g} vs {e}",
                    k.path
                );
            }
        }
    }
}

#[test]
fn gemm_real_bpt_shapes_bit_identical() {
    let mut rng = Rng::new(31);
    for k in available() {
        // Stage 2's grouping convs (16 neighbours), a centroid's projection,
        // the head; then odd sizes for the tails of every tiling.
        for (rows, ci, co) in [
            (16, 256, 512),
            (16, 512, 512),
            (1, 256, 512),
            (1, 1024, 256),
        ] {
            check_gemm_real(&k, rows, ci, co, &mut rng);
        }
        for _ in 0..60 {
            let (rows, c_in, c_out) = (rng.below(11), 1 + rng.below(40), 1 + rng.below(40));
            check_gemm_real(&k, rows, c_in, c_out, &mut rng);
        }
    }
}

#[test]
fn gemm_randomized_bit_identical() {
    let mut rng = Rng::new(19);
    for k in available() {
        for t in 0..200 {
            let rows = rng.below(20);
            let c_in = rng.below(40);
            let c_out = rng.below(150);
            check_gemm(&k, rows, c_in, c_out, &mut rng, t);
        }
    }
}

#[test]
fn short_inputs_never_panic_and_agree() {
    // Inconsistent lengths: every path computes over what is present, and
    // every path computes the same thing.
    let mut rng = Rng::new(23);
    let paths = available();
    for _ in 0..200 {
        let stride = rng.below(20);
        let n = rng.below(20);
        let x: Vec<u32> = (0..rng.below(25)).map(|_| rng.next_u32()).collect();
        let w: Vec<u32> = (0..rng.below(300)).map(|_| rng.next_u32()).collect();
        let mut first: Option<Vec<i32>> = None;
        for k in &paths {
            let mut out = vec![i32::MIN; n];
            (k.xor_dots)(&x, &w, stride, stride * 32, &mut out);
            let mut o2 = vec![i32::MIN; n];
            (k.and_dots)(&x, &w, stride, &mut o2);
            out.extend(o2);
            match &first {
                None => first = Some(out),
                Some(f) => assert_eq!(f, &out, "{:?} stride {stride} n {n}", k.path),
            }
        }
        let (rows, c_in, c_out) = (rng.below(6), rng.below(6), rng.below(20));
        let xf: Vec<f32> = (0..rng.below(40)).map(|_| rng.float(0)).collect();
        let wf: Vec<f32> = (0..rng.below(120)).map(|_| rng.float(0)).collect();
        let bf: Vec<f32> = (0..rng.below(20)).map(|_| rng.float(0)).collect();
        let mut firstf: Option<Vec<u32>> = None;
        let olen = rng.below(100);
        for k in &paths {
            let mut out = vec![f32::NAN; olen];
            (k.gemm_f32)(&xf, rows, c_in, &wf, c_out, Some(&bf), &mut out);
            let mut bits: Vec<u32> = out.iter().map(|v| v.to_bits()).collect();
            // f16 and i8 weights of the same short lengths; a short scale
            // means no weights at all.
            let h: Vec<u16> = wf
                .iter()
                .map(|v| (v.to_bits() >> 16) as u16 & 0xBBFF)
                .collect();
            let q: Vec<i8> = wf.iter().map(|v| (v.to_bits() >> 7) as i8).collect();
            let sc = &bf[..bf.len().min(c_out + 1).saturating_sub(olen % 2)];
            let mut wrow = vec![0.0; c_out];
            for w in [RealWeights::F16(&h), RealWeights::I8 { q: &q, scale: sc }] {
                let mut out = vec![f32::NAN; olen];
                (k.gemm_real)(&xf, rows, c_in, &w, c_out, Some(&bf), &mut out, &mut wrow);
                bits.extend(out.iter().map(|v| v.to_bits()));
            }
            match &firstf {
                None => firstf = Some(bits),
                Some(f) => assert_eq!(f, &bits, "{:?} gemm {rows}x{c_in}x{c_out}", k.path),
            }
        }
    }
}

#[test]
fn multi_row_entry_points() {
    let mut rng = Rng::new(29);
    let (rows, stride, c_out) = (5, 8, 13);
    let x: Vec<u32> = (0..rows * stride).map(|_| rng.next_u32()).collect();
    let w: Vec<u32> = (0..c_out * stride).map(|_| rng.next_u32()).collect();
    let mut out = vec![0; rows * c_out];
    kernels::xor_gemm(&x, rows, &w, stride, 256, c_out, &mut out);
    for r in 0..rows {
        for o in 0..c_out {
            let e = naive::xor_dot(&x[r * stride..], &w[o * stride..], 256);
            assert_eq!(out[r * c_out + o], e);
        }
    }
    kernels::and_gemm(&x, rows, &w, stride, c_out, &mut out);
    for r in 0..rows {
        for o in 0..c_out {
            let e = naive::and_dot(&x[r * stride..], &w[o * stride..], 256);
            assert_eq!(out[r * c_out + o], e);
        }
    }
}
