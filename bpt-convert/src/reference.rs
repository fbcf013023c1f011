//! Float references of a blob's network, for tests and `describe --reference`.
//!
//! Written from the model contract, not from the runtime: whole tensors in
//! `Vec`s, no streaming, no split of the grouping conv, naive FPS and sorted
//! kNN. With a binary blob it computes the *binary semantics in float*
//! (every binarized value an f32 `+-1.0` or `0.0/1.0`, every product a float
//! multiply-add); with an fp blob, full precision.

use bpt_core::format::{f16_to_f32, Binarizer, BinaryLayer, RealLayer, RealWeights, Transformer};
use bpt_core::{attention, Blob};

/// Weight `(i, o)` of a real layer, widened to f32.
fn weight(l: &RealLayer<'_>, i: usize, o: usize) -> f32 {
    let k = i * l.c_out + o;
    match l.w {
        RealWeights::F32(w) => w[k],
        RealWeights::F16(w) => f16_to_f32(w[k]),
        RealWeights::I8 { q, scale } => q[k] as f32 * scale[o],
    }
}

/// `y = W x + b` for each row of `x` (`rows x c_in`).
fn real(l: &RealLayer<'_>, x: &[Vec<f32>]) -> Vec<Vec<f32>> {
    x.iter()
        .map(|r| {
            (0..l.c_out)
                .map(|o| {
                    let mut acc = l.bias[o];
                    for (i, &xi) in r.iter().enumerate() {
                        acc += xi * weight(l, i, o);
                    }
                    acc
                })
                .collect()
        })
        .collect()
}

fn relu(x: &mut [Vec<f32>]) {
    x.iter_mut().flatten().for_each(|v| *v = v.max(0.0));
}

fn mean_abs(x: &[Vec<f32>]) -> f32 {
    let n: usize = x.iter().map(|r| r.len()).sum();
    (x.iter().flatten().map(|&v| (v as f64).abs()).sum::<f64>() / n as f64) as f32
}

fn sign(v: f32) -> f32 {
    if v >= 0.0 {
        1.0
    } else {
        -1.0
    }
}

fn step(v: f32, t: f32) -> f32 {
    if v >= t {
        1.0
    } else {
        0.0
    }
}

/// The weight `W_b[o][i]` as `+-1.0`.
fn wbit(l: &BinaryLayer<'_>, o: usize, i: usize) -> f32 {
    if (l.bits[o * l.stride + i / 32] >> (i % 32)) & 1 == 1 {
        1.0
    } else {
        -1.0
    }
}

/// The integer dot products of a binary layer, each a float sum of `+-1`/`0` products.
pub fn binary_dots(l: &BinaryLayer<'_>, x: &[Vec<f32>]) -> Vec<Vec<f32>> {
    x.iter()
        .map(|r| {
            let xb: Vec<f32> = r
                .iter()
                .map(|&v| {
                    if l.binarizer == Binarizer::Sign {
                        sign(v)
                    } else {
                        step(v, l.threshold)
                    }
                })
                .collect();
            (0..l.c_out)
                .map(|o| {
                    xb.iter()
                        .enumerate()
                        .fold(0.0f32, |acc, (i, &b)| acc + b * wbit(l, o, i))
                })
                .collect()
        })
        .collect()
}

/// `Y = alpha beta (X_b . W_b^T)`, then the folded BatchNorm/bias.
fn binary(l: &BinaryLayer<'_>, x: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let beta = mean_abs(x);
    binary_dots(l, x)
        .into_iter()
        .map(|r| {
            r.iter()
                .enumerate()
                .map(|(o, &d)| l.scale[o] * (l.alpha * beta * d) + l.shift[o])
                .collect()
        })
        .collect()
}

fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    (dx * dx + dy * dy) + dz * dz
}

/// Farthest point sampling, literally: distance to the picked set, ties to the lowest index.
pub fn fps(p: &[[f32; 3]], m: usize) -> Vec<usize> {
    let mut picked = vec![0usize];
    let mut dist = vec![f32::INFINITY; p.len()];
    while picked.len() < m {
        let last = *picked.last().unwrap();
        for (i, d) in dist.iter_mut().enumerate() {
            *d = d.min(d2(&p[i], &p[last]));
        }
        let mut best = 0;
        for i in 0..p.len() {
            if dist[i] > dist[best] {
                best = i;
            }
        }
        picked.push(best);
    }
    picked
}

/// The `k` nearest points (ties to the lowest index), by a full sort.
pub fn knn(p: &[[f32; 3]], c: &[f32; 3], k: usize) -> Vec<usize> {
    let mut v: Vec<(f32, usize)> = p.iter().enumerate().map(|(i, q)| (d2(q, c), i)).collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    v.into_iter().take(k).map(|x| x.1).collect()
}

/// One grouping stage: returns the centroid coordinates and their features.
fn group(
    layers: &[RealLayer<'_>; 2],
    xyz: &[[f32; 3]],
    feat: &[Vec<f32>],
    m: usize,
    k: usize,
) -> (Vec<[f32; 3]>, Vec<Vec<f32>>) {
    let cent = fps(xyz, m);
    let mut out_xyz = Vec::new();
    let mut out = Vec::new();
    for &c in &cent {
        let nb = knn(xyz, &xyz[c], k);
        let v: Vec<Vec<f32>> = nb
            .iter()
            .map(|&j| {
                feat[j]
                    .iter()
                    .zip(&feat[c])
                    .map(|(a, b)| a - b)
                    .chain(feat[c].iter().copied())
                    .collect()
            })
            .collect();
        let mut h = real(&layers[0], &v);
        relu(&mut h);
        let mut h = real(&layers[1], &h);
        relu(&mut h);
        let pooled = (0..layers[1].c_out)
            .map(|o| h.iter().map(|r| r[o]).fold(f32::NEG_INFINITY, f32::max))
            .collect();
        out_xyz.push(xyz[c]);
        out.push(pooled);
    }
    (out_xyz, out)
}

fn softmax_rows(e: &mut [Vec<f32>]) {
    for r in e.iter_mut() {
        let m = r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        r.iter_mut().for_each(|v| *v = libm::expf(*v - m));
        let s: f32 = r.iter().sum();
        r.iter_mut().for_each(|v| *v /= s);
    }
}

/// `A = S / (1e-9 + column sums)`, and the column sums.
fn column_normalise(s: &[Vec<f32>]) -> (Vec<Vec<f32>>, Vec<f32>) {
    let col: Vec<f32> = (0..s.len())
        .map(|j| s.iter().map(|r| r[j]).sum::<f32>())
        .collect();
    let a = s
        .iter()
        .map(|r| {
            r.iter()
                .enumerate()
                .map(|(j, &v)| v / (1e-9 + col[j]))
                .collect()
        })
        .collect();
    (a, col)
}

fn transpose(x: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let c = x.first().map_or(0, |r| r.len());
    (0..c).map(|j| x.iter().map(|r| r[j]).collect()).collect()
}

/// The descriptor of `points` (at least `s1_points` finite points).
pub fn describe(blob: &Blob<'_>, points: &[[f32; 3]]) -> Vec<f32> {
    let cfg = &blob.config;
    let rows: Vec<Vec<f32>> = points.iter().map(|p| p.to_vec()).collect();
    let mut e = real(&blob.embed[0], &rows);
    relu(&mut e);
    let mut f = real(&blob.embed[1], &e);
    relu(&mut f);
    let (xyz1, g1) = group(
        &blob.local[0],
        points,
        &f,
        cfg.s1_points as usize,
        cfg.s1_k as usize,
    );
    let (_, f1) = group(
        &blob.local[1],
        &xyz1,
        &g1,
        cfg.s2_points as usize,
        cfg.s2_k as usize,
    );
    let n = f1.len();
    let act = cfg.act_threshold;
    let (mut z_parts, fused) = match &blob.transformer {
        Transformer::Binary(t) => {
            let mut x = binary(&t.pt[0], &f1);
            relu(&mut x);
            let mut x = binary(&t.pt[1], &x);
            relu(&mut x);
            let mut parts = Vec::new();
            for sa in t.sa.iter().take(cfg.n_sa as usize) {
                let q = binary(&sa.q, &x);
                let v = binary(&sa.v, &x);
                let beta_q = mean_abs(&q);
                let qs: Vec<Vec<f32>> = q
                    .iter()
                    .map(|r| r.iter().map(|&v| sign(v)).collect())
                    .collect();
                let mut energy: Vec<Vec<f32>> = (0..n)
                    .map(|i| {
                        (0..n)
                            .map(|j| {
                                beta_q
                                    * beta_q
                                    * qs[i].iter().zip(&qs[j]).fold(0.0f32, |a, (x, y)| a + x * y)
                            })
                            .collect()
                    })
                    .collect();
                softmax_rows(&mut energy);
                let (a, col) = column_normalise(&energy);
                let beta_a = mean_abs(&a);
                let beta_v = mean_abs(&v);
                // H(A) by the tie-free rule (bpt_core::attention), on S and
                // the column sums, in f64
                let ab: Vec<Vec<f32>> = energy
                    .iter()
                    .map(|r| {
                        r.iter()
                            .zip(&col)
                            .map(|(&v, &cs)| {
                                beta_a * f32::from(u8::from(attention::bit(v, act, cs)))
                            })
                            .collect()
                    })
                    .collect();
                let vb: Vec<Vec<f32>> = v
                    .iter()
                    .map(|r| r.iter().map(|&x| beta_v * sign(x)).collect())
                    .collect();
                let vbt = transpose(&vb);
                let abt = transpose(&ab);
                // R[j][c] = sum_i V_b[i][c] A_b[i][j]
                let d: Vec<Vec<f32>> = (0..n)
                    .map(|j| {
                        (0..x[0].len())
                            .map(|c| {
                                x[j][c]
                                    - vbt[c]
                                        .iter()
                                        .zip(&abt[j])
                                        .fold(0.0f32, |acc, (p, q)| acc + p * q)
                            })
                            .collect()
                    })
                    .collect();
                let mut tt = binary(&sa.t, &d);
                relu(&mut tt);
                for (xr, tr) in x.iter_mut().zip(&tt) {
                    xr.iter_mut().zip(tr).for_each(|(a, b)| *a += b);
                }
                parts.push(x.clone());
            }
            (parts, Fuse::Binary(t.fuse))
        }
        Transformer::Fp(t) => {
            let mut x = real(&t.pt[0], &f1);
            relu(&mut x);
            let mut x = real(&t.pt[1], &x);
            relu(&mut x);
            let mut parts = Vec::new();
            for sa in t.sa.iter().take(cfg.n_sa as usize) {
                let q = real(&sa.q, &x);
                let v = real(&sa.v, &x);
                let mut energy: Vec<Vec<f32>> = (0..n)
                    .map(|i| {
                        (0..n)
                            .map(|j| q[i].iter().zip(&q[j]).fold(0.0f32, |a, (x, y)| a + x * y))
                            .collect()
                    })
                    .collect();
                softmax_rows(&mut energy);
                let (a, _) = column_normalise(&energy);
                let vt = transpose(&v);
                let at = transpose(&a);
                let d: Vec<Vec<f32>> = (0..n)
                    .map(|j| {
                        (0..x[0].len())
                            .map(|c| {
                                x[j][c]
                                    - vt[c]
                                        .iter()
                                        .zip(&at[j])
                                        .fold(0.0f32, |acc, (p, q)| acc + p * q)
                            })
                            .collect()
                    })
                    .collect();
                let mut tt = real(&sa.t, &d);
                relu(&mut tt);
                for (xr, tr) in x.iter_mut().zip(&tt) {
                    xr.iter_mut().zip(tr).for_each(|(a, b)| *a += b);
                }
                parts.push(x.clone());
            }
            (parts, Fuse::Real(t.fuse))
        }
    };
    z_parts.push(f1);
    let z: Vec<Vec<f32>> = (0..n)
        .map(|i| z_parts.iter().flat_map(|p| p[i].iter().copied()).collect())
        .collect();
    let y = match fused {
        Fuse::Binary(l) => binary(&l, &z),
        Fuse::Real(l) => real(&l, &z),
    };
    let slope = cfg.fuse_slope;
    let g: Vec<f32> = (0..cfg.c_fuse as usize)
        .map(|o| {
            y.iter()
                .map(|r| if r[o] >= 0.0 { r[o] } else { slope * r[o] })
                .fold(f32::NEG_INFINITY, f32::max)
        })
        .collect();
    match &blob.head {
        Some(h) => real(h, &[g]).remove(0),
        None => g,
    }
}

enum Fuse<'a> {
    Binary(BinaryLayer<'a>),
    Real(RealLayer<'a>),
}
