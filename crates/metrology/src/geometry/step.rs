//! The via as a CAD solid: a STEP file (ISO 10303-21, AP214) holding one
//! closed B-rep whose wall is the profile's exact NURBS surface of revolution.
//!
//! The wall is the tensor product of the profile (degree 2, v along it) with
//! the rational quadratic circle of nine control points (degree 2, u around),
//! as Piegl & Tiller build surfaces of revolution: no approximation. It is two
//! faces, below and above the waist, where the profile's two segments meet.
//! Two planes close it at z = 0 and z = H. Edges: the bottom, waist and top
//! circles, and the seam, the profile in the xz plane, which each wall face's
//! loop runs up and down. The solid is the via's void, in µm, in the via frame
//! (z along the axis, the bottom end at z = 0); faces are oriented outwards.

use std::fmt::Write as _;
use std::io;
use std::path::Path;

use super::{NurbsCurve, TgvProfile};

/// The circle's control points on the unit square and its weights (√2/2 at
/// the corners), counter-clockwise from +x.
fn circle() -> [([f64; 2], f64); 9] {
    let c = std::f64::consts::FRAC_1_SQRT_2;
    [
        ([1.0, 0.0], 1.0),
        ([1.0, 1.0], c),
        ([0.0, 1.0], 1.0),
        ([-1.0, 1.0], c),
        ([-1.0, 0.0], 1.0),
        ([-1.0, -1.0], c),
        ([0.0, -1.0], 1.0),
        ([1.0, -1.0], c),
        ([1.0, 0.0], 1.0),
    ]
}

/// The DATA section's entities, numbered as they are added.
#[derive(Default)]
struct Entities {
    lines: Vec<String>,
}

impl Entities {
    /// Adds `record` and returns its reference, `#n`.
    fn add(&mut self, record: impl Into<String>) -> String {
        self.lines.push(record.into());
        format!("#{}", self.lines.len())
    }

    fn point(&mut self, p: [f64; 3]) -> String {
        self.add(format!("CARTESIAN_POINT('',({},{},{}))", real(p[0]), real(p[1]), real(p[2])))
    }

    fn direction(&mut self, d: [f64; 3]) -> String {
        self.add(format!("DIRECTION('',({},{},{}))", real(d[0]), real(d[1]), real(d[2])))
    }

    /// A frame at `origin` with z along `axis` and x along +x.
    fn placement(&mut self, origin: [f64; 3], axis: [f64; 3]) -> String {
        let (o, z, x) = (self.point(origin), self.direction(axis), self.direction([1.0, 0.0, 0.0]));
        self.add(format!("AXIS2_PLACEMENT_3D('',{o},{z},{x})"))
    }
}

/// A STEP real: always with a decimal point, round-trip precision.
fn real(x: f64) -> String {
    let s = format!("{x:?}").replace('e', "E");
    let (mantissa, exponent) = s.split_at(s.find('E').unwrap_or(s.len()));
    if mantissa.contains('.') {
        s
    } else {
        format!("{mantissa}.{exponent}")
    }
}

fn list(items: &[String]) -> String {
    format!("({})", items.join(","))
}

/// Knot multiplicities and distinct knots of a clamped knot vector.
fn knot_runs(knots: &[f64]) -> (Vec<String>, Vec<String>) {
    let mut runs: Vec<(f64, usize)> = Vec::new();
    for &k in knots {
        match runs.last_mut() {
            Some((value, count)) if *value == k => *count += 1,
            _ => runs.push((k, 1)),
        }
    }
    (runs.iter().map(|r| r.1.to_string()).collect(), runs.iter().map(|r| real(r.0)).collect())
}

/// The profile's knot spans are each cut into this many: OpenCASCADE's default
/// mass properties (what FreeCAD shows) integrate a rational surface with a
/// fixed Gauss rule, accurate only on short spans (two wall faces: +0.91 %
/// uncut, +0.25 % cut in 3, −0.025 % cut in 12, on the paper's via and an
/// asymmetric one alike). The shape does not change.
const PIECES_PER_SPAN: usize = 12;

/// The profile as the file writes it, below and above the waist: one face
/// each, because the same default rule integrates a face across the waist's
/// double knot badly (+0.26 % on an asymmetric via as one face, whatever the
/// spans; −0.02 % as two). Each half on shorter spans.
fn written_halves(profile: &TgvProfile) -> [NurbsCurve; 2] {
    let curve = profile.curve();
    let (lo, hi) = curve.domain();
    // The template's one interior knot, where its two segments meet at the waist.
    let waist = curve.knots().iter().copied().find(|&k| k > lo && k < hi).expect("the template's waist knot");
    let (below, above) = curve.split(waist);
    [below.subdivided(PIECES_PER_SPAN), above.subdivided(PIECES_PER_SPAN)]
}

/// A wall face's surface: the rational B-spline surface of revolution of `curve`.
fn wall(e: &mut Entities, curve: &NurbsCurve) -> String {
    let circle = circle();
    let mut rows = Vec::new();
    let mut weight_rows = Vec::new();
    for ([cx, cy], wc) in circle {
        let row: Vec<String> =
            curve.control_points().iter().map(|&[r, z]| e.point([r * cx, r * cy, z])).collect();
        rows.push(list(&row));
        weight_rows.push(list(&curve.weights().iter().map(|w| real(wc * w)).collect::<Vec<_>>()));
    }
    let (u_mult, u_knots) = knot_runs(&[0.0, 0.0, 0.0, 0.25, 0.25, 0.5, 0.5, 0.75, 0.75, 1.0, 1.0, 1.0]);
    let (v_mult, v_knots) = knot_runs(curve.knots());
    e.add(format!(
        "(BOUNDED_SURFACE() B_SPLINE_SURFACE(2,{},{},.SURF_OF_REVOLUTION.,.F.,.F.,.F.) \
         B_SPLINE_SURFACE_WITH_KNOTS({},{},{},{},.UNSPECIFIED.) GEOMETRIC_REPRESENTATION_ITEM() \
         RATIONAL_B_SPLINE_SURFACE({}) REPRESENTATION_ITEM('') SURFACE())",
        curve.degree(),
        list(&rows),
        list(&u_mult),
        list(&v_mult),
        list(&u_knots),
        list(&v_knots),
        list(&weight_rows),
    ))
}

/// A seam: `curve` in the xz plane, as a rational B-spline curve.
fn seam(e: &mut Entities, curve: &NurbsCurve) -> String {
    let points: Vec<String> = curve.control_points().iter().map(|&[r, z]| e.point([r, 0.0, z])).collect();
    let (mult, knots) = knot_runs(curve.knots());
    let weights: Vec<String> = curve.weights().iter().map(|&w| real(w)).collect();
    e.add(format!(
        "(BOUNDED_CURVE() B_SPLINE_CURVE({},{},.UNSPECIFIED.,.F.,.F.) B_SPLINE_CURVE_WITH_KNOTS({},{},.UNSPECIFIED.) \
         CURVE() GEOMETRIC_REPRESENTATION_ITEM() RATIONAL_B_SPLINE_CURVE({}) REPRESENTATION_ITEM(''))",
        curve.degree(),
        list(&points),
        list(&mult),
        list(&knots),
        list(&weights),
    ))
}

/// The B-rep's entities: vertices, edges, the four faces, the shell.
fn solid(e: &mut Entities, profile: &TgvProfile) -> String {
    let h = profile.params().height;
    let halves = written_halves(profile);
    // The circles' (r, z): the profile's ends and the waist, where the halves meet.
    let [bottom, waist] =
        [halves[0].control_points()[0], *halves[1].control_points().first().expect("a half")];
    let top = *halves[1].control_points().last().expect("a half");
    let vertex = |e: &mut Entities, [r, z]: [f64; 2]| {
        let point = e.point([r, 0.0, z]);
        e.add(format!("VERTEX_POINT('',{point})"))
    };
    let circle_edge = |e: &mut Entities, [r, z]: [f64; 2], v: &str| {
        let frame = e.placement([0.0, 0.0, z], [0.0, 0.0, 1.0]);
        let circle = e.add(format!("CIRCLE('',{frame},{})", real(r)));
        e.add(format!("EDGE_CURVE('',{v},{v},{circle},.T.)"))
    };
    let vertices = [bottom, waist, top].map(|p| vertex(e, p));
    let circles: Vec<String> =
        [bottom, waist, top].iter().zip(&vertices).map(|(&p, v)| circle_edge(e, p, v)).collect();
    let oriented = |e: &mut Entities, edge: &str, forward: bool| {
        e.add(format!("ORIENTED_EDGE('',*,*,{edge},{})", if forward { ".T." } else { ".F." }))
    };
    let face = |e: &mut Entities, edges: Vec<String>, surface: String| {
        let lp = e.add(format!("EDGE_LOOP('',{})", list(&edges)));
        let bound = e.add(format!("FACE_OUTER_BOUND('',{lp},.T.)"));
        e.add(format!("ADVANCED_FACE('',({bound}),{surface},.T.)"))
    };
    // Each wall face's loop runs counter-clockwise in (u, v): along its lower
    // circle, up its seam, back along its upper circle, down the seam.
    let mut walls = Vec::new();
    for (k, half) in halves.iter().enumerate() {
        let seam_curve = seam(e, half);
        let seam_edge = e.add(format!("EDGE_CURVE('',{},{},{seam_curve},.T.)", vertices[k], vertices[k + 1]));
        let edges = vec![
            oriented(e, &circles[k], true),
            oriented(e, &seam_edge, true),
            oriented(e, &circles[k + 1], false),
            oriented(e, &seam_edge, false),
        ];
        let surface = wall(e, half);
        walls.push(face(e, edges, surface));
    }
    let (bottom_edge, top_edge) = (&circles[0], &circles[2]);
    let bottom_plane = e.placement([0.0, 0.0, 0.0], [0.0, 0.0, -1.0]);
    let bottom_plane = e.add(format!("PLANE('',{bottom_plane})"));
    let bottom_edges = vec![oriented(e, bottom_edge, false)];
    let bottom_face = face(e, bottom_edges, bottom_plane);
    let top_plane = e.placement([0.0, 0.0, h], [0.0, 0.0, 1.0]);
    let top_plane = e.add(format!("PLANE('',{top_plane})"));
    let top_edges = vec![oriented(e, top_edge, true)];
    let top_face = face(e, top_edges, top_plane);
    let shell = e.add(format!("CLOSED_SHELL('',({},{},{bottom_face},{top_face}))", walls[0], walls[1]));
    e.add(format!("MANIFOLD_SOLID_BREP('via',{shell})"))
}

/// The whole STEP file for `profile`, its product named `name`.
pub fn step_text(profile: &TgvProfile, name: &str) -> String {
    let name = name.replace('\'', "");
    let mut e = Entities::default();
    let context = e.add("APPLICATION_CONTEXT('automotive design')");
    e.add(format!(
        "APPLICATION_PROTOCOL_DEFINITION('international standard','automotive_design',2000,{context})"
    ));
    let product_context = e.add(format!("PRODUCT_CONTEXT('',{context},'mechanical')"));
    let product = e.add(format!("PRODUCT('{name}','{name}','',({product_context}))"));
    let formation = e.add(format!("PRODUCT_DEFINITION_FORMATION('','',{product})"));
    let definition_context =
        e.add(format!("PRODUCT_DEFINITION_CONTEXT('part definition',{context},'design')"));
    let definition = e.add(format!("PRODUCT_DEFINITION('design','',{formation},{definition_context})"));
    let shape = e.add(format!("PRODUCT_DEFINITION_SHAPE('','',{definition})"));
    let length = e.add("(LENGTH_UNIT() NAMED_UNIT(*) SI_UNIT(.MICRO.,.METRE.))");
    let angle = e.add("(NAMED_UNIT(*) PLANE_ANGLE_UNIT() SI_UNIT($,.RADIAN.))");
    let solid_angle = e.add("(NAMED_UNIT(*) SI_UNIT($,.STERADIAN.) SOLID_ANGLE_UNIT())");
    let accuracy = e.add(format!(
        "UNCERTAINTY_MEASURE_WITH_UNIT(LENGTH_MEASURE(1.E-06),{length},'distance_accuracy_value','')"
    ));
    let representation_context = e.add(format!(
        "(GEOMETRIC_REPRESENTATION_CONTEXT(3) GLOBAL_UNCERTAINTY_ASSIGNED_CONTEXT(({accuracy})) \
         GLOBAL_UNIT_ASSIGNED_CONTEXT(({length},{angle},{solid_angle})) REPRESENTATION_CONTEXT('',''))"
    ));
    let origin = e.placement([0.0; 3], [0.0, 0.0, 1.0]);
    let brep = solid(&mut e, profile);
    let representation = e.add(format!(
        "ADVANCED_BREP_SHAPE_REPRESENTATION('{name}',({origin},{brep}),{representation_context})"
    ));
    e.add(format!("SHAPE_DEFINITION_REPRESENTATION({shape},{representation})"));

    let mut text = String::new();
    text.push_str("ISO-10303-21;\nHEADER;\n");
    text.push_str(
        "FILE_DESCRIPTION(('through-glass via: NURBS surface of revolution, um, via frame'),'2;1');\n",
    );
    let _ = writeln!(
        text,
        "FILE_NAME('{name}.step','',(''),(''),'tgv-twin','tgv-twin {}','');",
        env!("CARGO_PKG_VERSION")
    );
    text.push_str("FILE_SCHEMA(('AUTOMOTIVE_DESIGN { 1 0 10303 214 1 1 1 1 }'));\nENDSEC;\nDATA;\n");
    for (i, line) in e.lines.iter().enumerate() {
        let _ = writeln!(text, "#{}={line};", i + 1);
    }
    text.push_str("ENDSEC;\nEND-ISO-10303-21;\n");
    text
}

/// Writes `profile` as a STEP solid to `path`, atomically.
pub fn write_step(profile: &TgvProfile, path: &Path, name: &str) -> io::Result<()> {
    let text = step_text(profile, name);
    crate::io_util::write_atomically(path, |w| io::Write::write_all(w, text.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::TgvParams;

    #[test]
    fn the_file_references_only_entities_it_defines() {
        let text = step_text(&TgvProfile::new(TgvParams::default()).unwrap(), "via");
        let defined = text.lines().filter(|l| l.starts_with('#')).count();
        assert!(text.contains("RATIONAL_B_SPLINE_SURFACE") && text.contains("CLOSED_SHELL"));
        for reference in text.split('#').skip(1) {
            let n: usize =
                reference.chars().take_while(char::is_ascii_digit).collect::<String>().parse().unwrap();
            assert!((1..=defined).contains(&n), "#{n} of {defined}");
        }
    }

    #[test]
    fn reals_carry_a_decimal_point() {
        assert_eq!(real(1.0), "1.0");
        assert_eq!(real(460.0), "460.0");
        assert_eq!(real(0.25), "0.25");
        assert_eq!(real(1e-20), "1.E-20");
        assert_eq!(real(-2.5e-7), "-2.5E-7");
    }
}
