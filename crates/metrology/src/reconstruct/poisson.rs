//! The Poisson machinery of Model 1 on a dense node grid: normals splatted
//! into a vector field, ∇²χ = ∇·V solved exactly with Dirichlet boundaries by
//! a 3D discrete sine transform (the via's box is small enough for a dense
//! grid, so no octree is needed), and marching tetrahedra for the surface.

use rustfft::{num_complex::Complex, FftPlanner};

use super::linalg::{self, V3};
use crate::mesh::{Face, Mesh};
use crate::parallel::threads;

/// The grid's scalar fields (the divergence, χ, the trimmed field the surface
/// is cut from). Single precision: χ's level set moves by ~1e-7 of a cell,
/// and the fields are tens of MB, whose memory traffic and first-touch page
/// faults are a large part of Model 1's time.
pub(super) type Field = f32;

/// A dense node grid: `origin` + (i, j, k)·cell, z fastest in memory.
pub(super) struct Grid {
    pub origin: V3,
    pub cell: f64,
    pub n: [usize; 3],
}

impl Grid {
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.n[1] + j) * self.n[2] + k
    }

    pub fn len(&self) -> usize {
        self.n[0] * self.n[1] * self.n[2]
    }

    pub fn node(&self, i: usize, j: usize, k: usize) -> V3 {
        [
            self.origin[0] + i as f64 * self.cell,
            self.origin[1] + j as f64 * self.cell,
            self.origin[2] + k as f64 * self.cell,
        ]
    }

    /// The cell holding `p` and the trilinear weights of its 8 corners.
    fn trilinear(&self, p: V3) -> Option<([usize; 3], [f64; 3])> {
        let mut base = [0; 3];
        let mut frac = [0.0; 3];
        for a in 0..3 {
            let x = (p[a] - self.origin[a]) / self.cell;
            if !(x >= 0.0 && x < (self.n[a] - 1) as f64) {
                return None;
            }
            base[a] = x as usize;
            frac[a] = x - base[a] as f64;
        }
        Some((base, frac))
    }

    /// The 8 corners of the cell at `base`, as (node, its (i, j, k), trilinear weight).
    fn corners(
        &self,
        base: [usize; 3],
        frac: [f64; 3],
    ) -> impl Iterator<Item = (usize, [usize; 3], f64)> + '_ {
        (0..8).map(move |c| {
            let at: [usize; 3] = std::array::from_fn(|a| base[a] + ((c >> a) & 1));
            let w: f64 = (0..3).map(|a| if (c >> a) & 1 == 1 { frac[a] } else { 1.0 - frac[a] }).product();
            (self.index(at[0], at[1], at[2]), at, w)
        })
    }

    pub fn sample(&self, field: &[Field], p: V3) -> Option<f64> {
        let (base, frac) = self.trilinear(p)?;
        Some(self.corners(base, frac).map(|(i, _, w)| w * f64::from(field[i])).sum())
    }
}

/// The divergence of the normals splatted trilinearly onto the grid as a
/// vector field V, by central differences: the Poisson equation's
/// right-hand side. Each point's share of V at a node goes straight to the
/// divergence at that node's neighbours, so V itself is never stored.
pub(super) fn splat_divergence(grid: &Grid, points: &[V3], normals: &[V3]) -> Vec<Field> {
    let strides = [grid.n[1] * grid.n[2], grid.n[2], 1];
    let mut divergence = vec![0.0; grid.len()];
    let h2 = 2.0 * grid.cell;
    for (p, n) in points.iter().zip(normals) {
        let Some((base, frac)) = grid.trilinear(*p) else { continue };
        for (node, at, w) in grid.corners(base, frac) {
            for a in 0..3 {
                // (V_a(m + 1) − V_a(m − 1))/2h at the interior nodes m =
                // node ∓ 1 along a.
                let v = (w * n[a] / h2) as Field;
                if at[a] >= 2 {
                    divergence[node - strides[a]] += v;
                }
                if at[a] + 2 < grid.n[a] {
                    divergence[node + strides[a]] -= v;
                }
            }
        }
    }
    divergence
}

/// The least node count ≥ `n` whose DST runs on an FFT of 2, 3 and 5 only:
/// n − 2 interior nodes take an FFT of 2(n − 1), and a large prime factor
/// there costs several times the time (568 = 8 · 71 did, at the paper's via).
pub(super) fn fft_friendly(n: usize) -> usize {
    let smooth = |mut m: usize| {
        for p in [2, 3, 5] {
            while m > 1 && m.is_multiple_of(p) {
                m /= p;
            }
        }
        m == 1
    };
    (n.max(3)..).find(|&m| smooth(m - 1)).expect("5-smooth numbers are unbounded")
}

/// In-place DST-I, X_q = Σ_t x_t sin(π(t+1)(q+1)/(n+1)), of every contiguous
/// line of `n` values in `data`, on all cores.
///
/// Each line's odd extension has a purely imaginary FFT, so one complex FFT
/// of length 2(n+1) carries two lines, one as the real part and one as the
/// imaginary part: the first comes back in the imaginary part, the second in
/// the real part.
fn dst_lines(data: &mut [Field], n: usize) {
    let m = 2 * (n + 1);
    let fft = FftPlanner::<Field>::new().plan_fft_forward(m);
    let lines = data.len() / n;
    let per_thread = lines.div_ceil(threads()).next_multiple_of(2).max(2);
    std::thread::scope(|scope| {
        for part in data.chunks_mut(per_thread * n) {
            let fft = fft.clone();
            scope.spawn(move || {
                let mut buf = vec![Complex::new(0.0, 0.0); m];
                let mut scratch = vec![Complex::new(0.0, 0.0); fft.get_inplace_scratch_len()];
                for pair in part.chunks_mut(2 * n) {
                    let (a, b) = pair.split_at_mut(n);
                    buf[0] = Complex::new(0.0, 0.0);
                    buf[n + 1] = Complex::new(0.0, 0.0);
                    for t in 0..n {
                        let v = Complex::new(a[t], b.get(t).copied().unwrap_or(0.0));
                        buf[t + 1] = v;
                        buf[m - 1 - t] = -v;
                    }
                    fft.process_with_scratch(&mut buf, &mut scratch);
                    for t in 0..n {
                        a[t] = -0.5 * buf[t + 1].im;
                    }
                    for (t, v) in b.iter_mut().enumerate() {
                        *v = 0.5 * buf[t + 1].re;
                    }
                }
            });
        }
    });
}

/// `to` = the transpose of `from`, a `rows` × `cols` matrix, in tiles that
/// stay in cache, on all cores.
fn transpose(from: &[Field], to: &mut [Field], rows: usize, cols: usize) {
    const TILE: usize = 32;
    let per_thread = cols.div_ceil(threads()).next_multiple_of(TILE);
    std::thread::scope(|scope| {
        for (part, first_col) in to.chunks_mut(per_thread * rows).zip((0..cols).step_by(per_thread)) {
            scope.spawn(move || {
                let part_cols = part.len() / rows;
                for r0 in (0..rows).step_by(TILE) {
                    for c0 in (0..part_cols).step_by(TILE) {
                        for r in r0..(r0 + TILE).min(rows) {
                            for c in c0..(c0 + TILE).min(part_cols) {
                                part[c * rows + r] = from[r * cols + first_col + c];
                            }
                        }
                    }
                }
            });
        }
    });
}

/// A 3D array `data` (last axis fastest) with its axes rotated (a, b, c) →
/// (c, a, b) (`forward`: the middle axis becomes the fastest) or (a, b, c) →
/// (b, c, a) (back: the slowest becomes the fastest), by way of `spare`, a
/// buffer of the same size that the two swap. Returns the new shape.
fn rotate(data: &mut Vec<Field>, spare: &mut Vec<Field>, [a, b, c]: [usize; 3], forward: bool) -> [usize; 3] {
    let shape = if forward {
        transpose(data, spare, a * b, c);
        [c, a, b]
    } else {
        transpose(data, spare, a, b * c);
        [b, c, a]
    };
    std::mem::swap(data, spare);
    shape
}

/// Solves ∇²χ = rhs on the interior nodes with χ = 0 on the boundary.
///
/// χ's 3D DST-I is that of rhs over the 7-point Laplacian's eigenvalues, and
/// the inverse DST-I is the DST-I again, scaled. Each pass runs along the
/// fastest axis; the axes turn forward, z → y → x, before the division and
/// back, x → y → z, after it, so the result comes out in the grid's layout.
/// χ is returned in `rhs`'s memory (the grid's arrays are tens of MB, and
/// fresh ones cost their page faults).
pub(super) fn solve_poisson(grid: &Grid, mut rhs: Vec<Field>) -> Vec<Field> {
    let dims = [grid.n[0] - 2, grid.n[1] - 2, grid.n[2] - 2];
    let at = |i: usize, j: usize, k: usize| (i * dims[1] + j) * dims[2] + k;
    let mut inner = vec![0.0; dims[0] * dims[1] * dims[2]];
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            for k in 0..dims[2] {
                inner[at(i, j, k)] = rhs[grid.index(i + 1, j + 1, k + 1)];
            }
        }
    }
    let (mut shape, mut spare) = (dims, vec![0.0; inner.len()]);
    for turn in [true, true, false] {
        dst_lines(&mut inner, shape[2]);
        if turn {
            shape = rotate(&mut inner, &mut spare, shape, true);
        }
    }
    // Now laid out (y, z, x). Eigenvalues of the 7-point Laplacian for sine
    // mode q on n interior nodes; the inverse DST-I scales by 2/(n+1) per axis.
    let h2 = grid.cell * grid.cell;
    let eig = |n: usize| -> Vec<f64> {
        (0..n)
            .map(|q| {
                -4.0 / h2 * (std::f64::consts::PI * (q + 1) as f64 / (2.0 * (n + 1) as f64)).sin().powi(2)
            })
            .collect()
    };
    let (ex, ey, ez) = (eig(dims[0]), eig(dims[1]), eig(dims[2]));
    let norm: f64 = dims.iter().map(|&n| 2.0 / (n + 1) as f64).product();
    for (j, plane) in inner.chunks_mut(dims[2] * dims[0]).enumerate() {
        for (k, line) in plane.chunks_mut(dims[0]).enumerate() {
            for (i, v) in line.iter_mut().enumerate() {
                *v = (f64::from(*v) * norm / (ex[i] + ey[j] + ez[k])) as Field;
            }
        }
    }
    for turn in [false, true, true] {
        if turn {
            shape = rotate(&mut inner, &mut spare, shape, false);
        }
        dst_lines(&mut inner, shape[2]);
    }
    rhs.fill(0.0);
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            for k in 0..dims[2] {
                rhs[grid.index(i + 1, j + 1, k + 1)] = inner[at(i, j, k)];
            }
        }
    }
    rhs
}

/// The six Kuhn tetrahedra of a cube, as corner numbers (bit 0: +x, bit 1:
/// +y, bit 2: +z). All share the 0–7 diagonal, so neighbouring cubes split
/// shared faces alike, and each runs 0 → 7 through corners that only add
/// bits: of any two corners of a tetrahedron, one's bits contain the other's.
const TETS: [[usize; 4]; 6] =
    [[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]];

/// No vertex on this edge yet.
const NONE: u32 = u32::MAX;

/// Marching tetrahedra: the closed surface f = 0 around f > 0, triangles
/// facing out.
///
/// Every edge of a tetrahedron runs from a corner to one with more bits, so
/// it is named by its lower node and the bits it adds (1–7). The vertex on
/// it is kept in a table of the two x-layers of nodes the current cubes
/// touch, which rolls on with x: no hashing. Slabs of x run on all cores and
/// are stitched where they meet (`stitch`).
pub(super) fn marching_tetrahedra(grid: &Grid, f: &[Field]) -> Mesh {
    in_slabs(grid, f, threads())
}

/// Marching tetrahedra in `slabs` slabs at once.
fn in_slabs(grid: &Grid, f: &[Field], slabs: usize) -> Mesh {
    let cubes = grid.n[0] - 1;
    let per_thread = cubes.div_ceil(slabs).max(1);
    let slabs: Vec<Slab> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..cubes)
            .step_by(per_thread)
            .map(|x0| scope.spawn(move || march_slab(grid, f, x0..(x0 + per_thread).min(cubes))))
            .collect();
        handles.into_iter().map(|h| h.join().expect("marching tetrahedra panicked")).collect()
    });
    stitch(slabs)
}

/// One slab's piece of the surface, and the vertex tables of the node
/// layers where it begins and ends.
struct Slab {
    mesh: Mesh,
    first: Vec<u32>,
    last: Vec<u32>,
}

/// The surface within the cubes of x-layers `xs`.
fn march_slab(grid: &Grid, f: &[Field], xs: std::ops::Range<usize>) -> Slab {
    let [_, ny, nz] = grid.n;
    let layer = ny * nz * 8;
    let mut edges = [vec![NONE; layer], vec![NONE; layer]];
    let mut mesh = Mesh::default();
    let mut first = Vec::new();
    for i in xs.clone() {
        // The table for layer i + 1 starts empty; layer i keeps what the
        // cubes before it found.
        edges.swap(0, 1);
        edges[1].fill(NONE);
        for j in 0..ny - 1 {
            for k in 0..nz - 1 {
                let ids: [usize; 8] =
                    std::array::from_fn(|c| grid.index(i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)));
                let inside = ids.iter().filter(|&&g| f[g] > 0.0).count();
                if inside == 0 || inside == 8 {
                    continue;
                }
                let corner_f = |c: usize| f64::from(f[ids[c]]);
                // Where f = 0 on the edge a–b, in cell units from the cube's corner 0.
                let crossing = |a: usize, b: usize| -> V3 {
                    let t = corner_f(a) / (corner_f(a) - corner_f(b));
                    linalg::add(corner(a), linalg::scale(linalg::sub(corner(b), corner(a)), t))
                };
                let mut vertex = |a: usize, b: usize| -> u32 {
                    let (lo, hi) = if a & b == a { (a, b) } else { (b, a) };
                    let slot =
                        &mut edges[lo & 1][((j + ((lo >> 1) & 1)) * nz + k + (lo >> 2)) * 8 + (hi ^ lo)];
                    if *slot == NONE {
                        let at = linalg::add(grid.node(i, j, k), linalg::scale(crossing(a, b), grid.cell));
                        mesh.vertices.push(at);
                        *slot = (mesh.vertices.len() - 1) as u32;
                    }
                    *slot
                };
                for tet in TETS {
                    tetrahedron(tet, |c| corner_f(c) > 0.0, &mut vertex, &mut mesh.faces);
                }
            }
        }
        if i == xs.start {
            first = edges[0].clone();
        }
    }
    let [_, last] = edges;
    Slab { mesh, first, last }
}

/// The slabs' pieces as one mesh. An edge within the layer where two slabs
/// meet got a vertex from each: the later slab's is dropped for the
/// earlier's.
fn stitch(slabs: Vec<Slab>) -> Mesh {
    // Sized once: grown slab by slab, these vectors of MB would be copied.
    let mut mesh = Mesh {
        vertices: Vec::with_capacity(slabs.iter().map(|s| s.mesh.vertices.len()).sum()),
        faces: Vec::with_capacity(slabs.iter().map(|s| s.mesh.faces.len()).sum()),
    };
    let mut last = Vec::new();
    for (index, slab) in slabs.into_iter().enumerate() {
        let mut ids = vec![NONE; slab.mesh.vertices.len()];
        if index > 0 {
            for (&earlier, &later) in last.iter().zip(&slab.first) {
                if earlier != NONE && later != NONE {
                    ids[later as usize] = earlier;
                }
            }
        }
        for (id, vertex) in ids.iter_mut().zip(slab.mesh.vertices) {
            if *id == NONE {
                *id = mesh.vertices.len() as u32;
                mesh.vertices.push(vertex);
            }
        }
        mesh.faces.extend(slab.mesh.faces.into_iter().map(|mut face| {
            face.iter_mut().for_each(|v| *v = ids[*v as usize]);
            face
        }));
        last = slab.last.iter().map(|&v| if v == NONE { NONE } else { ids[v as usize] }).collect();
    }
    mesh
}

/// Corner `c` of the unit cube.
fn corner(c: usize) -> V3 {
    [(c & 1) as f64, ((c >> 1) & 1) as f64, (c >> 2) as f64]
}

/// The one triangle or two of one tetrahedron's piece of the surface, as
/// vertex ids from `vertex(a, b)` on the edges from inside corners (`inside`)
/// to outside ones, turned to face the outside.
///
/// Which way a triangle turns is read from the edges' midpoints, not from
/// the vertices: the two make the same turn, but a vertex at a node (f = 0
/// there) makes a triangle of no area, whose turn the vertices cannot tell.
fn tetrahedron(
    tet: [usize; 4],
    inside: impl Fn(usize) -> bool,
    vertex: &mut impl FnMut(usize, usize) -> u32,
    faces: &mut Vec<Face>,
) {
    let (mut ins, mut outs) = ([0; 4], [0; 4]);
    let (mut n_in, mut n_out) = (0, 0);
    for c in tet {
        if inside(c) {
            ins[n_in] = c;
            n_in += 1;
        } else {
            outs[n_out] = c;
            n_out += 1;
        }
    }
    let (ins, outs) = (&ins[..n_in], &outs[..n_out]);
    let mut edges = [(0, 0); 4];
    let count = match (n_in, n_out) {
        (1, 3) => {
            (0..3).for_each(|t| edges[t] = (ins[0], outs[t]));
            3
        }
        (3, 1) => {
            (0..3).for_each(|t| edges[t] = (ins[t], outs[0]));
            3
        }
        (2, 2) => {
            edges = [(ins[0], outs[0]), (ins[0], outs[1]), (ins[1], outs[1]), (ins[1], outs[0])];
            4
        }
        _ => return,
    };
    let centroid = |cs: &[usize]| {
        cs.iter().fold([0.0; 3], |acc, &c| linalg::add(acc, linalg::scale(corner(c), 1.0 / cs.len() as f64)))
    };
    let outward = linalg::sub(centroid(outs), centroid(ins));
    let points = edges.map(|(a, b)| linalg::scale(linalg::add(corner(a), corner(b)), 0.5));
    let mut ids = [0; 4];
    for (id, &(a, b)) in ids.iter_mut().zip(&edges[..count]) {
        *id = vertex(a, b);
    }
    for t in 1..count - 1 {
        let normal = linalg::cross(linalg::sub(points[t], points[0]), linalg::sub(points[t + 1], points[0]));
        faces.push(if linalg::dot(normal, outward) >= 0.0 {
            Face::triangle([ids[0], ids[t], ids[t + 1]])
        } else {
            Face::triangle([ids[0], ids[t + 1], ids[t]])
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: [usize; 3]) -> Grid {
        Grid { origin: [-1.0, -2.0, -3.0], cell: 0.5, n }
    }

    /// χ on the interior, zero on the boundary, deterministic and rough.
    fn field(g: &Grid) -> Vec<Field> {
        let mut chi = vec![0.0; g.len()];
        for i in 1..g.n[0] - 1 {
            for j in 1..g.n[1] - 1 {
                for k in 1..g.n[2] - 1 {
                    chi[g.index(i, j, k)] = ((i * 7 + j * 13 + k * 29) % 17) as Field - 8.0;
                }
            }
        }
        chi
    }

    #[test]
    fn the_solver_inverts_the_seven_point_laplacian() {
        // Odd and even line counts, and a size with a prime factor.
        for n in [[7, 6, 9], [5, 8, 13]] {
            let g = grid(n);
            let chi = field(&g);
            let mut rhs = vec![0.0; g.len()];
            for i in 1..n[0] - 1 {
                for j in 1..n[1] - 1 {
                    for k in 1..n[2] - 1 {
                        let at = |i: usize, j: usize, k: usize| f64::from(chi[g.index(i, j, k)]);
                        let sum = at(i + 1, j, k)
                            + at(i - 1, j, k)
                            + at(i, j + 1, k)
                            + at(i, j - 1, k)
                            + at(i, j, k + 1)
                            + at(i, j, k - 1);
                        rhs[g.index(i, j, k)] = ((sum - 6.0 * at(i, j, k)) / (g.cell * g.cell)) as Field;
                    }
                }
            }
            let solved = solve_poisson(&g, rhs);
            let worst = solved.iter().zip(&chi).map(|(a, b)| (a - b).abs()).fold(0.0, Field::max);
            // Single precision, on values up to 8.
            assert!(worst < 1e-4, "{n:?}: worst {worst}");
        }
    }

    #[test]
    fn fft_friendly_sizes_have_only_small_factors() {
        assert_eq!(fft_friendly(569), 577);
        assert_eq!(fft_friendly(64), 65);
        assert_eq!(fft_friendly(65), 65);
        assert_eq!(fft_friendly(1), 3);
    }

    #[test]
    fn the_divergence_is_that_of_the_splatted_field() {
        let g = grid([6, 6, 6]);
        // One point at a node: V = n there, so ∂V_x/∂x is ±1/2h at its x-neighbours.
        let divergence = splat_divergence(&g, &[g.node(2, 3, 3)], &[[1.0, 0.0, 0.0]]);
        assert!((divergence[g.index(1, 3, 3)] - 1.0).abs() < 1e-6);
        assert!((divergence[g.index(3, 3, 3)] + 1.0).abs() < 1e-6);
        assert_eq!(divergence.iter().filter(|d| d.abs() > 1e-6).count(), 2);
    }

    #[test]
    fn marching_tetrahedra_closes_a_sphere_facing_out() {
        let g = Grid { origin: [-3.0; 3], cell: 0.25, n: [25; 3] };
        let mut f = vec![0.0; g.len()];
        for i in 0..25 {
            for j in 0..25 {
                for k in 0..25 {
                    f[g.index(i, j, k)] = (2.0 - linalg::norm(g.node(i, j, k))) as Field;
                }
            }
        }
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 8.0;
        let whole = in_slabs(&g, &f, 1);
        for slabs in [1, 2, 3, 7] {
            let mesh = in_slabs(&g, &f, slabs);
            // Every edge is shared by exactly two triangles, once each way.
            let mut edges = std::collections::HashMap::new();
            for face in &mesh.faces {
                for t in 0..3 {
                    *edges.entry((face[t], face[(t + 1) % 3])).or_insert(0) += 1;
                }
            }
            let double = edges.values().filter(|&&n| n != 1).count();
            let unpaired = edges.keys().filter(|&&(a, b)| !edges.contains_key(&(b, a))).count();
            assert!(
                double == 0 && unpaired == 0,
                "{slabs} slabs: {double} edges used twice one way, {unpaired} unpaired"
            );
            // The seams drop every vertex a slab before them made.
            assert_eq!(mesh.vertices.len(), whole.vertices.len(), "{slabs} slabs");
            assert_eq!(mesh.faces.len(), whole.faces.len(), "{slabs} slabs");
            let volume = mesh.volume();
            assert!(volume > 0.0 && ((volume - exact) / exact).abs() < 0.01, "{volume} vs {exact}");
        }
    }
}
