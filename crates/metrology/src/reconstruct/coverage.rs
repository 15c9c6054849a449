//! Where the cloud has data: the share of the via's height with points, the
//! largest gaps along the axis and around it, and the checks that refuse a
//! cloud whose numbers would otherwise be silently wrong (a gap the Z-lock
//! took for an end, points that belong to another via).

use serde::Serialize;

use super::axis::Cylindrical;
use super::profile_fit::{ZLock, BRIDGED_GAP_SHARE, MAX_BRIDGED_GAP};
use super::ReconstructError;

/// Bins of the height histogram, µm.
const HEIGHT_BIN: f64 = 0.5;
/// A run of empty height bins longer than this is a gap, not the spacing of
/// a layered scan (the Z-lock bridges 15 µm between layers).
pub const HEIGHT_GAP_FLAG: f64 = 3.0;
/// An angular gap wider than this is flagged.
pub const ANGLE_GAP_FLAG: f64 = 30.0;
/// Share of the inliers beyond the Z-lock's ends that means the lock stopped
/// at a gap, not at the via's end.
const BEYOND_LIMIT: f64 = 0.02;

/// A range along the axis without points, µm above the bottom end.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct HeightGap {
    pub from: f64,
    pub to: f64,
}

impl HeightGap {
    pub fn length(&self) -> f64 {
        self.to - self.from
    }
}

/// Where the data are, between the Z-locked ends.
#[derive(Debug, Clone, Serialize)]
pub struct Coverage {
    /// Share of the height (in 0.5 µm bins) that holds points.
    pub height_share: f64,
    /// The longest run along the axis without points (None: none over 0.5 µm).
    pub largest_height_gap: Option<HeightGap>,
    /// The widest sector around the axis without points, degrees, and where it starts.
    pub largest_angle_gap_deg: f64,
    pub angle_gap_from_deg: f64,
}

/// The longest run of empty bins in `counts`, as (first bin, bins).
fn longest_empty_run(counts: &[usize]) -> (usize, usize) {
    let (mut best, mut start) = ((0, 0), None);
    for (k, &c) in counts.iter().chain(std::iter::once(&1)).enumerate() {
        match (c == 0, start) {
            (true, None) => start = Some(k),
            (false, Some(s)) => {
                if k - s > best.1 {
                    best = (s, k - s);
                }
                start = None;
            }
            _ => {}
        }
    }
    best
}

/// The coverage of the inliers `points` (via frame) between the locked ends.
pub fn measure(points: &[Cylindrical], angles_deg: &[f64], lock: &ZLock) -> Coverage {
    let bins = ((lock.height / HEIGHT_BIN).ceil() as usize).max(1);
    let mut counts = vec![0usize; bins];
    for p in points {
        let z = p.h - lock.z_min;
        if (0.0..=lock.height).contains(&z) {
            counts[((z / HEIGHT_BIN) as usize).min(bins - 1)] += 1;
        }
    }
    let filled = counts.iter().filter(|&&c| c > 0).count();
    let (start, len) = longest_empty_run(&counts);
    let largest_height_gap = (len > 1).then(|| HeightGap {
        from: start as f64 * HEIGHT_BIN,
        to: ((start + len) as f64 * HEIGHT_BIN).min(lock.height),
    });
    let mut around = vec![0usize; 360];
    for a in angles_deg {
        around[(a.rem_euclid(360.0) as usize).min(359)] += 1;
    }
    // A sector may wrap through 0°: look at two turns.
    let twice: Vec<usize> = around.iter().chain(&around).copied().collect();
    let (from, width) = longest_empty_run(&twice);
    Coverage {
        height_share: filled as f64 / bins as f64,
        largest_height_gap,
        largest_angle_gap_deg: width.min(360) as f64,
        angle_gap_from_deg: (from % 360) as f64,
    }
}

/// Refuses a lock that stopped at a coverage gap: when more than 2 % of the
/// inliers lie beyond its ends, the scans of the two sides do not meet (or
/// the cloud holds more than the via), and the height, the end diameters and
/// the volume would all be wrong.
pub fn check_lock(points: &[Cylindrical], lock: &ZLock, sigma: f64) -> Result<(), ReconstructError> {
    let margin = 4.0 * sigma + 1.0;
    let beyond: Vec<f64> =
        points.iter().map(|p| p.h).filter(|h| *h < lock.z_min - margin || *h > lock.z_max + margin).collect();
    let share = beyond.len() as f64 / points.len() as f64;
    if share <= BEYOND_LIMIT {
        return Ok(());
    }
    let above = beyond.iter().filter(|h| **h > lock.z_max).count();
    let (side, edge) = if 2 * above >= beyond.len() { ("above", lock.z_max) } else { ("below", lock.z_min) };
    let nearest = beyond.iter().map(|h| (h - edge).abs()).fold(f64::INFINITY, f64::min);
    Err(ReconstructError::CoverageGap(format!(
        "the points stop at h = {edge:.1} µm and {:.1} % of them ({} of {}) lie {side} a gap of {nearest:.1} µm \
         without points: the scans of the two sides do not meet. tgv-twin bridges gaps up to {:.0} % of the \
         cloud's extent (at most {MAX_BRIDGED_GAP:.0} µm), not this one: rescan it, or crop the cloud to one side",
        100.0 * share,
        beyond.len(),
        points.len(),
        100.0 * BRIDGED_GAP_SHARE,
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lock(h: f64) -> ZLock {
        ZLock::new(0.0, h)
    }

    #[test]
    fn a_gap_along_the_axis_and_a_sector_are_found() {
        let points: Vec<Cylindrical> = (0..4600)
            .map(|i| i as f64 * 0.1)
            .filter(|h| !(200.0..210.0).contains(h))
            .map(|h| Cylindrical { h, rho: 20.0 })
            .collect();
        let angles: Vec<f64> =
            (0..3600).map(|i| i as f64 * 0.1).filter(|a| !(350.0..360.0).contains(a) && *a >= 20.0).collect();
        let c = measure(&points, &angles, &lock(460.0));
        let gap = c.largest_height_gap.unwrap();
        assert!((gap.from - 200.0).abs() < 0.6 && (gap.to - 210.0).abs() < 0.6, "{gap:?}");
        assert!(
            (c.largest_angle_gap_deg - 30.0).abs() < 1.5 && (c.angle_gap_from_deg - 350.0).abs() < 1.5,
            "{c:?}"
        );
        assert!(c.height_share < 0.98 && c.height_share > 0.97);
    }

    #[test]
    fn a_lock_that_stopped_at_a_gap_is_refused() {
        let points: Vec<Cylindrical> = (0..4600)
            .map(|i| i as f64 * 0.1)
            .filter(|h| !(215.0..245.0).contains(h))
            .map(|h| Cylindrical { h, rho: 20.0 })
            .collect();
        let err = check_lock(&points, &lock(215.0), 0.0).unwrap_err().to_string();
        assert!(err.contains("above a gap of 30.0 µm"), "{err}");
        check_lock(&points.iter().filter(|p| p.h < 215.0).copied().collect::<Vec<_>>(), &lock(215.0), 0.0)
            .unwrap();
    }
}
