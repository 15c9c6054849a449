//! Polygon meshes of vias: building a closed tube from rings of vertices,
//! enclosed volume, and export as OBJ (polygons kept), PLY and STL (triangulated).
//! Coordinates are µm in every format.

use std::io::{self, Write};
use std::path::Path;

use crate::io_util::write_atomically;

/// A mesh whose faces are triangles and quads, counter-clockwise seen from
/// outside, so normals point out of the enclosed solid.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f64; 3]>,
    pub faces: Vec<Face>,
}

/// A triangle or a quad: vertex ids, held inline (Model 1's meshes have
/// half a million faces, which one allocation each would slow down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Face {
    ids: [u32; 4],
    len: u8,
}

impl Face {
    pub fn triangle(ids: [u32; 3]) -> Self {
        Self { ids: [ids[0], ids[1], ids[2], 0], len: 3 }
    }

    pub fn quad(ids: [u32; 4]) -> Self {
        Self { ids, len: 4 }
    }
}

impl std::ops::Deref for Face {
    type Target = [u32];

    fn deref(&self) -> &[u32] {
        &self.ids[..self.len as usize]
    }
}

impl std::ops::DerefMut for Face {
    fn deref_mut(&mut self) -> &mut [u32] {
        &mut self.ids[..self.len as usize]
    }
}

/// A via mesh's radii at its top opening and at its waist, µm: the measured
/// diameters of an array are scaled against these.
#[derive(Debug, Clone, Copy)]
pub struct ViaRadii {
    pub top: f64,
    pub waist: f64,
}

impl Mesh {
    /// A closed tube through `rings` (bottom to top, each counter-clockwise seen
    /// from +z, all of the same length): quads between neighbouring rings, and a
    /// triangle fan to one centre vertex per cap.
    pub fn capped_tube(rings: &[Vec<[f64; 3]>]) -> Self {
        let around = rings[0].len();
        let mut vertices: Vec<[f64; 3]> = rings.iter().flatten().copied().collect();
        let index = |ring: usize, j: usize| (ring * around + j % around) as u32;
        let mut faces = Vec::with_capacity((rings.len() - 1) * around + 2 * around);
        for k in 0..rings.len() - 1 {
            for j in 0..around {
                faces.push(Face::quad([index(k, j), index(k, j + 1), index(k + 1, j + 1), index(k + 1, j)]));
            }
        }
        let centre = |ring: &[[f64; 3]]| {
            let mut c = [0.0; 3];
            for p in ring {
                for i in 0..3 {
                    c[i] += p[i] / ring.len() as f64;
                }
            }
            c
        };
        let bottom = vertices.len() as u32;
        vertices.push(centre(&rings[0]));
        let top = vertices.len() as u32;
        vertices.push(centre(&rings[rings.len() - 1]));
        let last = rings.len() - 1;
        for j in 0..around {
            faces.push(Face::triangle([bottom, index(0, j + 1), index(0, j)]));
        }
        for j in 0..around {
            faces.push(Face::triangle([top, index(last, j), index(last, j + 1)]));
        }
        Self { vertices, faces }
    }

    /// Fan triangulation of every face.
    pub fn triangles(&self) -> impl Iterator<Item = [u32; 3]> + '_ {
        self.faces.iter().flat_map(|f| (1..f.len() - 1).map(move |i| [f[0], f[i], f[i + 1]]))
    }

    /// The enclosed volume in µm³ by the divergence theorem. Coordinates are
    /// taken relative to the centroid first: a via far from the origin would
    /// otherwise lose digits to cancellation.
    pub fn volume(&self) -> f64 {
        let n = self.vertices.len() as f64;
        let mut c = [0.0; 3];
        for v in &self.vertices {
            for i in 0..3 {
                c[i] += v[i] / n;
            }
        }
        let rel = |i: u32| {
            let v = self.vertices[i as usize];
            [v[0] - c[0], v[1] - c[1], v[2] - c[2]]
        };
        self.triangles()
            .map(|[a, b, d]| {
                let (a, b, d) = (rel(a), rel(b), rel(d));
                a[0] * (b[1] * d[2] - b[2] * d[1]) - a[1] * (b[0] * d[2] - b[2] * d[0])
                    + a[2] * (b[0] * d[1] - b[1] * d[0])
            })
            .sum::<f64>()
            / 6.0
    }

    /// The radii of an OBJ via mesh's top opening (its widest point in the
    /// top plane) and of its waist (its narrowest ring): the twin's meshes
    /// have the via's axis on z, as written here.
    pub fn obj_via_radii(path: &Path) -> io::Result<ViaRadii> {
        let text = std::fs::read_to_string(path)?;
        let vertices: Vec<[f64; 3]> = text
            .lines()
            .filter_map(|l| l.strip_prefix("v "))
            .filter_map(|l| {
                let v: Vec<f64> = l.split_whitespace().filter_map(|x| x.parse().ok()).collect();
                (v.len() >= 3).then(|| [v[0], v[1], v[2]])
            })
            .collect();
        let top = vertices.iter().map(|v| v[2]).fold(f64::NEG_INFINITY, f64::max);
        let radius = |v: &[f64; 3]| v[0].hypot(v[1]);
        let top_radius = vertices.iter().filter(|v| v[2] >= top - 1e-6).map(radius).fold(0.0, f64::max);
        // The cap centres sit on the axis; every other vertex is on the wall.
        let waist =
            vertices.iter().map(radius).filter(|&r| r > 1e-6 * top_radius).fold(f64::INFINITY, f64::min);
        if !(top_radius > 0.0 && waist.is_finite()) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("{}: no via mesh (no top ring)", path.display()),
            ));
        }
        Ok(ViaRadii { top: top_radius, waist })
    }

    /// Writes the mesh in the format of the path's extension: `.obj`, `.ply`, `.stl`.
    pub fn write(&self, path: &Path) -> io::Result<()> {
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("obj") => write_atomically(path, |out| self.write_obj(out)),
            Some("ply") => write_atomically(path, |out| self.write_ply(out)),
            Some("stl") => write_atomically(path, |out| self.write_stl(out)),
            _ => Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("{}: unknown mesh extension: expected .obj, .ply or .stl", path.display()),
            )),
        }
    }

    fn write_obj(&self, out: &mut impl Write) -> io::Result<()> {
        writeln!(out, "# tgv-twin mesh, units: micrometres")?;
        for [x, y, z] in &self.vertices {
            writeln!(out, "v {x} {y} {z}")?;
        }
        for f in &self.faces {
            write!(out, "f")?;
            for i in f.iter() {
                write!(out, " {}", i + 1)?;
            }
            writeln!(out)?;
        }
        Ok(())
    }

    fn write_ply(&self, out: &mut impl Write) -> io::Result<()> {
        let triangles: Vec<[u32; 3]> = self.triangles().collect();
        write!(
            out,
            "ply\nformat binary_little_endian 1.0\ncomment tgv-twin mesh, units: micrometres\n\
             element vertex {}\nproperty double x\nproperty double y\nproperty double z\n\
             element face {}\nproperty list uchar uint vertex_indices\nend_header\n",
            self.vertices.len(),
            triangles.len()
        )?;
        // Encoded into one buffer and written at once: a write call per
        // value (millions for Model 1) costs more than the encoding.
        let mut body = Vec::with_capacity(24 * self.vertices.len() + 13 * triangles.len());
        for v in &self.vertices {
            v.iter().for_each(|c| body.extend_from_slice(&c.to_le_bytes()));
        }
        for t in &triangles {
            body.push(3);
            t.iter().for_each(|i| body.extend_from_slice(&i.to_le_bytes()));
        }
        out.write_all(&body)
    }

    fn write_stl(&self, out: &mut impl Write) -> io::Result<()> {
        let triangles: Vec<[u32; 3]> = self.triangles().collect();
        let mut header = [0u8; 80];
        let title = b"tgv-twin mesh, units: micrometres";
        header[..title.len()].copy_from_slice(title);
        out.write_all(&header)?;
        out.write_all(&(triangles.len() as u32).to_le_bytes())?;
        for t in &triangles {
            let [a, b, c] = t.map(|i| self.vertices[i as usize]);
            let (u, v) = ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
            let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(f64::MIN_POSITIVE);
            for x in n.iter().map(|x| x / len).chain(a).chain(b).chain(c) {
                out.write_all(&(x as f32).to_le_bytes())?;
            }
            out.write_all(&[0, 0])?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cylinder(r: f64, h: f64, around: usize, rings: usize, shift: [f64; 3]) -> Mesh {
        let rings: Vec<Vec<[f64; 3]>> = (0..rings)
            .map(|k| {
                let z = h * k as f64 / (rings - 1) as f64;
                (0..around)
                    .map(|j| {
                        let t = std::f64::consts::TAU * j as f64 / around as f64;
                        [r * t.cos() + shift[0], r * t.sin() + shift[1], z + shift[2]]
                    })
                    .collect()
            })
            .collect();
        Mesh::capped_tube(&rings)
    }

    #[test]
    fn tube_counts_and_volume_of_a_prism() {
        let m = cylinder(10.0, 100.0, 64, 46, [0.0; 3]);
        assert_eq!(m.vertices.len(), 2946);
        assert_eq!(m.faces.len(), 3008);
        // A regular 64-gon prism: area n/2 r² sin(2π/n).
        let n = 64.0;
        let exact = n / 2.0 * 100.0 * (std::f64::consts::TAU / n).sin() * 100.0;
        assert!((m.volume() - exact).abs() / exact < 1e-12);
    }

    #[test]
    fn volume_survives_a_far_offset() {
        let near = cylinder(10.0, 100.0, 64, 46, [0.0; 3]).volume();
        let far = cylinder(10.0, 100.0, 64, 46, [5e6, -3e6, 2e6]).volume();
        assert!((near - far).abs() / near < 1e-9, "{near} vs {far}");
    }
}
