//! Point-cloud files: every format round-trips, every malformed file gives an
//! error naming the file and the place, never a panic.

use std::path::{Path, PathBuf};

use tgv_twin::geometry::{read_cloud, write_cloud, CloudFormat};

fn sample() -> Vec<[f64; 3]> {
    (0..500)
        .map(|i| {
            let t = i as f64 * 0.1;
            [22.285 * t.cos(), -1e-7 * t, 460.0 * (i as f64 / 499.0) + 1.0 / 3.0]
        })
        .collect()
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn every_format_round_trips_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let points = sample();
    for (name, format) in [
        ("a.ply", CloudFormat::PlyBinary),
        ("b.ply", CloudFormat::PlyAscii),
        ("c.xyz", CloudFormat::Xyz),
        ("d.csv", CloudFormat::Csv),
    ] {
        let path = dir.path().join(name);
        write_cloud(&path, &points, format).unwrap();
        assert_eq!(read_cloud(&path).unwrap(), points, "{name}");
    }
}

#[test]
fn reads_float_big_endian_ply_with_extra_properties_and_faces() {
    let dir = tempfile::tempdir().unwrap();
    let mut bytes = b"ply\nformat binary_big_endian 1.0\ncomment scanner\nelement vertex 2\n\
property float x\nproperty uchar intensity\nproperty float y\nproperty float z\n\
element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        .to_vec();
    for (x, i, y, z) in [(1.5f32, 7u8, 2.0f32, 3.0f32), (-4.0, 9, 5.25, 6.0)] {
        bytes.extend(x.to_be_bytes());
        bytes.push(i);
        bytes.extend(y.to_be_bytes());
        bytes.extend(z.to_be_bytes());
    }
    bytes.push(3);
    for i in [0i32, 1, 1] {
        bytes.extend(i.to_be_bytes());
    }
    let path = write(dir.path(), "scan.ply", &bytes);
    assert_eq!(read_cloud(&path).unwrap(), vec![[1.5, 2.0, 3.0], [-4.0, 5.25, 6.0]]);
}

#[test]
fn csv_header_may_name_columns_in_any_order_or_be_absent() {
    let dir = tempfile::tempdir().unwrap();
    let with = write(dir.path(), "a.csv", b"id,Z,x,y\n0,3,1,2\n1,6,4,5\n");
    assert_eq!(read_cloud(&with).unwrap(), vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    let without = write(dir.path(), "b.csv", b"1,2,3\n4,5,6\n");
    assert_eq!(read_cloud(&without).unwrap(), vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    let xyz = write(dir.path(), "c.xyz", b"# comment\n1 2 3 0.5\n\n4\t5 6 0.7\n");
    assert_eq!(read_cloud(&xyz).unwrap(), vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
}

/// Each malformed file, and words its error must contain.
fn malformed_cases() -> Vec<(&'static str, Vec<u8>, &'static [&'static str])> {
    let header = |format: &str, count: usize| {
        format!("ply\nformat {format} 1.0\nelement vertex {count}\nproperty double x\nproperty double y\nproperty double z\nend_header\n")
            .into_bytes()
    };
    let binary = |count: usize, rows: usize| {
        let mut b = header("binary_little_endian", count);
        for i in 0..rows * 3 {
            b.extend((i as f64).to_le_bytes());
        }
        b
    };
    let mut nan_row = header("binary_little_endian", 1);
    for v in [1.0, f64::NAN, 2.0] {
        nan_row.extend(v.to_le_bytes());
    }
    let mut half_row = binary(2, 1);
    half_row.extend(1.0f64.to_le_bytes());
    vec![
        ("empty.xyz", vec![], &["no points"]),
        ("comments.xyz", b"# nothing\n\n".to_vec(), &["no points"]),
        ("text.xyz", b"1 2 3\n4 five 6\n".to_vec(), &["line 2", "'five' is not a number"]),
        ("nan.xyz", b"1 2 3\n4 NaN 6\n".to_vec(), &["line 2", "y is NaN"]),
        ("inf.csv", b"x,y,z\n1,2,inf\n".to_vec(), &["line 2", "z is inf"]),
        ("huge.xyz", b"1 2 3\n1e30 2 3\n".to_vec(), &["line 2", "is the file in \u{b5}m"]),
        ("two.xyz", b"1 2\n".to_vec(), &["line 1", "2 columns"]),
        ("ragged.xyz", b"1 2 3\n4 5 6 7\n".to_vec(), &["line 2", "4 columns, expected 3"]),
        ("noheader.csv", b"a,b,c\n1,2,3\n".to_vec(), &["line 1", "no 'x' column"]),
        ("binary.xyz", vec![0xff, 0xfe, 0x00, 0x01], &["byte 0", "not UTF-8"]),
        ("short.ply", binary(10, 4), &["byte", "truncated", "vertex 4 of the 10"]),
        ("halfrow.ply", half_row, &["truncated"]),
        ("longer.ply", binary(2, 3), &["24 bytes follow the 2 vertices"]),
        ("nanrow.ply", nan_row, &["vertex 0", "y is NaN"]),
        ("noend.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n".to_vec(), &["no end_header"]),
        ("notply.ply", b"solid x\n".to_vec(), &["line 1", "not a PLY file"]),
        ("noformat.ply", b"ply\nelement vertex 0\nend_header\n".to_vec(), &["no format line"]),
        (
            "noz.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n"
                .to_vec(),
            &["no 'z' property"],
        ),
        (
            "badtype.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n".to_vec(),
            &["line 4", "unknown PLY property type 'quad'"],
        ),
        (
            "asciishort.ply",
            [header("ascii", 3), b"1 2 3\n".to_vec()].concat(),
            &["ends at vertex 1 of the 3"],
        ),
        (
            "asciilong.ply",
            [header("ascii", 1), b"1 2 3\n4 5 6\n".to_vec()].concat(),
            &["line 9", "continues after the 1 vertices"],
        ),
        (
            "asciicols.ply",
            [header("ascii", 1), b"1 2\n".to_vec()].concat(),
            &["line 8", "2 values, expected 3"],
        ),
        (
            "badcount.ply",
            b"ply\nformat ascii 1.0\nelement vertex -3\nend_header\n".to_vec(),
            &["line 3", "not a whole number"],
        ),
        ("cloud.las", b"1 2 3\n".to_vec(), &["unknown point-cloud extension"]),
    ]
}

#[test]
fn malformed_files_give_errors_naming_file_and_place() {
    let dir = tempfile::tempdir().unwrap();
    for (name, bytes, words) in malformed_cases() {
        let path = write(dir.path(), name, &bytes);
        let err = read_cloud(&path).expect_err(name).to_string();
        assert!(err.contains(name), "{name}: error does not name the file: {err}");
        for w in words {
            assert!(err.contains(w), "{name}: expected '{w}' in: {err}");
        }
    }
}

#[test]
fn a_missing_file_is_an_io_error_naming_it() {
    let err = read_cloud(Path::new("/nonexistent/cloud.ply")).unwrap_err().to_string();
    assert!(err.contains("/nonexistent/cloud.ply"), "{err}");
}

/// An STL mesh (a meshed scan) reads as a cloud of its distinct vertices,
/// binary or ASCII; a file that is neither is refused, named.
#[test]
fn stl_meshes_read_as_their_vertices() {
    let dir = tempfile::tempdir().unwrap();
    let profile = tgv_twin::geometry::TgvProfile::new(Default::default()).unwrap();
    let mesh = tgv_twin::geometry::template_mesh(&profile, 64, 8);
    let stl = dir.path().join("via.stl");
    mesh.write(&stl).unwrap();
    let points = tgv_twin::geometry::read_cloud(&stl).unwrap();
    assert_eq!(points.len(), mesh.vertices.len(), "each shared corner once");
    let ascii = dir.path().join("tri.stl");
    std::fs::write(
        &ascii,
        "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid t\n",
    )
    .unwrap();
    assert_eq!(
        tgv_twin::geometry::read_cloud(&ascii).unwrap(),
        vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    );
    let junk = dir.path().join("junk.stl");
    std::fs::write(&junk, "not a mesh").unwrap();
    let err = tgv_twin::geometry::read_cloud(&junk).unwrap_err().to_string();
    assert!(err.contains("junk.stl") && err.contains("not an STL mesh"), "{err}");
}

#[test]
fn ply_normals_are_read_when_all_three_are_there() {
    use tgv_twin::geometry::read_cloud_with_normals;
    let dir = tempfile::tempdir().unwrap();
    let ascii =
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n\
property float nx\nproperty float ny\nproperty float nz\nend_header\n1 2 3 0 0 1\n4 5 6 1 0 0\n";
    let cloud = read_cloud_with_normals(&write(dir.path(), "n.ply", ascii)).unwrap();
    assert_eq!(cloud.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert_eq!(cloud.normals, Some(vec![[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]));

    // Binary, big-endian, the normals before the position and an extra property between.
    let mut binary = b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty double nx\nproperty double ny\n\
property double nz\nproperty uchar red\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
        .to_vec();
    for v in [0.6f64, 0.8, 0.0] {
        binary.extend(v.to_be_bytes());
    }
    binary.push(255);
    for v in [7.0f64, 8.0, 9.0] {
        binary.extend(v.to_be_bytes());
    }
    let cloud = read_cloud_with_normals(&write(dir.path(), "b.ply", &binary)).unwrap();
    assert_eq!(cloud.points, vec![[7.0, 8.0, 9.0]]);
    assert_eq!(cloud.normals, Some(vec![[0.6, 0.8, 0.0]]));

    // Only two of the three: no normals. A NaN normal: an error naming it.
    let partial =
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
property float nx\nproperty float ny\nend_header\n1 2 3 0 1\n";
    assert_eq!(read_cloud_with_normals(&write(dir.path(), "p.ply", partial)).unwrap().normals, None);
    let nan =
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
property float nx\nproperty float ny\nproperty float nz\nend_header\n1 2 3 0 nan 0\n";
    let err = read_cloud_with_normals(&write(dir.path(), "nan.ply", nan)).unwrap_err().to_string();
    assert!(err.contains("nan.ply") && err.contains("ny is NaN"), "{err}");
}

/// Writes `points` (metres) as one E57 scan with the e57 crate's writer.
fn write_e57(path: &Path, points: &[[f64; 3]]) {
    use e57::{E57Writer, Record, RecordValue};
    let mut writer = E57Writer::from_file(path, "tgv-twin-test").unwrap();
    let prototype = vec![Record::CARTESIAN_X_F64, Record::CARTESIAN_Y_F64, Record::CARTESIAN_Z_F64];
    let mut scan = writer.add_pointcloud("scan-1", prototype).unwrap();
    for p in points {
        scan.add_point(p.iter().map(|&c| RecordValue::Double(c)).collect()).unwrap();
    }
    scan.finalize().unwrap();
    writer.finalize().unwrap();
}

#[test]
fn e57_scans_read_in_micrometres() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scan.e57");
    let metres: Vec<[f64; 3]> = sample().iter().map(|p| p.map(|c| c * 1e-6)).collect();
    write_e57(&path, &metres);
    let got = read_cloud(&path).unwrap();
    assert_eq!(got.len(), metres.len());
    for (g, want) in got.iter().zip(sample()) {
        for a in 0..3 {
            assert!((g[a] - want[a]).abs() < 1e-9 * want[a].abs().max(1.0), "{g:?} vs {want:?}");
        }
    }
    let junk = write(dir.path(), "junk.e57", b"not an e57 file at all");
    let err = read_cloud(&junk).unwrap_err().to_string();
    assert!(err.contains("junk.e57") && err.contains("not a readable E57 file"), "{err}");
}
