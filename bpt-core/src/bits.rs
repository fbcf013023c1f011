//! Bit packing of binary values.
//!
//! A row of `len` binary values occupies `words(len)` little-endian `u32`
//! words; value `i` is bit `i % 32` of word `i / 32`. A set bit stands for
//! `+1` (signed values) or `1` (values in {0, 1}); a clear bit for `-1` or
//! `0`. Padding bits past `len` are always zero, so the popcount forms need
//! no masking.

/// Number of `u32` words that hold `len` bits.
pub const fn words(len: usize) -> usize {
    len.div_ceil(32)
}

/// Sets bit `i` of a packed row (does nothing if `i` is out of range).
#[inline]
pub fn set(row: &mut [u32], i: usize) {
    if let Some(w) = row.get_mut(i / 32) {
        *w |= 1u32 << (i % 32);
    }
}

/// Reads bit `i` of a packed row (`false` if `i` is out of range).
#[inline]
pub fn get(row: &[u32], i: usize) -> bool {
    row.get(i / 32).is_some_and(|w| (w >> (i % 32)) & 1 == 1)
}

/// Packs `sign(v) = +1 if v >= 0` of each value into `row` (cleared first).
pub fn pack_sign(values: &[f32], row: &mut [u32]) {
    row.fill(0);
    for (i, &v) in values.iter().enumerate() {
        if v >= 0.0 {
            set(row, i);
        }
    }
}

/// Packs `H(v) = 1 if v >= threshold` of each value into `row` (cleared first).
pub fn pack_step(values: &[f32], threshold: f32, row: &mut [u32]) {
    row.fill(0);
    for (i, &v) in values.iter().enumerate() {
        if v >= threshold {
            set(row, i);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_and_read() {
        let v = [1.0, -1.0, 0.0, -0.0, 0.49, 0.5, f32::NAN];
        let mut row = [0u32; 1];
        pack_sign(&v, &mut row);
        assert_eq!(row[0], 0b0000_1101 | (1 << 4) | (1 << 5));
        pack_step(&v, 0.5, &mut row);
        assert_eq!(row[0], 0b10_0001);
        assert!(get(&row, 5) && !get(&row, 4) && !get(&row, 1000));
        assert_eq!(words(0), 0);
        assert_eq!(words(1), 1);
        assert_eq!(words(32), 1);
        assert_eq!(words(33), 2);
    }
}
