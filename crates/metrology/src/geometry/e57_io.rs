//! E57 (ASTM E2807), the laser scanners' exchange format, as a cloud: every
//! scan's valid Cartesian points with its pose applied (spherical ones
//! converted), all scans together. E57 stores metres; points come back in µm.

use std::path::Path;

use super::cloud_error::{check_point, CloudIoError};

/// µm per metre, E57's unit.
const UM_PER_M: f64 = 1e6;

/// The points of every scan in the E57 file at `path`, in µm.
pub fn e57_points(path: &Path) -> Result<Vec<[f64; 3]>, CloudIoError> {
    let fail = |e: e57::Error| CloudIoError::file(path, format!("not a readable E57 file: {e}"));
    let mut file = e57::E57Reader::from_file(path).map_err(fail)?;
    let mut points = Vec::new();
    let mut skipped = 0usize;
    for scan in file.pointclouds() {
        for point in file.pointcloud_simple(&scan).map_err(fail)? {
            match point.map_err(fail)?.cartesian {
                e57::CartesianCoordinate::Valid { x, y, z } => {
                    let p = [x * UM_PER_M, y * UM_PER_M, z * UM_PER_M];
                    let index = points.len();
                    points.push(check_point(p, |m| CloudIoError::file(path, format!("point {index}: {m}")))?);
                }
                // Directions without a range, and invalid returns, are no surface points.
                _ => skipped += 1,
            }
        }
    }
    if skipped > 0 {
        tracing::warn!(
            "{}: {skipped} points without valid Cartesian coordinates were left out",
            path.display()
        );
    }
    Ok(points)
}
