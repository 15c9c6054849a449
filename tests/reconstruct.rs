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
