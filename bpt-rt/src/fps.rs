//! Farthest point sampling (model contract, pipeline step 2).

/// Squared Euclidean distance in the contract's order: `(dx*dx + dy*dy) + dz*dz`.
#[inline]
pub fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    (dx * dx + dy * dy) + dz * dz
}

/// Picks `out.len()` centroids among `points`: start at index 0; each next
/// pick is the point whose squared distance to the picked set is largest,
/// the lowest index on a tie (already picked points, at distance 0, included:
/// all-identical points give index 0 again). `mindist` needs `points.len()` floats.
pub fn fps(points: &[[f32; 3]], mindist: &mut [f32], out: &mut [u32]) {
    let m = points.len().min(mindist.len());
    let mindist = &mut mindist[..m];
    mindist.fill(f32::INFINITY);
    let mut cur = 0usize;
    let m = out.len();
    for (s, slot) in out.iter_mut().enumerate() {
        *slot = cur as u32;
        if s + 1 == m {
            break;
        }
        let Some(c) = points.get(cur) else { return };
        let mut best = 0usize;
        let mut best_d = -1.0f32;
        for (i, (p, md)) in points.iter().zip(mindist.iter_mut()).enumerate() {
            let d = dist2(p, c);
            if d < *md {
                *md = d;
            }
            if *md > best_d {
                best_d = *md;
                best = i;
            }
        }
        cur = best;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn picks_farthest_with_lowest_index_ties() {
        // 0 at the origin; 1 and 3 equally far; 2 near.
        let p = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.1, 0.0, 0.0],
            [-1.0, 0.0, 0.0],
        ];
        let mut md = [0.0; 4];
        let mut out = [0u32; 4];
        fps(&p, &mut md, &mut out);
        assert_eq!(out, [0, 1, 3, 2]);
    }

    #[test]
    fn identical_points_repeat_index_zero() {
        let p = [[0.5, 0.5, 0.5]; 5];
        let mut md = [0.0; 5];
        let mut out = [9u32; 3];
        fps(&p, &mut md, &mut out);
        assert_eq!(out, [0, 0, 0]);
    }

    #[test]
    fn duplicates_are_skipped_until_exhausted() {
        // Two distinct positions, each twice.
        let p = [[0.0; 3], [0.0; 3], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]];
        let mut md = [0.0; 4];
        let mut out = [0u32; 4];
        fps(&p, &mut md, &mut out);
        // After 0 and 2 every distance is 0: the lowest index (0) again.
        assert_eq!(out, [0, 2, 0, 0]);
    }
}
