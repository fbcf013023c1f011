//! `PlaceDb` against a brute-force reference on random data, plus edge cases.

use bpt_rt::placedb::{Match, PlaceDb, PlaceDbError};
use std::collections::VecDeque;

/// Tiny xorshift64* PRNG (no extra crates).
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    /// Uniform in [-1, 1).
    fn f32(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    /// Either a continuous value or one of a few quantised values, so that
    /// exact distance ties and Hamming ties are frequent.
    fn desc<const D: usize>(&mut self, quantised: bool) -> [f32; D] {
        let mut d = [0.0; D];
        for v in d.iter_mut() {
            *v = if quantised {
                [-1.0, 0.0, 0.5, 1.0][self.below(4)]
            } else {
                self.f32()
            };
        }
        d
    }
}

fn ref_dist<const D: usize>(a: &[f32; D], b: &[f32; D]) -> f32 {
    let mut acc = 0.0f32;
    for j in 0..D {
        let d = a[j] - b[j];
        acc += d * d;
    }
    acc
}

fn ref_code<const D: usize>(d: &[f32; D]) -> Vec<bool> {
    d.iter().map(|&v| v > 0.0).collect()
}

/// Brute force over the logical entries `entries` (oldest first), restricted to
/// the indices for which `keep` is true.
fn brute<const D: usize>(
    entries: &[(u32, [f32; D])],
    q: &[f32; D],
    k: usize,
    exclude_recent: usize,
    keep: impl Fn(usize) -> bool,
) -> Vec<Match> {
    let eligible = entries.len().saturating_sub(exclude_recent);
    let mut all: Vec<Match> = entries[..eligible]
        .iter()
        .enumerate()
        .filter(|(i, _)| keep(*i))
        .map(|(i, (id, d))| Match {
            id: *id,
            dist_sq: ref_dist(q, d),
            index: i,
        })
        .collect();
    all.sort_by(|a, b| {
        a.dist_sq
            .partial_cmp(&b.dist_sq)
            .unwrap()
            .then(a.index.cmp(&b.index))
    });
    all.truncate(k);
    all
}

/// Reference shortlist: `candidates` eligible indices with the smallest
/// (Hamming, index).
fn ref_shortlist<const D: usize>(
    entries: &[(u32, [f32; D])],
    q: &[f32; D],
    exclude_recent: usize,
    candidates: usize,
) -> Vec<usize> {
    let eligible = entries.len().saturating_sub(exclude_recent);
    let qc = ref_code(q);
    let mut h: Vec<(usize, usize)> = entries[..eligible]
        .iter()
        .enumerate()
        .map(|(i, (_, d))| {
            let c = ref_code(d);
            (c.iter().zip(&qc).filter(|(a, b)| a != b).count(), i)
        })
        .collect();
    h.sort();
    h.truncate(candidates);
    h.into_iter().map(|(_, i)| i).collect()
}

const CAP: usize = 48;
const D: usize = 40; // not a multiple of 32: exercises the padding bits
const W: usize = 2;
type Db = PlaceDb<CAP, D, W>;

fn run_query(db: &Db, q: &[f32; D], k: usize, excl: usize, out_len: usize) -> Vec<Match> {
    let mut out = vec![Match::EMPTY; out_len];
    let n = db.query(q, k, excl, &mut out).unwrap();
    out.truncate(n);
    out
}

fn run_pref(db: &Db, q: &[f32; D], k: usize, excl: usize, cand: usize) -> Vec<Match> {
    let mut out = vec![Match::EMPTY; k];
    let n = db.query_prefiltered(q, k, excl, cand, &mut out).unwrap();
    out.truncate(n);
    out
}

fn model_entries(db: &Db) -> Vec<(u32, [f32; D])> {
    db.iter().map(|e| (e.id, *e.desc)).collect()
}

#[test]
fn random_query_matches_brute_force() {
    let mut rng = Rng::new(1);
    let mut checked = 0;
    for trial in 0..300 {
        let quantised = trial % 2 == 0;
        let mut db = Box::new(Db::new());
        let n = rng.below(CAP + 1);
        let mut entries = Vec::new();
        for i in 0..n {
            let d = rng.desc::<D>(quantised);
            let id = 1000 + i as u32;
            db.add(id, &d).unwrap();
            entries.push((id, d));
        }
        assert_eq!(db.len(), n);
        assert_eq!(model_entries(&db), entries);
        for _ in 0..8 {
            let q = if n > 0 && rng.below(3) == 0 {
                entries[rng.below(n)].1 // exact hit
            } else {
                rng.desc::<D>(quantised)
            };
            let k = rng.below(12);
            let excl = rng.below(n + 3);
            let got = run_query(&db, &q, k, excl, k);
            let want = brute(&entries, &q, k, excl, |_| true);
            assert_eq!(got, want, "trial {trial} n {n} k {k} excl {excl}");
            checked += 1;
        }
    }
    assert_eq!(checked, 2400);
}

#[test]
fn out_shorter_than_k_is_clamped() {
    let mut rng = Rng::new(2);
    let mut db = Box::new(Db::new());
    let mut entries = Vec::new();
    for i in 0..20 {
        let d = rng.desc::<D>(false);
        db.add(i, &d).unwrap();
        entries.push((i, d));
    }
    let q = rng.desc::<D>(false);
    let got = run_query(&db, &q, 10, 0, 3);
    assert_eq!(got, brute(&entries, &q, 3, 0, |_| true));
    // k larger than everything: all eligible entries, sorted.
    let got = run_query(&db, &q, usize::MAX, 5, 64);
    assert_eq!(got.len(), 15);
    assert_eq!(got, brute(&entries, &q, usize::MAX, 5, |_| true));
    // k == 0 / empty out.
    assert_eq!(db.query(&q, 0, 0, &mut [Match::EMPTY; 4]), Ok(0));
    assert_eq!(db.query(&q, 4, 0, &mut []), Ok(0));
}

#[test]
fn ties_prefer_lower_index() {
    let mut db: PlaceDb<8, 4> = PlaceDb::new();
    let a = [1.0, 0.0, 0.0, 0.0];
    let b = [0.0, 1.0, 0.0, 0.0];
    db.add(10, &a).unwrap();
    db.add(11, &b).unwrap();
    db.add(12, &a).unwrap();
    db.add(13, &b).unwrap();
    db.add(14, &a).unwrap();
    let mut out = [Match::EMPTY; 8];
    let n = db.query(&a, 8, 0, &mut out).unwrap();
    assert_eq!(n, 5);
    let got: Vec<(u32, usize, f32)> = out[..n]
        .iter()
        .map(|m| (m.id, m.index, m.dist_sq))
        .collect();
    assert_eq!(
        got,
        vec![
            (10, 0, 0.0),
            (12, 2, 0.0),
            (14, 4, 0.0),
            (11, 1, 2.0),
            (13, 3, 2.0)
        ]
    );
    // Equidistant query: everything ties, pure index order.
    let mid = [0.5, 0.5, 0.0, 0.0];
    let n = db.query(&mid, 3, 0, &mut out).unwrap();
    assert_eq!(n, 3);
    assert_eq!(
        out[..3].iter().map(|m| m.index).collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
    // Ties at the cut-off of k keep the older entries.
    let n = db.query(&a, 2, 0, &mut out).unwrap();
    assert_eq!(n, 2);
    assert_eq!((out[0].id, out[1].id), (10, 12));
}

#[test]
fn exclusion_window_edges() {
    let mut db: PlaceDb<8, 2> = PlaceDb::new();
    for i in 0..5u32 {
        db.add(i, &[i as f32, 0.0]).unwrap();
    }
    let q = [4.0, 0.0]; // nearest is the newest
    let mut out = [Match::EMPTY; 8];
    let ids = |out: &[Match], n: usize| out[..n].iter().map(|m| m.id).collect::<Vec<_>>();

    let n = db.query(&q, 8, 0, &mut out).unwrap();
    assert_eq!(ids(&out, n), vec![4, 3, 2, 1, 0]);
    let n = db.query(&q, 8, 1, &mut out).unwrap();
    assert_eq!(ids(&out, n), vec![3, 2, 1, 0]);
    let n = db.query(&q, 8, 4, &mut out).unwrap();
    assert_eq!(ids(&out, n), vec![0]);
    for excl in [5, 6, 100, usize::MAX] {
        assert_eq!(db.query(&q, 8, excl, &mut out), Ok(0), "excl {excl}");
    }
    // Empty database.
    let empty: PlaceDb<8, 2> = PlaceDb::new();
    assert_eq!(empty.query(&q, 8, 0, &mut out), Ok(0));
}

#[test]
fn capacity_and_full() {
    let mut db: PlaceDb<3, 2> = PlaceDb::new();
    assert_eq!(db.capacity(), 3);
    assert!(db.is_empty());
    for i in 0..3u32 {
        assert!(!db.is_full());
        db.add(i, &[i as f32, 1.0]).unwrap();
    }
    assert!(db.is_full());
    let before: Vec<_> = db.iter().map(|e| (e.id, *e.desc)).collect();
    assert_eq!(
        db.add(99, &[9.0, 9.0]),
        Err(PlaceDbError::Full { capacity: 3 })
    );
    let after: Vec<_> = db.iter().map(|e| (e.id, *e.desc)).collect();
    assert_eq!(before, after, "a rejected add must not modify the database");
    assert_eq!(db.len(), 3);
    assert!(db.get(3).is_none());
    assert_eq!(db.get(2).unwrap().id, 2);

    db.clear();
    assert!(db.is_empty());
    assert!(db.get(0).is_none());
    assert_eq!(db.iter().count(), 0);
    db.add(7, &[0.0, 0.0]).unwrap();
    assert_eq!(db.get(0).unwrap().id, 7);

    // Zero capacity.
    let mut z: PlaceDb<0, 2> = PlaceDb::new();
    assert_eq!(
        z.add(1, &[0.0, 0.0]),
        Err(PlaceDbError::Full { capacity: 0 })
    );
    assert_eq!(
        z.add_evicting_oldest(1, &[0.0, 0.0]),
        Err(PlaceDbError::Full { capacity: 0 })
    );
    assert_eq!(z.query(&[0.0, 0.0], 4, 0, &mut [Match::EMPTY; 4]), Ok(0));
}

#[test]
fn eviction_mode_ring_buffer() {
    let mut db: PlaceDb<3, 1> = PlaceDb::new();
    assert_eq!(db.add_evicting_oldest(0, &[0.0]), Ok(None));
    assert_eq!(db.add_evicting_oldest(1, &[1.0]), Ok(None));
    assert_eq!(db.add_evicting_oldest(2, &[2.0]), Ok(None));
    assert_eq!(db.add_evicting_oldest(3, &[3.0]), Ok(Some(0)));
    assert_eq!(db.add_evicting_oldest(4, &[4.0]), Ok(Some(1)));
    assert_eq!(db.len(), 3);
    assert_eq!(db.iter().map(|e| e.id).collect::<Vec<_>>(), vec![2, 3, 4]);
    assert_eq!(db.get(0).unwrap().desc, &[2.0]);
    // Plain add still refuses when full.
    assert_eq!(db.add(5, &[5.0]), Err(PlaceDbError::Full { capacity: 3 }));
    // Indices are logical (0 = oldest stored), and exclusion counts from the newest.
    let mut out = [Match::EMPTY; 3];
    let n = db.query(&[0.0], 3, 1, &mut out).unwrap();
    assert_eq!(n, 2);
    assert_eq!(
        out[..2],
        [
            Match {
                id: 2,
                dist_sq: 4.0,
                index: 0
            },
            Match {
                id: 3,
                dist_sq: 9.0,
                index: 1
            }
        ]
    );
    // Wrap several times.
    for i in 5..20u32 {
        assert_eq!(db.add_evicting_oldest(i, &[i as f32]), Ok(Some(i - 3)));
    }
    assert_eq!(
        db.iter().map(|e| e.id).collect::<Vec<_>>(),
        vec![17, 18, 19]
    );
    // Clear resets the ring.
    db.clear();
    assert_eq!(db.add_evicting_oldest(50, &[0.5]), Ok(None));
    assert_eq!(db.get(0).unwrap().id, 50);
}

#[test]
fn random_eviction_against_model() {
    let mut rng = Rng::new(3);
    let mut db = Box::new(Db::new());
    let mut model: VecDeque<(u32, [f32; D])> = VecDeque::new();
    for step in 0..2000u32 {
        match rng.below(10) {
            0 if step % 97 == 0 => {
                db.clear();
                model.clear();
            }
            0..=6 => {
                let d = rng.desc::<D>(step % 3 == 0);
                let ev = db.add_evicting_oldest(step, &d).unwrap();
                let want = if model.len() == CAP {
                    model.pop_front().map(|e| e.0)
                } else {
                    None
                };
                model.push_back((step, d));
                assert_eq!(ev, want);
            }
            7 => {
                let d = rng.desc::<D>(false);
                let r = db.add(step, &d);
                if model.len() == CAP {
                    assert_eq!(r, Err(PlaceDbError::Full { capacity: CAP }));
                } else {
                    r.unwrap();
                    model.push_back((step, d));
                }
            }
            _ => {
                let entries: Vec<_> = model.iter().copied().collect();
                assert_eq!(model_entries(&db), entries);
                let q = rng.desc::<D>(step % 3 == 0);
                let k = 1 + rng.below(8);
                let excl = rng.below(entries.len() + 2);
                assert_eq!(
                    run_query(&db, &q, k, excl, k),
                    brute(&entries, &q, k, excl, |_| true)
                );
                let cand = rng.below(entries.len() + 2);
                let short = ref_shortlist(&entries, &q, excl, cand);
                assert_eq!(
                    run_pref(&db, &q, k, excl, cand),
                    brute(&entries, &q, k, excl, |i| short.contains(&i)),
                    "step {step} cand {cand}"
                );
            }
        }
    }
}

#[test]
fn prefilter_all_candidates_equals_exact() {
    let mut rng = Rng::new(4);
    for trial in 0..100 {
        let mut db = Box::new(Db::new());
        let n = 1 + rng.below(CAP);
        for i in 0..n {
            db.add(i as u32, &rng.desc::<D>(trial % 2 == 0)).unwrap();
        }
        let q = rng.desc::<D>(trial % 2 == 0);
        let k = 1 + rng.below(10);
        let excl = rng.below(n + 1);
        let exact = run_query(&db, &q, k, excl, k);
        let eligible = n.saturating_sub(excl);
        for cand in [eligible, eligible + 1, n, CAP, usize::MAX] {
            assert_eq!(run_pref(&db, &q, k, excl, cand), exact, "cand {cand}");
        }
    }
}

#[test]
fn prefilter_random_against_reference_shortlist() {
    let mut rng = Rng::new(5);
    for trial in 0..300 {
        let quantised = trial % 2 == 0;
        let mut db = Box::new(Db::new());
        let n = rng.below(CAP + 1);
        let mut entries = Vec::new();
        for i in 0..n {
            let d = rng.desc::<D>(quantised);
            db.add(i as u32 * 3, &d).unwrap();
            entries.push((i as u32 * 3, d));
        }
        for _ in 0..6 {
            let q = rng.desc::<D>(quantised);
            let k = rng.below(10);
            let excl = rng.below(n + 2);
            let cand = rng.below(n + 2);
            let short = ref_shortlist(&entries, &q, excl, cand);
            let want = brute(&entries, &q, k, excl, |i| short.contains(&i));
            assert_eq!(run_pref(&db, &q, k, excl, cand), want, "trial {trial}");
        }
    }
}

#[test]
fn prefilter_shortlist_semantics() {
    // Entry 0 is the L2-nearest but has the worst sign code; with one
    // candidate it must be skipped in favour of the Hamming-nearest.
    let mut db: PlaceDb<4, 4, 1> = PlaceDb::new();
    let q = [0.01, 0.01, 0.01, 0.01];
    db.add(0, &[-0.001, -0.001, -0.001, -0.001]).unwrap(); // ham 4, close in L2
    db.add(1, &[5.0, 5.0, 5.0, 5.0]).unwrap(); // ham 0, far
    db.add(2, &[5.0, 5.0, 5.0, -5.0]).unwrap(); // ham 1
    let mut out = [Match::EMPTY; 4];
    assert_eq!(db.query(&q, 1, 0, &mut out), Ok(1));
    assert_eq!(out[0].id, 0);
    assert_eq!(db.query_prefiltered(&q, 4, 0, 1, &mut out), Ok(1));
    assert_eq!(out[0].id, 1);
    assert_eq!(db.query_prefiltered(&q, 4, 0, 2, &mut out), Ok(2));
    assert_eq!((out[0].id, out[1].id), (1, 2));
    assert_eq!(db.query_prefiltered(&q, 4, 0, 3, &mut out), Ok(3));
    assert_eq!(out[0].id, 0);
    assert_eq!(db.query_prefiltered(&q, 4, 0, 0, &mut out), Ok(0));
    assert_eq!(db.query_prefiltered(&q, 0, 0, 2, &mut out), Ok(0));
    // Exclusion applies before the shortlist.
    assert_eq!(db.query_prefiltered(&q, 4, 2, 1, &mut out), Ok(1));
    assert_eq!(out[0].id, 0);

    // Codes: bit j set iff component j > 0 (zero and -0 are clear).
    db.add(3, &[1.0, 0.0, -0.0, 2.0]).unwrap();
    assert_eq!(db.sign_code(3), Some(&[0b1001]));
    assert_eq!(db.sign_code(1), Some(&[0b1111]));
    assert_eq!(db.sign_code(4), None);
    let mut d = [0.0f32; D];
    d[0] = 1.0;
    d[33] = 1.0;
    d[39] = 0.5;
    assert_eq!(Db::encode_signs(&d), [1, (1 << 1) | (1 << 7)]);
    assert_eq!(PlaceDb::<4, 4>::encode_signs(&[1.0; 4]), []);
}

#[test]
fn non_finite_rejected() {
    let mut db: PlaceDb<4, 3, 1> = PlaceDb::new();
    db.add(1, &[0.0, 1.0, 2.0]).unwrap();
    let mut out = [Match::EMPTY; 4];
    for (bad, comp) in [
        ([f32::NAN, 0.0, 0.0], 0),
        ([0.0, 0.0, f32::NAN], 2),
        ([0.0, f32::INFINITY, f32::NAN], 1),
        ([0.0, 0.0, f32::NEG_INFINITY], 2),
        ([-f32::NAN, 0.0, 0.0], 0),
    ] {
        let e = PlaceDbError::NonFinite { component: comp };
        assert_eq!(db.add(9, &bad), Err(e));
        assert_eq!(db.add_evicting_oldest(9, &bad), Err(e));
        assert_eq!(db.query(&bad, 4, 0, &mut out), Err(e));
        assert_eq!(db.query_prefiltered(&bad, 4, 0, 1, &mut out), Err(e));
        assert_eq!(db.query_prefiltered(&bad, 4, 0, 100, &mut out), Err(e));
    }
    assert_eq!(db.len(), 1);
    // Non-finite check happens before the full check.
    let mut full: PlaceDb<1, 1> = PlaceDb::new();
    full.add(0, &[0.0]).unwrap();
    assert_eq!(
        full.add(1, &[f32::NAN]),
        Err(PlaceDbError::NonFinite { component: 0 })
    );
    assert_eq!(
        full.add_evicting_oldest(1, &[f32::NAN]),
        Err(PlaceDbError::NonFinite { component: 0 })
    );
    assert_eq!(full.get(0).unwrap().id, 0);
}

#[test]
fn huge_finite_values_do_not_produce_nan() {
    let mut db: PlaceDb<2, 2> = PlaceDb::new();
    db.add(0, &[f32::MAX, -f32::MAX]).unwrap();
    db.add(1, &[0.0, 0.0]).unwrap();
    let mut out = [Match::EMPTY; 2];
    assert_eq!(db.query(&[1.0, 1.0], 2, 0, &mut out), Ok(2));
    assert_eq!((out[0].id, out[0].dist_sq), (1, 2.0));
    assert_eq!((out[1].id, out[1].dist_sq), (0, f32::INFINITY));
    // Both overflow to +inf: a tie, broken by the lower index.
    assert_eq!(db.query(&[-f32::MAX, f32::MAX], 2, 0, &mut out), Ok(2));
    assert_eq!((out[0].id, out[1].id), (0, 1));
    assert!(out.iter().all(|m| m.dist_sq == f32::INFINITY));
}

#[test]
fn errors_display_and_trait() {
    let full = PlaceDbError::Full { capacity: 8 };
    let nan = PlaceDbError::NonFinite { component: 3 };
    assert_eq!(full.to_string(), "place database is full (8 entries)");
    assert_eq!(nan.to_string(), "descriptor component 3 is not finite");
    let e: &dyn core::error::Error = &nan;
    assert!(e.source().is_none());
}

static STATIC_DB: PlaceDb<16, 8, 1> = PlaceDb::new();

#[test]
fn const_construction_and_misc() {
    assert!(STATIC_DB.is_empty());
    assert_eq!(STATIC_DB.capacity(), 16);
    let db: PlaceDb<2, 2> = Default::default();
    assert_eq!(db.len(), 0);
    let s = format!("{db:?}");
    assert!(s.contains("capacity: 2") && s.contains("len: 0"), "{s}");
    let mut a: PlaceDb<2, 2> = PlaceDb::new();
    a.add(5, &[1.0, 2.0]).unwrap();
    let b = a.clone();
    assert_eq!(b.get(0).unwrap().desc, &[1.0, 2.0]);
    assert_eq!(Match::default(), Match::EMPTY);
}
