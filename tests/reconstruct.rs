//! Reconstruction accuracy on clouds from the synthesizer, against the
//! analytic template, for the noise-free default and the hard case.

use tgv_twin::geometry::{synthesize, SynthOptions, TgvParams, TgvProfile};
use tgv_twin::reconstruct::{reconstruct, CriticalDimensions, ReconstructError, ReconstructOptions};

struct Truth {
    params: TgvParams,
    volume: f64,
}

fn cloud(params: TgvParams, opts: SynthOptions) -> (Vec<[f64; 3]>, Truth) {
    let profile = TgvProfile::new(params).unwrap();
    let points = synthesize(&profile, &opts).unwrap().points;
    (points, Truth { params, volume: profile.volume() })
}

fn check(name: &str, cds: &CriticalDimensions, truth: &Truth, d_tol: f64, h_tol: f64, v_tol: f64) {
    let p = &truth.params;
    println!("{name}: {cds:?}");
    for (what, got, want) in [
        ("d_top", cds.d_top, p.d_top),
        ("d_waist", cds.d_waist, p.d_waist),
        ("d_bottom", cds.d_bottom, p.d_bottom),
    ] {
        assert!((got - want).abs() <= d_tol, "{name} {what}: {got} vs {want}");
    }
    assert!((cds.height - p.height).abs() <= h_tol, "{name} height: {} vs {}", cds.height, p.height);
    let dv = (cds.volume - truth.volume).abs() / truth.volume;
    assert!(dv <= v_tol, "{name} volume: {} vs {} ({:.4} %)", cds.volume, truth.volume, 100.0 * dv);
}

#[test]
fn noise_free_default_cloud_is_recovered_to_hundredths_of_a_micrometre() {
    let (points, truth) = cloud(TgvParams::default(), SynthOptions::default());
    let r = reconstruct(&points, &ReconstructOptions::default()).unwrap();
    println!("lock {:?} sigma {} timings {:?}", r.lock, r.noise_sigma, r.timings);
    assert_eq!(r.model2.mesh.vertices.len(), 2946);
    assert_eq!(r.model2.mesh.faces.len(), 3008);
    assert_eq!(r.model2.ring_z[0], r.lock.z_min);
    assert_eq!(r.model2.ring_z[45], r.lock.z_max);
    check("model2", &r.model2_cds, &truth, 0.02, 0.01, 5e-4);
    check("parametric", &r.parametric_cds, &truth, 0.02, 0.01, 5e-4);
    let (_, m1) = r.model1.as_ref().unwrap();
    check("model1", m1, &truth, 0.5, 0.01, 0.01);
    assert!(r.parametric_rms < 1e-3, "rms {}", r.parametric_rms);
    // The baselines are what the paper improves on: visibly worse.
    assert!((r.cylinder_cds.d_waist - truth.params.d_waist).abs() > 5.0);
    println!("double cone {:?}", r.double_cone_cds);
}

#[test]
fn hard_case_noise_outliers_tilt_offset_and_asymmetry() {
    let params = TgvParams { waist_ratio: 0.4, d_top: 42.0, d_bottom: 46.5, ..Default::default() };
    let opts = SynthOptions {
        noise_sigma: 0.5,
        outlier_fraction: 0.01,
        tilt_deg: 2.0,
        tilt_azimuth_deg: 30.0,
        offset: [100.0, 0.0, 0.0],
        seed: 42,
        ..Default::default()
    };
    let (points, truth) = cloud(params, opts);
    let r = reconstruct(&points, &ReconstructOptions::default()).unwrap();
    println!(
        "lock {:?} sigma {} tilt {} az {} origin {:?} timings {:?}",
        r.lock,
        r.noise_sigma,
        r.frame.tilt_deg(),
        r.frame.tilt_azimuth_deg(),
        r.frame.origin,
        r.timings
    );
    assert!((r.frame.tilt_deg() - 2.0).abs() < 0.01);
    assert!((r.frame.tilt_azimuth_deg() - 30.0).abs() < 0.5);
    assert!((r.frame.origin[0] - 100.0).abs() < 0.1 && r.frame.origin[1].abs() < 0.1);
    check("model2", &r.model2_cds, &truth, 0.2, 1.0, 5e-3);
    check("parametric", &r.parametric_cds, &truth, 0.2, 1.0, 5e-3);
    assert!((r.noise_sigma - 0.5).abs() < 0.05, "sigma {}", r.noise_sigma);
}

#[test]
fn bad_clouds_are_refused_with_a_reason() {
    let few: Vec<[f64; 3]> = (0..10).map(|i| [i as f64, 0.0, 0.0]).collect();
    assert!(matches!(
        reconstruct(&few, &ReconstructOptions::default()),
        Err(ReconstructError::TooFewPoints(10))
    ));
    let plane: Vec<[f64; 3]> = (0..5000).map(|i| [(i % 70) as f64, (i / 70) as f64, 3.0]).collect();
    let Err(err) = reconstruct(&plane, &ReconstructOptions::default()) else { panic!("plane accepted") };
    assert!(matches!(err, ReconstructError::Degenerate(_)), "{err}");
    let mut nan = plane.clone();
    nan[17][1] = f64::NAN;
    assert!(matches!(
        reconstruct(&nan, &ReconstructOptions::default()),
        Err(ReconstructError::NotFinite { index: 17, .. })
    ));
    // A solid blob of random points has no surface of revolution.
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let blob: Vec<[f64; 3]> = (0..20_000)
        .map(|_| [rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0), rng.random_range(0.0..400.0)])
        .collect();
    let Err(err) = reconstruct(&blob, &ReconstructOptions::default()) else { panic!("blob accepted") };
    assert!(matches!(err, ReconstructError::NoVia(_)), "{err}");
}

fn paper_cloud() -> Vec<[f64; 3]> {
    cloud(TgvParams::default(), SynthOptions::default()).0
}

fn refusal(points: &[[f64; 3]]) -> String {
    match reconstruct(points, &ReconstructOptions { skip_model1: true, ..Default::default() }) {
        Ok(r) => panic!("accepted: Model 2 {:?}", r.model2_cds),
        Err(e) => e.to_string(),
    }
}

/// The four realistic clouds that were silently wrong: each is refused with
/// the reason, never reconstructed into a confident wrong via.
#[test]
fn clouds_that_are_not_one_covered_via_are_refused_with_the_reason() {
    let base = paper_cloud();
    // The top and bottom scans do not meet: no points within ±50 µm of the
    // waist, more than the 46 µm (10 % of the extent) that are bridged.
    let gap: Vec<_> = base.iter().copied().filter(|p| !(180.0..280.0).contains(&p[2])).collect();
    let err = refusal(&gap);
    assert!(err.contains("coverage gap") && err.contains("a gap of 100.0 µm"), "{err}");
    // The cloud in millimetres, and in nanometres, read as µm.
    let mm: Vec<_> = base.iter().map(|p| p.map(|c| c / 1000.0)).collect();
    assert!(refusal(&mm).contains("is the file in millimetres (--units mm)"), "{}", refusal(&mm));
    let nm: Vec<_> = base.iter().map(|p| p.map(|c| c * 1000.0)).collect();
    assert!(refusal(&nm).contains("wrong unit? the via would be"), "{}", refusal(&nm));
    // Two vias 150 µm apart, their points in either order (the axis fit
    // then finds one via and leaves half the points, or a wide "via" between them).
    let mut two = base.clone();
    two.extend(base.iter().map(|p| [p[0] + 150.0, p[1], p[2]]));
    let interleaved: Vec<_> = base.iter().flat_map(|p| [*p, [p[0] + 150.0, p[1], p[2]]]).collect();
    for cloud in [two, interleaved] {
        let err = refusal(&cloud);
        assert!(err.contains("not one via"), "{err}");
    }
    // A sphere of radius 100 µm.
    let sphere: Vec<[f64; 3]> = (0..100_000)
        .map(|i| {
            let (z, t) = (2.0 * ((i as f64 + 0.5) / 100_000.0) - 1.0, i as f64 * 2.399_963);
            let r = (1.0 - z * z).sqrt();
            [100.0 * r * t.cos(), 100.0 * r * t.sin(), 100.0 * z]
        })
        .collect();
    let err = refusal(&sphere);
    assert!(err.contains("no via shape"), "{err}");
}

/// Gaps the reconstruction can live with are measured and flagged, and the
/// CDs stay right.
#[test]
fn small_gaps_are_flagged_and_the_cds_stay_right() {
    let (base, truth) = cloud(TgvParams::default(), SynthOptions::default());
    let opts = ReconstructOptions { skip_model1: true, ..Default::default() };
    let r = reconstruct(&base, &opts).unwrap();
    assert!(r.flags.is_empty(), "{:?}", r.flags);
    assert!(r.coverage.height_share > 0.999 && r.coverage.largest_angle_gap_deg <= 1.0, "{:?}", r.coverage);

    let gap: Vec<_> = base.iter().copied().filter(|p| !(228.0..234.0).contains(&p[2])).collect();
    let r = reconstruct(&gap, &opts).unwrap();
    let g = r.coverage.largest_height_gap.unwrap();
    assert!((g.length() - 6.0).abs() <= 1.0, "{g:?}");
    assert!(r.flags.iter().any(|f| f.contains("d_waist is interpolated")), "{:?}", r.flags);
    check("model2 across a 6 µm gap at the waist", &r.model2_cds, &truth, 0.05, 0.02, 1e-3);

    let wedge: Vec<_> =
        base.iter().copied().filter(|p| !(0.0..120.0).contains(&p[1].atan2(p[0]).to_degrees())).collect();
    let r = reconstruct(&wedge, &opts).unwrap();
    assert!((r.coverage.largest_angle_gap_deg - 120.0).abs() <= 3.0, "{:?}", r.coverage);
    assert!(r.flags.iter().any(|f| f.contains("sector")), "{:?}", r.flags);
    check("model2 with a 120° blind wedge", &r.model2_cds, &truth, 0.1, 0.02, 2e-3);
}

/// A barrel (waist wider than the ends) is reconstructed, and flagged.
#[test]
fn a_barrel_is_flagged() {
    let params = TgvParams { d_waist: 50.0, w_lower: 26.0, w_upper: 26.0, ..TgvParams::default() };
    let (points, _) = cloud(params, SynthOptions::default());
    let r = reconstruct(&points, &ReconstructOptions { skip_model1: true, ..Default::default() }).unwrap();
    assert!(r.flags.iter().any(|f| f.starts_with("barrel")), "{:?} {:?}", r.flags, r.model2_cds);
}

/// A single-taper (V-shaped) via, narrowest at its bottom end, is named so,
/// with that end as its waist: not an inner "waist" wider than the bottom.
#[test]
fn a_single_taper_via_is_named_with_its_narrow_end_as_the_waist() {
    let cone: Vec<[f64; 3]> = (0..200_000)
        .map(|i| {
            let (z, t) = (460.0 * (i as f64 + 0.5) / 200_000.0, i as f64 * 2.399_963);
            let r = 10.0 + 12.0 * z / 460.0;
            [r * t.cos(), r * t.sin(), z]
        })
        .collect();
    let r = reconstruct(&cone, &ReconstructOptions { skip_model1: true, ..Default::default() }).unwrap();
    assert!(r.flags.iter().any(|f| f.starts_with("single taper")), "{:?}", r.flags);
    let c = r.model2_cds;
    assert!((c.d_waist - 20.0).abs() < 0.05 && c.z_waist == 0.0, "{c:?}");
    assert!((c.d_top - 44.0).abs() < 0.05 && (c.d_bottom - 20.0).abs() < 0.05, "{c:?}");
}

/// Model 2's CDs and the truth, as (name, measured, true, U).
fn with_uncertainty(sigma: f64, seed: u64, bootstrap: usize) -> Vec<(&'static str, f64, f64, f64)> {
    let (points, truth) =
        cloud(TgvParams::default(), SynthOptions { noise_sigma: sigma, seed, ..Default::default() });
    let r = reconstruct(&points, &ReconstructOptions { skip_model1: true, bootstrap, ..Default::default() })
        .unwrap();
    let (c, p) = (r.model2_cds, truth.params);
    let u = r.uncertainty.expect("bootstrapped").expanded;
    vec![
        ("d_top", c.d_top, p.d_top, u.d_top),
        ("d_waist", c.d_waist, p.d_waist, u.d_waist),
        ("d_bottom", c.d_bottom, p.d_bottom, u.d_bottom),
        ("height", c.height, p.height, u.height),
        ("z_waist", c.z_waist, p.z_waist(), u.z_waist),
        ("volume", c.volume, truth.volume, u.volume),
    ]
}

#[test]
fn an_end_whose_ring_the_points_cannot_show_widens_the_uncertainty_of_what_rests_on_it() {
    let noisy = |points_per_layer, seed| {
        let opts = SynthOptions { noise_sigma: 0.5, points_per_layer, seed, ..Default::default() };
        let (points, _) = cloud(TgvParams::default(), opts);
        reconstruct(&points, &ReconstructOptions { skip_model1: true, bootstrap: 20, ..Default::default() })
            .unwrap()
    };
    let end_term = |u: &tgv_twin::reconstruct::uncertainty::Uncertainty| {
        u.budget.iter().find(|t| t.name == "end model").expect("the budget names the end model").u
    };
    // The paper's 360-point rings at each end: where the counts show them, no
    // ambiguity; where they do not, the term carries it.
    let ringed = noisy(360, 3);
    let [bottom, top] = ringed.lock.end_ambiguity;
    assert!((end_term(ringed.uncertainty.as_ref().unwrap()).height - bottom.hypot(top)).abs() < 1e-12);
    // Without rings the likelihood ratio shows none (2 ln LR ≤ 6 nearly
    // always); where the fit with a ring still put one there, it lies inside
    // the end, and what rests on that end carries the distance.
    let mut ambiguous = 0;
    for seed in 0..4 {
        let r = noisy(8, seed);
        let [bottom, top] = r.lock.end_ambiguity;
        let u = r.uncertainty.unwrap();
        if bottom.max(top) > 1e-3 {
            ambiguous += 1;
            assert!(end_term(&u).height >= bottom.hypot(top) - 1e-12, "{:?}", u.budget);
            assert!(
                u.u.height >= bottom.hypot(top) - 1e-12,
                "u_H {} for ambiguities {bottom}, {top}",
                u.u.height
            );
            assert!(u.u.z_waist >= bottom - 1e-12);
        }
    }
    assert!(ambiguous >= 1, "none of 4 ring-less clouds had an ambiguous end");
}

#[test]
fn every_cd_carries_an_uncertainty_that_covers_the_truth_and_grows_with_the_noise() {
    let quiet = with_uncertainty(0.1, 7, 20);
    let noisy = with_uncertainty(0.5, 7, 20);
    for ((name, got, want, u), (_, _, _, u_noisy)) in quiet.iter().zip(&noisy) {
        // 1.5 U = 3 u: a 0.3 % chance per CD of a false alarm on one seed (the 95 % coverage is the bench's).
        assert!((got - want).abs() <= 1.5 * u, "{name}: {got} vs {want}, U {u}");
        assert!(u_noisy > u, "{name}: U {u_noisy} at σ 0.5 µm, {u} at 0.1");
    }
    for (name, got, want, u) in &noisy {
        assert!((got - want).abs() <= 1.5 * u, "{name}: {got} vs {want}, U {u}");
    }
    // Without noise U is the method's resolution, which still covers its error.
    for (name, got, want, u) in with_uncertainty(0.0, 0, 20) {
        assert!(u >= 2.0 * tgv_twin::reconstruct::uncertainty::RESOLUTION - 1e-12, "{name}: U {u}");
        assert!((got - want).abs() <= u, "{name}: {got} vs {want}, U {u}");
    }
    let (points, _) = cloud(TgvParams::default(), SynthOptions::default());
    let r =
        reconstruct(&points, &ReconstructOptions { skip_model1: true, bootstrap: 0, ..Default::default() })
            .unwrap();
    assert!(r.uncertainty.is_none());
}

#[test]
fn model1_uses_the_files_normals_whichever_way_they_point() {
    use tgv_twin::reconstruct::{reconstruct_with_normals, NormalSource};
    let params = TgvParams::default();
    let profile = TgvProfile::new(params).unwrap();
    let points = synthesize(&profile, &SynthOptions::default()).unwrap().points;
    // The analytic outward normal, every other one flipped, as a scanner may give it.
    let normals: Vec<[f64; 3]> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let (_, [dr, dz]) = profile.point_with_derivative(profile.param_at_z(p[2]));
            let (theta, length) = (p[1].atan2(p[0]), dr.hypot(dz));
            let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
            [sign * dz * theta.cos() / length, sign * dz * theta.sin() / length, -sign * dr / length]
        })
        .collect();
    let r = reconstruct_with_normals(
        &points,
        Some(&normals),
        &ReconstructOptions { bootstrap: 0, ..Default::default() },
    )
    .unwrap();
    let (m1, cds) = r.model1.as_ref().unwrap();
    println!("Model 1 with the file's normals: {:.3} s", r.timings.model1);
    assert_eq!(m1.normals, NormalSource::File);
    check(
        "model1 with the file's normals",
        cds,
        &Truth { params, volume: profile.volume() },
        0.5,
        0.01,
        0.01,
    );
    // A zero normal: PCA for all, with a warning.
    let mut broken = normals;
    broken[5] = [0.0; 3];
    let r = reconstruct_with_normals(
        &points,
        Some(&broken),
        &ReconstructOptions { bootstrap: 0, ..Default::default() },
    )
    .unwrap();
    println!("Model 1 with PCA normals: {:.3} s", r.timings.model1);
    assert_eq!(r.model1.unwrap().0.normals, NormalSource::Pca);
}

/// The cloud with no points within ±15 µm of the waist: the gap is
/// bridged along the parametric NURBS fit, the CDs are right, and the flags say so.
#[test]
fn a_gap_at_the_waist_is_bridged_along_the_nurbs_fit() {
    let (points, truth) = cloud(TgvParams::default(), SynthOptions::default());
    let gap: Vec<_> = points.iter().copied().filter(|p| !(215.0..245.0).contains(&p[2])).collect();
    let r = reconstruct(&gap, &ReconstructOptions { skip_model1: true, bootstrap: 0, ..Default::default() })
        .unwrap();
    check("model2 across a 30 µm gap", &r.model2_cds, &truth, 0.2, 0.01, 5e-3);
    assert_eq!(r.model2.bridged, vec![22, 23], "{:?}", r.model2.ring_z);
    assert!(r.flags.iter().any(|f| f.contains("d_waist is interpolated")), "{:?}", r.flags);
    assert!(
        r.flags.iter().any(|f| f.contains("rings 22–23") && f.contains("parametric NURBS fit")),
        "{:?}",
        r.flags
    );
}

/// A cloud whose waist band is unseen (no point within ±15 µm of the waist)
/// has no Poisson inside along the axis there: Model 1 is left out with the
/// reason, and Model 2 still measures the via (issue 45: one model's failure
/// took the other down).
#[test]
fn model_1_failing_leaves_model_2_standing() {
    let params = TgvParams::default();
    let (points, truth) = cloud(params, SynthOptions { noise_sigma: 0.2, seed: 5, ..Default::default() });
    let z_waist = params.z_waist();
    let points: Vec<[f64; 3]> = points.into_iter().filter(|p| (p[2] - z_waist).abs() > 15.0).collect();
    let r = reconstruct(&points, &ReconstructOptions { bootstrap: 10, ..Default::default() }).unwrap();
    assert!(r.model1.is_none(), "Model 1 was built across the unseen waist: the test needs another cloud");
    let flag =
        r.flags.iter().find(|f| f.contains("Model 1")).expect("the report says why Model 1 is missing");
    assert!(flag.contains("no inside") && flag.contains("--skip-model1"), "{flag}");
    check("model2 with the waist unseen", &r.model2_cds, &truth, 0.1, 0.1, 2e-3);
}
