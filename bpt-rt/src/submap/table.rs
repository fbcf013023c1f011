//! Fixed-capacity voxel table: a dense array of [`Voxel`]s plus an
//! open-addressing (linear probing) index of `u32` slots holding
//! `entry + 1` (0 = empty). The slot layout never influences a result: every
//! consumer sorts the dense array or only counts distinct keys.

use bytemuck::{Pod, Zeroable};

/// Quanta per metre (2¹⁶).
pub(crate) const QUANTA_PER_M: f32 = 65536.0;

/// One voxel (40 bytes, align 8).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable)]
pub(crate) struct Voxel {
    /// While streaming: the voxel key at the current level. From stage 2 of
    /// `finish` on: the bit patterns of the `f32` centroid.
    pub(crate) tag: [i32; 3],
    /// Number of raw points.
    pub(crate) count: u32,
    /// Sums of the quantised coordinates (exact).
    pub(crate) sum: [i64; 3],
}

/// Bytes per voxel entry.
pub(crate) const VOXEL_BYTES: usize = core::mem::size_of::<Voxel>();
/// Bytes per index slot.
pub(crate) const SLOT_BYTES: usize = core::mem::size_of::<u32>();
/// Alignment the scratch carving needs.
pub(crate) const SCRATCH_ALIGN: usize = core::mem::align_of::<Voxel>();

/// Number of index slots for a table of `max_voxels` entries: the next power
/// of two `>= 2 · max_voxels` (load factor <= 1/2), at least 16.
pub(crate) const fn index_slots(max_voxels: usize) -> Option<usize> {
    let twice = match max_voxels.checked_mul(2) {
        Some(t) => t,
        None => return None,
    };
    let twice = if twice < 16 { 16 } else { twice };
    twice.checked_next_power_of_two()
}

impl Voxel {
    /// The centroid stored in `tag` (valid after `store_centroid`).
    pub(crate) fn centroid(&self) -> [f32; 3] {
        self.tag.map(|b| f32::from_bits(b as u32))
    }

    /// Replaces the key by the exact centroid's `f32` bits.
    pub(crate) fn store_centroid(&mut self) {
        let c = mean_m(self.sum, self.count);
        self.tag = c.map(|v| v.to_bits() as i32);
    }
}

/// Mean of quantised sums in metres: `((sum / count) + 0.5) · 2⁻¹⁶` in `f64`,
/// rounded once to `f32` (the `+ 0.5` undoes the half-quantum bias of
/// `floor`).
pub(crate) fn mean_m(sum: [i64; 3], count: u32) -> [f32; 3] {
    let n = if count == 0 { 1.0 } else { count as f64 };
    sum.map(|s| (((s as f64) / n + 0.5) * (1.0 / 65536.0)) as f32)
}

/// Deterministic 32-bit mix of a 3-D integer key.
pub(crate) fn hash3(k: [i32; 3]) -> u32 {
    let [a, b, c] = k;
    let mut h = (a as u32).wrapping_mul(0x8DA6_B343);
    h ^= (b as u32).wrapping_mul(0xD816_3841);
    h ^= (c as u32).wrapping_mul(0xCB1A_B31F);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7FEB_352D);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846C_A68B);
    h ^ (h >> 16)
}

/// Result of a probe.
pub(crate) enum Probe {
    /// The key is held by this entry.
    Found(usize),
    /// The key is absent; this slot is free for it.
    Vacant(usize),
}

/// Linear probing for the entry `eq` accepts. `None` only if the index is
/// full or malformed (never with a load factor <= 1/2).
pub(crate) fn probe(
    index: &[u32],
    voxels: &[Voxel],
    hash: u32,
    eq: impl Fn(&Voxel) -> bool,
) -> Option<Probe> {
    let n = index.len();
    if n == 0 || !n.is_power_of_two() {
        return None;
    }
    let mask = n - 1;
    let mut slot = hash as usize & mask;
    for _ in 0..n {
        let v = *index.get(slot)?;
        if v == 0 {
            return Some(Probe::Vacant(slot));
        }
        let i = (v - 1) as usize;
        if voxels.get(i).is_some_and(&eq) {
            return Some(Probe::Found(i));
        }
        slot = (slot + 1) & mask;
    }
    None
}

/// Adds `src` into `dst` (count and exact sums).
pub(crate) fn merge(dst: &mut Voxel, src: &Voxel) {
    dst.count = dst.count.saturating_add(src.count);
    for (d, s) in dst.sum.iter_mut().zip(src.sum) {
        *d = d.wrapping_add(s);
    }
}

/// Halves the resolution of the first `len` entries in place (keys `>> 1`,
/// i.e. exact floor division by two) and merges entries that now share a
/// key. Returns the new length. Order of the survivors: order of first
/// occurrence (irrelevant for results, see the module docs).
pub(crate) fn coarsen(voxels: &mut [Voxel], index: &mut [u32], len: usize) -> usize {
    index.fill(0);
    let mut w = 0usize;
    for i in 0..len {
        let Some(mut e) = voxels.get(i).copied() else {
            break;
        };
        e.tag = e.tag.map(|k| k >> 1);
        let key = e.tag;
        let head = voxels.get(..w).unwrap_or(&[]);
        match probe(index, head, hash3(key), |v| v.tag == key) {
            Some(Probe::Found(j)) => {
                if let Some(d) = voxels.get_mut(j) {
                    merge(d, &e);
                }
            }
            Some(Probe::Vacant(slot)) => {
                if let (Some(d), Some(s)) = (voxels.get_mut(w), index.get_mut(slot)) {
                    *d = e;
                    *s = (w + 1) as u32;
                    w += 1;
                }
            }
            None => {}
        }
    }
    w
}
