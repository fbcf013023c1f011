//! The attention binarizer `H(A)` without its tie.
//!
//! The model contract column-normalises the softmaxed energy,
//! `A[i][j] = S[i][j] / (1e-9 + sum_i' S[i'][j])`, and binarizes `H(A >= t)`.
//! Two tokens with the same binary query code have equal rows of `S`; where
//! they dominate a column, `A` is just below `1/2` in exact arithmetic (the
//! `1e-9` sees to that), but `1e-9` is below half an ulp of an f32 column sum
//! near 1, so an f32 quotient is often exactly `0.5` and the bit is decided
//! by the order the column was summed in. Implementations that sum in
//! different orders (the runtime sequentially, PyTorch pairwise) then
//! disagree.
//!
//! The rule every implementation of this project follows
//! (`docs/MODEL-READING.md`, item 7): the bit is
//! `S[i][j] >= t * (1e-9 + colsum_j)`, evaluated in f64 on the f32 values
//! `S[i][j]`, `t` and `colsum_j` (`1e-9` the f64 literal). For such a
//! column `colsum_j >= 2 S[i][j]` in any summation order, and f64 keeps the
//! `1e-9`, so the bit is 0 everywhere. The runtime evaluates the rule as one
//! f32 comparison per entry against [`column_threshold`]; [`bit`] is its
//! naive twin.

/// `t * (1e-9 + colsum)` in f64: the boundary of `H(A)` for one column.
#[inline]
pub fn bound(t: f32, colsum: f32) -> f64 {
    t as f64 * (1e-9 + colsum as f64)
}

/// `H(A[i][j])` by the rule: `s >= t * (1e-9 + colsum)` in f64.
#[inline]
pub fn bit(s: f32, t: f32, colsum: f32) -> bool {
    s as f64 >= bound(t, colsum)
}

/// The smallest f32 that is `>= x` (`+inf` above `f32::MAX`; NaN for NaN).
pub fn f32_at_least(x: f64) -> f32 {
    let r = x as f32; // round to nearest
    if (r as f64) >= x || r.is_nan() {
        return r;
    }
    // r < x: step r one f32 up (r is finite or -inf here).
    let b = r.to_bits();
    if r == 0.0 {
        f32::from_bits(1) // from +0 or -0: the smallest positive subnormal
    } else if r > 0.0 {
        f32::from_bits(b + 1)
    } else {
        f32::from_bits(b - 1)
    }
}

/// The f32 threshold of one column: for every f32 `s`,
/// `s >= column_threshold(t, colsum)` exactly when [`bit`]`(s, t, colsum)`.
#[inline]
pub fn column_threshold(t: f32, colsum: f32) -> f32 {
    f32_at_least(bound(t, colsum))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn next_up(x: f32) -> f32 {
        if x.is_nan() || x == f32::INFINITY {
            x
        } else if x == 0.0 {
            f32::from_bits(1)
        } else if x > 0.0 {
            f32::from_bits(x.to_bits() + 1)
        } else {
            f32::from_bits(x.to_bits() - 1)
        }
    }
    fn next_down(x: f32) -> f32 {
        -next_up(-x)
    }

    /// The threshold agrees with the f64 rule at, just below and just above
    /// itself, and it is the smallest such f32.
    fn check(t: f32, colsum: f32) {
        let th = column_threshold(t, colsum);
        let x = bound(t, colsum);
        if x.is_nan() {
            assert!(th.is_nan());
            return;
        }
        assert!(th as f64 >= x, "t {t} colsum {colsum}: {th} < {x}");
        let below = next_down(th);
        if th != f32::NEG_INFINITY {
            assert!(
                (below as f64) < x,
                "t {t} colsum {colsum}: {below} also >= {x}"
            );
        }
        for s in [th, below, next_up(th), next_down(below), 0.5 * th, 2.0 * th] {
            assert_eq!(s >= th, bit(s, t, colsum), "s {s} t {t} colsum {colsum}");
        }
    }

    #[test]
    fn threshold_matches_the_f64_rule_on_edges() {
        let edge = [
            0.0,
            -0.0,
            f32::from_bits(1),
            f32::MIN_POSITIVE,
            1e-9,
            0.25,
            0.5,
            1.0,
            2.0,
            63.0,
            1e30,
            f32::MAX,
            -1.0,
            -f32::MAX,
        ];
        for &t in &edge {
            for &c in &edge {
                check(t, c);
                check(t, next_up(c));
                check(t, next_down(c));
            }
        }
    }

    // Random thresholds and column sums: `kernels::selftest`
    // (`attention_thresholds`), which runs on every target, the Cortex-M
    // images included (bpt-core/tests/kernels.rs on the host).

    /// The tie this rule settles: two equal rows dominating a column give an
    /// f32 quotient of exactly 1/2, but the bit is 0 in every summation order.
    #[test]
    fn duplicate_rows_are_below_one_half() {
        let s = 0.999_999_9f32;
        let tiny = [1e-8f32, 3e-9, 2e-8, 1e-10];
        let sequential = tiny.iter().fold(s + s, |a, &b| a + b);
        let pairwise = (s + s) + ((tiny[0] + tiny[1]) + (tiny[2] + tiny[3]));
        for cs in [s + s, sequential, pairwise] {
            assert_eq!(s / (1e-9 + cs), 0.5, "the f32 quotient ties");
            assert!(!bit(s, 0.5, cs));
            assert!(s < column_threshold(0.5, cs));
        }
    }
}
