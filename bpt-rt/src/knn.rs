//! k nearest neighbours (model contract, pipeline step 2).

use crate::fps::dist2;

/// The `idx.len()` points nearest to `c` by squared distance, the centroid
/// itself included, the lowest index on a tie; written in ascending
/// `(distance, index)` order. `dist` is scratch of the same length as `idx`.
/// Needs `points.len() >= idx.len()` (checked by the caller); if fewer, the
/// tail of `idx` is left unchanged.
pub fn knn(points: &[[f32; 3]], c: &[f32; 3], dist: &mut [f32], idx: &mut [u32]) {
    let k = idx.len().min(dist.len());
    if k == 0 {
        return;
    }
    let (dist, idx) = (&mut dist[..k], &mut idx[..k]);
    let mut len = 0usize;
    for (j, p) in points.iter().enumerate() {
        let d = dist2(p, c);
        if len == k && d >= dist[k - 1] {
            continue;
        }
        // First slot holding a strictly larger distance: equal distances keep
        // their (lower) indices in front.
        let pos = dist[..len].iter().position(|&x| x > d).unwrap_or(len);
        let end = if len < k { len } else { k - 1 };
        dist.copy_within(pos..end, pos + 1);
        idx.copy_within(pos..end, pos + 1);
        dist[pos] = d;
        idx[pos] = j as u32;
        if len < k {
            len += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(points: &[[f32; 3]], c: &[f32; 3], k: usize) -> std::vec::Vec<u32> {
        let mut v: std::vec::Vec<(f32, u32)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (dist2(p, c), i as u32))
            .collect();
        v.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap().then(a.1.cmp(&b.1)));
        v.iter().take(k).map(|x| x.1).collect()
    }

    extern crate std;

    #[test]
    fn ties_take_lowest_index() {
        let p = [
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0],
        ];
        let mut d = [0.0; 3];
        let mut i = [0u32; 3];
        knn(&p, &[0.0; 3], &mut d, &mut i);
        assert_eq!(i, [1, 4, 0]);
    }

    #[test]
    fn matches_brute_force_on_duplicates() {
        let mut s = 12345u32;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s % 7) as f32 * 0.25
        };
        let pts: std::vec::Vec<[f32; 3]> = (0..300).map(|_| [rnd(), rnd(), rnd()]).collect();
        for k in [1, 2, 7, 32, 300] {
            for c in [0usize, 17, 299] {
                let mut d = std::vec![0.0; k];
                let mut i = std::vec![0u32; k];
                knn(&pts, &pts[c], &mut d, &mut i);
                assert_eq!(i, brute(&pts, &pts[c], k), "k={k} c={c}");
            }
        }
    }
}
