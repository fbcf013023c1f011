//! Portable kernels: `count_ones` on `u32` words, f32 loops the compiler can
//! vectorise across outputs. Every target can run these.

/// See [`super::xor_dots`].
pub fn xor_dots(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    let x = &x[..stride.min(x.len())];
    for (o, row) in out.iter_mut().zip(w.chunks_exact(stride.max(1))) {
        let mut pc = 0u32;
        for (a, b) in x.iter().zip(row) {
            pc += (a ^ b).count_ones();
        }
        *o = nbits as i32 - 2 * pc as i32;
    }
}

/// See [`super::and_dots`].
pub fn and_dots(x: &[u32], w: &[u32], stride: usize, out: &mut [i32]) {
    let x = &x[..stride.min(x.len())];
    let px: u32 = x.iter().map(|a| a.count_ones()).sum();
    for (o, row) in out.iter_mut().zip(w.chunks_exact(stride.max(1))) {
        let mut pc = 0u32;
        for (a, b) in x.iter().zip(row) {
            pc += (a & b).count_ones();
        }
        *o = 2 * pc as i32 - px as i32;
    }
}

fn init_rows(out: &mut [f32], rows: usize, c_out: usize, bias: Option<&[f32]>) {
    for r in out.chunks_exact_mut(c_out.max(1)).take(rows) {
        match bias {
            Some(b) => {
                for (d, &s) in r.iter_mut().zip(b) {
                    *d = s;
                }
            }
            None => r.fill(0.0),
        }
    }
}

/// f32 GEMM, see [`super::gemm`].
pub fn gemm_f32(
    x: &[f32],
    rows: usize,
    c_in: usize,
    w: &[f32],
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    init_rows(out, rows, c_out, bias);
    if c_out == 0 || c_in == 0 {
        return;
    }
    for (xr, orow) in x
        .chunks_exact(c_in)
        .zip(out.chunks_exact_mut(c_out))
        .take(rows)
    {
        for (&xv, wr) in xr.iter().zip(w.chunks_exact(c_out)) {
            for (d, &wv) in orow.iter_mut().zip(wr) {
                *d += xv * wv;
            }
        }
    }
}

/// GEMM over weight rows produced by `row(i, dst)` (for widened f16/i8 weights).
#[allow(clippy::too_many_arguments)]
pub fn gemm_rows(
    x: &[f32],
    rows: usize,
    c_in: usize,
    c_out: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    wrow: &mut [f32],
    mut row: impl FnMut(usize, &mut [f32]),
) {
    init_rows(out, rows, c_out, bias);
    let Some(wrow) = wrow.get_mut(..c_out) else {
        return;
    };
    if c_out == 0 || c_in == 0 {
        return;
    }
    for i in 0..c_in {
        row(i, wrow);
        for (xr, orow) in x
            .chunks_exact(c_in)
            .zip(out.chunks_exact_mut(c_out))
            .take(rows)
        {
            let xv = xr[i];
            for (d, &wv) in orow.iter_mut().zip(wrow.iter()) {
                *d += xv * wv;
            }
        }
    }
}
