//! The synthetic cloud is sampled as the paper does: 46 layers with the top
//! ring repaired, uniform by area, reproducible under a seed.

use std::collections::BTreeSet;

use tgv_twin::geometry::{synthesize, SynthOptions, TgvParams, TgvProfile};

fn default_cloud() -> tgv_twin::geometry::SyntheticCloud {
    let profile = TgvProfile::new(TgvParams::default()).unwrap();
    synthesize(&profile, &SynthOptions { random_points: 0, ..Default::default() }).unwrap()
}

#[test]
fn default_cloud_has_the_papers_point_count() {
    let profile = TgvProfile::new(TgvParams::default()).unwrap();
    let cloud = synthesize(&profile, &SynthOptions::default()).unwrap();
    assert_eq!(cloud.points.len(), 339_892);
}

#[test]
fn organised_track_has_46_distinct_layers_with_the_top_at_h() {
    // Counted from the points themselves, not from the recorded heights: the
    // count would be 45 without the top-ring repair.
    let cloud = default_cloud();
    let layers: BTreeSet<u64> = cloud.points.iter().map(|p| p[2].to_bits()).collect();
    assert_eq!(layers.len(), 46);
    let top = f64::from_bits(
        *layers.iter().max_by(|a, b| f64::from_bits(**a).total_cmp(&f64::from_bits(**b))).unwrap(),
    );
    assert_eq!(top, 460.0);
    assert_eq!(cloud.points.iter().filter(|p| p[2] == 460.0).count(), 360);
    // The top ring has the exact top radius.
    for p in cloud.points.iter().filter(|p| p[2] == 460.0) {
        assert!((p[0].hypot(p[1]) - 44.57 / 2.0).abs() < 1e-12);
    }
}

#[test]
fn random_track_is_uniform_by_area() {
    // Chi-square test of the z histogram against the expected area per band,
    // ∫ 2π r(z) ds, from the profile. 20 bands, 200,000 points, fixed seed.
    let params = TgvParams { waist_ratio: 0.35, d_top: 60.0, ..Default::default() };
    let profile = TgvProfile::new(params).unwrap();
    let opts = SynthOptions {
        layers: 2,
        points_per_layer: 3,
        random_points: 200_000,
        seed: 11,
        ..Default::default()
    };
    let cloud = synthesize(&profile, &opts).unwrap();
    let random = &cloud.points[cloud.ring_points..];
    let bands = 20;
    let h = params.height;
    let mut observed = vec![0usize; bands];
    for p in random {
        observed[((p[2] / h * bands as f64) as usize).min(bands - 1)] += 1;
    }
    // Expected share per band by fine trapezoids on the area density in z.
    let density = |z: f64| {
        let e = 1e-4;
        let (a, b) = ((z - e).max(0.0), (z + e).min(h));
        let drdz = (profile.radius_at(b) - profile.radius_at(a)) / (b - a);
        profile.radius_at(z) * (1.0 + drdz * drdz).sqrt()
    };
    let expected: Vec<f64> = (0..bands)
        .map(|i| {
            let (a, b) = (h * i as f64 / bands as f64, h * (i + 1) as f64 / bands as f64);
            let n = 2000;
            (0..n).map(|k| density(a + (k as f64 + 0.5) * (b - a) / n as f64)).sum::<f64>() * (b - a)
                / n as f64
        })
        .collect();
    let total: f64 = expected.iter().sum();
    let chi2: f64 = observed
        .iter()
        .zip(&expected)
        .map(|(&o, &e)| {
            let e = e / total * random.len() as f64;
            (o as f64 - e).powi(2) / e
        })
        .sum();
    // 19 degrees of freedom: the 0.999 quantile is 43.8.
    assert!(chi2 < 43.8, "chi-square {chi2} for {observed:?}");
    // And it is not uniform in z: the waist band holds visibly fewer points.
    assert!(observed[7] < observed[0]);
}

#[test]
fn same_seed_same_cloud_other_seed_other_cloud() {
    let profile = TgvProfile::new(TgvParams::default()).unwrap();
    let opts =
        SynthOptions { random_points: 5000, noise_sigma: 0.3, outlier_fraction: 0.01, ..Default::default() };
    let a = synthesize(&profile, &opts).unwrap().points;
    let b = synthesize(&profile, &opts).unwrap().points;
    let c = synthesize(&profile, &SynthOptions { seed: 1, ..opts.clone() }).unwrap().points;
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn tilt_and_offset_move_the_axis() {
    let profile = TgvProfile::new(TgvParams::default()).unwrap();
    let opts =
        SynthOptions { random_points: 0, tilt_deg: 2.0, offset: [100.0, -50.0, 10.0], ..Default::default() };
    let cloud = synthesize(&profile, &opts).unwrap();
    // The top ring's centre sits at offset + H·(sin 2°, 0, cos 2°).
    let top = &cloud.points[cloud.points.len() - 360..];
    let c: Vec<f64> = (0..3).map(|i| top.iter().map(|p| p[i]).sum::<f64>() / 360.0).collect();
    let t = 2f64.to_radians();
    assert!((c[0] - (100.0 + 460.0 * t.sin())).abs() < 1e-9);
    assert!((c[1] + 50.0).abs() < 1e-9);
    assert!((c[2] - (10.0 + 460.0 * t.cos())).abs() < 1e-9);
}

#[test]
fn bad_options_are_rejected_with_the_option_named() {
    let profile = TgvProfile::new(TgvParams::default()).unwrap();
    for (opts, name) in [
        (SynthOptions { layers: 1, ..Default::default() }, "layers"),
        (SynthOptions { noise_sigma: -1.0, ..Default::default() }, "noise_sigma"),
        (SynthOptions { outlier_fraction: 2.0, ..Default::default() }, "outlier_fraction"),
        (SynthOptions { tilt_deg: 95.0, ..Default::default() }, "tilt_deg"),
    ] {
        let err = synthesize(&profile, &opts).unwrap_err().to_string();
        assert!(err.contains(name), "{err}");
    }
}
