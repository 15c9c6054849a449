//! STL meshes read as point clouds: their distinct vertices (a scanner's
//! software often exports a meshed scan). Binary and ASCII STL.

use std::collections::HashSet;
use std::path::Path;

use super::cloud_error::{check_point, CloudIoError};

/// The distinct vertices of the STL mesh in `bytes`, in first-seen order.
pub fn stl_vertices(path: &Path, bytes: &[u8]) -> Result<Vec<[f64; 3]>, CloudIoError> {
    let binary_count = bytes.get(80..84).map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")) as usize);
    let corners = match binary_count {
        Some(n) if bytes.len() == 84 + 50 * n => binary(path, bytes, n)?,
        _ if bytes.trim_ascii_start().starts_with(b"solid") => ascii(path, bytes)?,
        _ => {
            return Err(CloudIoError::File {
                path: path.to_owned(),
                message: "not an STL mesh: neither binary (84 + 50 × triangles bytes) nor ASCII (`solid …`)"
                    .into(),
            })
        }
    };
    let mut seen = HashSet::with_capacity(corners.len() / 2);
    Ok(corners.into_iter().filter(|p| seen.insert(p.map(f64::to_bits))).collect())
}

fn binary(path: &Path, bytes: &[u8], triangles: usize) -> Result<Vec<[f64; 3]>, CloudIoError> {
    let mut out = Vec::with_capacity(3 * triangles);
    for t in 0..triangles {
        let record = &bytes[84 + 50 * t..84 + 50 * (t + 1)];
        for corner in 0..3 {
            let at = 12 + 12 * corner;
            let p = [0, 1, 2].map(|a| {
                let k = at + 4 * a;
                f32::from_le_bytes(record[k..k + 4].try_into().expect("4 bytes")) as f64
            });
            let offset = 84 + 50 * t + at;
            out.push(check_point(p, |m| CloudIoError::Byte {
                path: path.to_owned(),
                offset,
                message: format!("triangle {t}: {m}"),
            })?);
        }
    }
    Ok(out)
}

fn ascii(path: &Path, bytes: &[u8]) -> Result<Vec<[f64; 3]>, CloudIoError> {
    let text = std::str::from_utf8(bytes).map_err(|e| CloudIoError::File {
        path: path.to_owned(),
        message: format!("ASCII STL that is not text: {e}"),
    })?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        if words.next() != Some("vertex") {
            continue;
        }
        let bad = |message: String| CloudIoError::Line { path: path.to_owned(), line: i + 1, message };
        let values: Vec<f64> = words
            .map(|w| w.parse::<f64>().map_err(|_| bad(format!("'{w}' is not a number"))))
            .collect::<Result<_, _>>()?;
        let [x, y, z] = values[..] else {
            return Err(bad(format!("a vertex needs 3 coordinates, got {}", values.len())));
        };
        out.push(check_point([x, y, z], bad)?);
    }
    Ok(out)
}
