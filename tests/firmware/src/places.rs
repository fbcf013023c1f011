//! The loop-closure rule of image `placedb-m4`, compiled twice: into the
//! image, and into `build.rs` (`#[path]`), which runs it with the host build
//! of `bpt_rt::placedb` on the host descriptors to get the expectation the
//! image must reproduce. Plain `core` + `libm`, no state.
//!
//! The rule is `bpt-convert demo`'s: query every eligible stored place
//! (sorted by squared L2 distance), take the nearest `d1` and the median
//! `dm` (the entry at `n / 2`), and accept the nearest as a loop closure when
//! `sqrt(d1) / sqrt(dm) <= ratio`. Ground truth, also the demo's: a frame
//! *revisits* a place when an eligible stored frame lies within the radius
//! of its pose, and a closure is *true* when the matched frame does.

use bpt_rt::placedb::Match;

/// A frame's ground-truth position (`poses.csv`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Frame index in the sequence (the id stored in the `PlaceDb`).
    pub frame: u32,
    /// Easting, metres.
    pub x: f64,
    /// Northing, metres.
    pub y: f64,
}

/// What one query found, reduced by the acceptance rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Nearest {
    /// Id of the nearest eligible stored place.
    pub id: u32,
    /// Its squared L2 distance.
    pub dist_sq: f32,
    /// Squared L2 distance of the median eligible place (index `n / 2`).
    pub median_dist_sq: f32,
    /// `sqrt(dist_sq) / sqrt(median_dist_sq)` (1 if the median is 0).
    pub ratio: f32,
    /// `ratio <= ratio_max`: reported as a loop closure.
    pub closure: bool,
}

/// The nearest of `matches` (a full query result, sorted as `PlaceDb`
/// returns it) and the demo's ratio test; `None` when nothing was eligible.
pub fn nearest(matches: &[Match], ratio_max: f32) -> Option<Nearest> {
    let first = matches.first()?;
    let median = matches[matches.len() / 2];
    let d1 = libm::sqrtf(first.dist_sq);
    let dm = libm::sqrtf(median.dist_sq);
    let ratio = if dm > 0.0 { d1 / dm } else { 1.0 };
    Some(Nearest {
        id: first.id,
        dist_sq: first.dist_sq,
        median_dist_sq: median.dist_sq,
        ratio,
        closure: ratio <= ratio_max,
    })
}

/// Metres between two poses.
pub fn metres(a: &Pose, b: &Pose) -> f64 {
    let (dx, dy) = (a.x - b.x, a.y - b.y);
    libm::sqrt(dx * dx + dy * dy)
}

/// Number of stored places a query of frame `i` considers: every earlier
/// frame is stored (each is added after its query), less the
/// `exclude_recent` newest.
pub fn eligible(i: usize, exclude_recent: usize) -> usize {
    i.saturating_sub(exclude_recent)
}

/// Ground truth for frame `i` of `poses`: the nearest eligible earlier frame
/// within `radius` metres (its position in `poses` and the distance), if
/// any. `None` means the frame does not revisit a place.
pub fn revisit(
    poses: &[Pose],
    i: usize,
    exclude_recent: usize,
    radius: f64,
) -> Option<(usize, f64)> {
    let mut best: Option<(usize, f64)> = None;
    for (j, p) in poses[..eligible(i, exclude_recent)].iter().enumerate() {
        let m = metres(&poses[i], p);
        if m <= radius && best.is_none_or(|(_, b)| m < b) {
            best = Some((j, m));
        }
    }
    best
}

/// The pose of the frame stored under `id`.
pub fn pose_of(poses: &[Pose], id: u32) -> Option<&Pose> {
    poses.iter().find(|p| p.frame == id)
}
