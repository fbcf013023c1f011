//! Fixed-capacity loop-closure place database.
//!
//! A SLAM front end computes one global descriptor per keyframe (the BPT
//! output) and calls [`PlaceDb::add`]; for loop-closure detection it calls
//! [`PlaceDb::query`] with the newest descriptor, excluding the last few
//! entries (which trivially match themselves / their neighbours in time).
//!
//! Everything lives inline in the struct: no heap, no allocation, no
//! `unsafe`. Capacity `CAP` and descriptor length `D` are const generics.
//! The optional third parameter `W` enables a 1-bit sign code per entry
//! (`W` must be `0` — no codes — or exactly `D.div_ceil(32)`), which
//! [`PlaceDb::query_prefiltered`] uses to shortlist candidates by Hamming
//! distance before exact re-ranking.
//!
//! # Ordering and indices
//!
//! Entries are kept in insertion order. An entry's *index* is its position
//! among the currently stored entries: `0` is the oldest, `len() - 1` the
//! most recently added. Indices are what [`PlaceDb::get`] takes and what
//! [`Match::index`] reports; they are stable until the next mutation
//! (in ring-buffer mode, evicting the oldest entry shifts every index down
//! by one). Use the caller-chosen `id` as a permanent key.
//!
//! Query results are sorted by squared L2 distance ascending, ties broken by
//! the lower index (the older entry). Distances are accumulated in `f32`
//! sequentially from component `0` to `D - 1`.
//!
//! # Memory
//!
//! `PlaceDb<CAP, D, W>` occupies roughly `CAP * (4 * D + 4 * W + 4)` bytes.
//! Large databases should be placed in a `static` (the constructor is a
//! `const fn`) or in memory the caller owns, not on a small stack.

use core::cmp::Ordering;
use core::fmt;

/// Errors reported by [`PlaceDb`].
#[non_exhaustive]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum PlaceDbError {
    /// The database holds `capacity` entries already; nothing was stored.
    Full {
        /// The database capacity (`CAP`).
        capacity: usize,
    },
    /// A descriptor component is NaN or infinite; nothing was stored / queried.
    NonFinite {
        /// Index of the first non-finite component.
        component: usize,
    },
}

impl fmt::Display for PlaceDbError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PlaceDbError::Full { capacity } => {
                write!(f, "place database is full ({capacity} entries)")
            }
            PlaceDbError::NonFinite { component } => {
                write!(f, "descriptor component {component} is not finite")
            }
        }
    }
}

impl core::error::Error for PlaceDbError {}

/// One query result.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Match {
    /// The id given to [`PlaceDb::add`] for this entry.
    pub id: u32,
    /// Squared L2 distance between the query and the stored descriptor.
    pub dist_sq: f32,
    /// Position of the entry in insertion order (`0` = oldest stored entry),
    /// valid for [`PlaceDb::get`] until the database is next modified.
    pub index: usize,
}

impl Match {
    /// An all-zero match, handy to initialise output buffers in `const`/`static` context.
    pub const EMPTY: Match = Match {
        id: 0,
        dist_sq: 0.0,
        index: 0,
    };
}

/// A stored entry, as returned by [`PlaceDb::get`] and [`PlaceDb::iter`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Entry<'a, const D: usize> {
    /// The caller-chosen id.
    pub id: u32,
    /// The stored descriptor.
    pub desc: &'a [f32; D],
}

/// Fixed-capacity place database of `CAP` descriptors of `D` floats.
///
/// `W` is the number of 32-bit words of the optional sign code: `0` (the
/// default) stores no codes, otherwise it must equal `D.div_ceil(32)`
/// (checked at compile time) and enables [`PlaceDb::query_prefiltered`].
#[derive(Clone)]
pub struct PlaceDb<const CAP: usize, const D: usize, const W: usize = 0> {
    descs: [[f32; D]; CAP],
    codes: [[u32; W]; CAP],
    ids: [u32; CAP],
    /// Physical slot of the oldest entry.
    head: usize,
    /// Number of stored entries.
    len: usize,
}

impl<const CAP: usize, const D: usize, const W: usize> Default for PlaceDb<CAP, D, W> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const CAP: usize, const D: usize, const W: usize> fmt::Debug for PlaceDb<CAP, D, W> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PlaceDb")
            .field("capacity", &CAP)
            .field("dim", &D)
            .field("code_words", &W)
            .field("len", &self.len)
            .finish_non_exhaustive()
    }
}

/// Squared L2 distance, accumulated sequentially in `f32`.
#[inline]
fn dist_sq<const D: usize>(a: &[f32; D], b: &[f32; D]) -> f32 {
    let mut acc = 0.0f32;
    for (x, y) in a.iter().zip(b.iter()) {
        let d = x - y;
        acc += d * d;
    }
    acc
}

#[inline]
fn hamming<const W: usize>(a: &[u32; W], b: &[u32; W]) -> u32 {
    a.iter()
        .zip(b.iter())
        .map(|(x, y)| (x ^ y).count_ones())
        .sum()
}

fn check_finite<const D: usize>(desc: &[f32; D]) -> Result<(), PlaceDbError> {
    match desc.iter().position(|v| !v.is_finite()) {
        Some(component) => Err(PlaceDbError::NonFinite { component }),
        None => Ok(()),
    }
}

/// `(dist, index)` ascending; `dist` is never NaN here but `total_cmp` keeps
/// the order total regardless.
#[inline]
fn better(a_dist: f32, a_idx: usize, b: &Match) -> bool {
    match a_dist.total_cmp(&b.dist_sq) {
        Ordering::Less => true,
        Ordering::Equal => a_idx < b.index,
        Ordering::Greater => false,
    }
}

/// Insert `m` into the sorted prefix `out[..*n]` keeping at most `out.len()`
/// entries (`out.len() > 0`).
#[inline]
fn insert_sorted(out: &mut [Match], n: &mut usize, m: Match) {
    let k = out.len();
    if *n == k {
        if !better(m.dist_sq, m.index, &out[k - 1]) {
            return;
        }
        *n -= 1;
    }
    // Shift larger elements right.
    let mut pos = *n;
    while pos > 0 && better(m.dist_sq, m.index, &out[pos - 1]) {
        out[pos] = out[pos - 1];
        pos -= 1;
    }
    out[pos] = m;
    *n += 1;
}

impl<const CAP: usize, const D: usize, const W: usize> PlaceDb<CAP, D, W> {
    /// An empty database. `const`, so it can initialise a `static`.
    pub const fn new() -> Self {
        const {
            assert!(
                W == 0 || W == D.div_ceil(32),
                "PlaceDb: W must be 0 (no sign codes) or D.div_ceil(32)"
            )
        };
        Self {
            descs: [[0.0; D]; CAP],
            codes: [[0; W]; CAP],
            ids: [0; CAP],
            head: 0,
            len: 0,
        }
    }

    /// Number of stored entries.
    pub const fn len(&self) -> usize {
        self.len
    }

    /// `true` when no entry is stored.
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// `true` when `len() == capacity()`.
    pub const fn is_full(&self) -> bool {
        self.len == CAP
    }

    /// Maximum number of entries (`CAP`).
    pub const fn capacity(&self) -> usize {
        CAP
    }

    /// Remove every entry (the storage is not zeroed).
    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
    }

    /// Physical slot of logical index `i < len` (`CAP > 0` implied).
    #[inline]
    fn slot(&self, i: usize) -> usize {
        let s = self.head + i;
        if s >= CAP {
            s - CAP
        } else {
            s
        }
    }

    /// The entry at `index` (`0` = oldest), or `None` when `index >= len()`.
    pub fn get(&self, index: usize) -> Option<Entry<'_, D>> {
        if index >= self.len {
            return None;
        }
        let s = self.slot(index);
        Some(Entry {
            id: self.ids[s],
            desc: &self.descs[s],
        })
    }

    /// The sign code of the entry at `index` (bit `j` of word `j / 32` is set
    /// when component `j` is `> 0`), or `None` when `index >= len()`.
    /// Always an empty array when `W == 0`.
    pub fn sign_code(&self, index: usize) -> Option<&[u32; W]> {
        if index >= self.len {
            return None;
        }
        Some(&self.codes[self.slot(index)])
    }

    /// Iterate the stored entries from oldest to newest.
    pub fn iter(&self) -> impl Iterator<Item = Entry<'_, D>> + '_ {
        (0..self.len).filter_map(move |i| self.get(i))
    }

    /// Compute the sign code of a descriptor: bit `j % 32` of word `j / 32`
    /// is set when `desc[j] > 0.0`. Returns an empty array when `W == 0`.
    pub fn encode_signs(desc: &[f32; D]) -> [u32; W] {
        let mut code = [0u32; W];
        if W == 0 {
            return code;
        }
        for (j, &v) in desc.iter().enumerate() {
            if v > 0.0 {
                code[j / 32] |= 1 << (j % 32);
            }
        }
        code
    }

    fn write_slot(&mut self, s: usize, id: u32, desc: &[f32; D]) {
        self.descs[s] = *desc;
        self.ids[s] = id;
        self.codes[s] = Self::encode_signs(desc);
    }

    /// Append an entry as the newest one.
    ///
    /// # Errors
    /// - [`PlaceDbError::NonFinite`] if `desc` contains NaN or ±inf;
    /// - [`PlaceDbError::Full`] if `len() == capacity()`. The database is left
    ///   unchanged and the new entry is *not* stored: the caller decides
    ///   whether to drop it, [`clear`](Self::clear), or use
    ///   [`add_evicting_oldest`](Self::add_evicting_oldest) instead.
    pub fn add(&mut self, id: u32, desc: &[f32; D]) -> Result<(), PlaceDbError> {
        check_finite(desc)?;
        if self.len >= CAP {
            return Err(PlaceDbError::Full { capacity: CAP });
        }
        let s = self.slot(self.len);
        self.write_slot(s, id, desc);
        self.len += 1;
        Ok(())
    }

    /// Append an entry; when the database is full, the oldest entry is
    /// overwritten (ring-buffer mode) and its id is returned.
    ///
    /// Every index shifts down by one after an eviction.
    ///
    /// # Errors
    /// - [`PlaceDbError::NonFinite`] if `desc` contains NaN or ±inf (nothing
    ///   is evicted);
    /// - [`PlaceDbError::Full`] only when `CAP == 0`.
    pub fn add_evicting_oldest(
        &mut self,
        id: u32,
        desc: &[f32; D],
    ) -> Result<Option<u32>, PlaceDbError> {
        check_finite(desc)?;
        if CAP == 0 {
            return Err(PlaceDbError::Full { capacity: 0 });
        }
        if self.len < CAP {
            let s = self.slot(self.len);
            self.write_slot(s, id, desc);
            self.len += 1;
            return Ok(None);
        }
        let s = self.head;
        let evicted = self.ids[s];
        self.write_slot(s, id, desc);
        self.head = if s + 1 == CAP { 0 } else { s + 1 };
        Ok(Some(evicted))
    }

    /// Number of entries eligible for a query with this exclusion window.
    #[inline]
    fn eligible(&self, exclude_recent: usize) -> usize {
        self.len.saturating_sub(exclude_recent)
    }

    /// The `k` nearest stored descriptors by squared L2 distance.
    ///
    /// The `exclude_recent` most recently added entries are not considered
    /// (`0` considers all; `>= len()` yields no result). Results are written
    /// to `out` sorted by distance ascending, ties by lower index (older
    /// entry); at most `min(k, out.len())` are written. Returns the number of
    /// matches written, `min(k, out.len(), len() - exclude_recent)`.
    ///
    /// Cost: `O(len * (D + k))`, no allocation.
    ///
    /// # Errors
    /// [`PlaceDbError::NonFinite`] if `desc` contains NaN or ±inf.
    pub fn query(
        &self,
        desc: &[f32; D],
        k: usize,
        exclude_recent: usize,
        out: &mut [Match],
    ) -> Result<usize, PlaceDbError> {
        check_finite(desc)?;
        let k = k.min(out.len());
        let eligible = self.eligible(exclude_recent);
        if k == 0 || eligible == 0 {
            return Ok(0);
        }
        let out = &mut out[..k];
        let mut n = 0;
        for i in 0..eligible {
            let s = self.slot(i);
            let m = Match {
                id: self.ids[s],
                dist_sq: dist_sq(desc, &self.descs[s]),
                index: i,
            };
            insert_sorted(out, &mut n, m);
        }
        Ok(n)
    }

    /// Like [`query`](Self::query), but first shortlists the `candidates`
    /// eligible entries with the smallest Hamming distance between sign
    /// codes (ties by lower index), then ranks only those by exact squared
    /// L2 distance. With `candidates >= len() - exclude_recent` the result
    /// is identical to [`query`](Self::query); `candidates == 0` yields no
    /// result.
    ///
    /// Only available with sign codes (`W == D.div_ceil(32)`, `D > 0`);
    /// calling it on a `W == 0` database is a compile-time error.
    ///
    /// Cost: `O(len * W * log2(D))` popcounts to find the shortlist
    /// threshold (no scratch memory), plus `O(candidates * (D + k))`.
    ///
    /// # Errors
    /// [`PlaceDbError::NonFinite`] if `desc` contains NaN or ±inf.
    pub fn query_prefiltered(
        &self,
        desc: &[f32; D],
        k: usize,
        exclude_recent: usize,
        candidates: usize,
        out: &mut [Match],
    ) -> Result<usize, PlaceDbError> {
        const {
            assert!(
                W > 0 && W * 32 >= D,
                "PlaceDb::query_prefiltered needs sign codes: W = D.div_ceil(32)"
            )
        };
        check_finite(desc)?;
        let eligible = self.eligible(exclude_recent);
        if candidates >= eligible {
            return self.query(desc, k, exclude_recent, out);
        }
        let k = k.min(out.len());
        if k == 0 || candidates == 0 {
            return Ok(0);
        }
        let qcode = Self::encode_signs(desc);
        let ham = |i: usize| hamming(&qcode, &self.codes[self.slot(i)]);
        let count_le = |h: u32| (0..eligible).filter(|&i| ham(i) <= h).count();

        // Smallest threshold `t` with count(ham <= t) >= candidates. Hamming
        // distances are at most D (padding bits are zero in every code), so
        // `t = D` always satisfies the predicate.
        let mut lo: u32 = 0;
        let mut hi: u32 = u32::try_from(D).unwrap_or(u32::MAX);
        while lo < hi {
            let mid = lo + (hi - lo) / 2;
            if count_le(mid) >= candidates {
                hi = mid;
            } else {
                lo = mid + 1;
            }
        }
        let t = lo;
        // Everything strictly below `t` is in; entries at exactly `t` fill the
        // remaining slots in index order.
        let below = if t == 0 { 0 } else { count_le(t - 1) };
        let mut at_threshold_left = candidates - below;

        let out = &mut out[..k];
        let mut n = 0;
        for i in 0..eligible {
            let h = ham(i);
            if h > t {
                continue;
            }
            if h == t {
                if at_threshold_left == 0 {
                    continue;
                }
                at_threshold_left -= 1;
            }
            let s = self.slot(i);
            let m = Match {
                id: self.ids[s],
                dist_sq: dist_sq(desc, &self.descs[s]),
                index: i,
            };
            insert_sorted(out, &mut n, m);
        }
        Ok(n)
    }
}
