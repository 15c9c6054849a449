//! The bad-input corpus (`tests/bad_inputs/`): every malformed file the tool
//! reads gets a clear error naming the file, exit code 1, no panic and no
//! output written. Images of other bit depths and colour types are converted.

mod common;

use common::tgv;

use std::path::{Path, PathBuf};

fn corpus(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/bad_inputs").join(name)
}

/// Runs `args`, expects failure with `file` and `words` in the message and `out` not created.
fn refused(args: &[&str], file: &str, words: &str, out: &Path) {
    let o = tgv(args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
    assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    assert!(err.contains(file), "{args:?}: the error does not name {file}: {err}");
    assert!(err.to_lowercase().contains(&words.to_lowercase()), "{args:?}: expected '{words}' in: {err}");
    assert!(!out.exists(), "{args:?}: wrote {}", out.display());
}

#[test]
fn malformed_point_clouds() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("recon");
    for (file, words) in [
        ("empty.xyz", "no points"),
        ("one_point.xyz", "too few points"),
        ("nan.xyz", "NaN"),
        ("inf.xyz", "inf"),
        ("text.xyz", "not a number"),
        ("columns.xyz", "columns"),
        ("huge.xyz", "is the file in"),
        ("truncated.ply", "truncated"),
        ("lying_header.ply", "bytes follow the 3 vertices"),
        ("not_ply.ply", "header is not text"),
        ("cloud_in_mm.xyz", "is the file in millimetres (--units mm)"),
        ("not_e57.e57", "not a readable E57 file"),
        ("normal_inf.ply", "nx is inf: normals must be finite"),
    ] {
        refused(
            &["reconstruct", corpus(file).to_str().unwrap(), "--out", out.to_str().unwrap()],
            file,
            words,
            &out,
        );
    }
}

#[test]
fn malformed_scene_and_parameter_files() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = dir.path().join("via.obj");
    std::fs::write(&mesh, "v 0 0 0\n").unwrap();
    let out = dir.path().join("img.png");
    let (m, o) = (mesh.to_str().unwrap(), out.to_str().unwrap());
    for (file, words) in [
        ("scene_missing_key.json", "missing field `camera`"),
        ("scene_wrong_type.json", "invalid type"),
        ("scene_unknown_target.json", "unknown target 'world.colour'"),
        ("scene_min_above_max.json", "must be below max"),
        ("scene_negative_field_of_view.json", "camera.field_of_view = -1260"),
        ("scene_negative_sensor_noise.json", "render.sensor_noise = -2"),
        ("scene_zero_search_samples.json", "samples and search_samples must be positive"),
        ("scene_unknown_key.json", "unknown field `lens`"),
        ("scene_not_json.json", "EOF"),
    ] {
        refused(
            &["render", "--scene", corpus(file).to_str().unwrap(), "--mesh", m, "--out", o],
            file,
            words,
            &out,
        );
    }
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/tgv_array_8x6.json");
    for (file, words) in [
        ("params_unknown.json", "unknown parameter 'sun_brightness'"),
        ("params_out_of_range.json", "outside [1.4, 1.6]"),
        ("params_not_number.json", "must be a number"),
        ("params_action_short.json", "action has 2 components"),
        ("params_not_object.json", "expected a JSON object"),
    ] {
        let params = corpus(file);
        let args = [
            "render",
            "--scene",
            scene.to_str().unwrap(),
            "--mesh",
            m,
            "--params",
            params.to_str().unwrap(),
            "--out",
            o,
        ];
        refused(&args, file, words, &out);
    }
}

#[test]
fn malformed_images_and_converted_ones() {
    let dir = tempfile::tempdir().unwrap();
    let plot = dir.path().join("plot.png");
    for (file, words) in [
        ("image_not_image.png", "Invalid PNG signature"),
        ("image_empty.png", "the file is empty"),
        ("image_truncated.png", "cannot decode"),
    ] {
        refused(
            &["histogram", corpus(file).to_str().unwrap(), "--plot", plot.to_str().unwrap()],
            file,
            words,
            &plot,
        );
    }
    // 16-bit, grey and RGBA images are read as 8-bit RGB: same histogram as their 8-bit RGB version.
    let rgb = image::RgbImage::from_fn(16, 8, |x, y| image::Rgb([(x * 16) as u8, (y * 32) as u8, 200]));
    let grey = image::GrayImage::from_fn(16, 8, |x, _| image::Luma([(x * 16) as u8]));
    let paths = [
        dir.path().join("a16.png"),
        dir.path().join("grey.png"),
        dir.path().join("rgba.png"),
        dir.path().join("rgb.tif"),
    ];
    image::DynamicImage::ImageRgb8(rgb.clone()).into_rgb16().save(&paths[0]).unwrap();
    grey.save(&paths[1]).unwrap();
    image::DynamicImage::ImageRgb8(rgb.clone()).into_rgba8().save(&paths[2]).unwrap();
    rgb.save(&paths[3]).unwrap();
    let reference = tgv_twin::twin::Histogram::of_rgb(&rgb);
    for p in &paths {
        let o = tgv(&["histogram", p.to_str().unwrap()]);
        assert!(o.status.success(), "{}: {}", p.display(), String::from_utf8_lossy(&o.stderr));
    }
    for p in [&paths[0], &paths[2], &paths[3]] {
        assert_eq!(tgv_twin::twin::Histogram::of_file(p).unwrap(), reference, "{}", p.display());
    }
    let h = tgv_twin::twin::Histogram::of_file(&paths[1]).unwrap();
    assert!((h.0.iter().sum::<f64>() - 1.0).abs() < 1e-12);
}

#[cfg(feature = "rl")]
#[test]
fn truncated_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("step-0000000000");
    std::fs::create_dir_all(&ckpt).unwrap();
    tgv_twin::rl::Ppo::new(768, 10, Default::default()).save(&ckpt).unwrap();
    std::fs::write(ckpt.join("checkpoint.json"), "{}").unwrap();
    let o = tgv(&["train", "--resume", ckpt.to_str().unwrap(), "--steps", "8"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("checkpoint.json") && !err.contains("panicked"), "{err}");
    let weights = ckpt.join("weights.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &bytes[..bytes.len() / 2]).unwrap();
    let err = tgv_twin::rl::Ppo::load(&ckpt).err().expect("a truncated checkpoint must not load").to_string();
    assert!(err.contains("weights.safetensors"), "{err}");
}

/// `train --ppo FILE`: a key PPO does not have, a value of the wrong type and
/// a file that is not JSON are each refused before anything is written,
/// naming the file and the problem; a good file's keys reach the run.
#[cfg(feature = "rl")]
#[test]
fn bad_ppo_settings_file() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    for (text, says) in [
        (r#"{"n_step": 8}"#, "no setting `n_step`"),
        (r#"{"n_steps": "eight"}"#, "PPO's settings"),
        ("n_steps = 8", "not JSON"),
        ("[8]", "must be a JSON object"),
        (r#"{"batch_size": 0}"#, "`batch_size` must be at least 1"),
        (r#"{"net_arch": [0]}"#, "`net_arch` must list"),
    ] {
        let file = dir.path().join("ppo.json");
        std::fs::write(&file, text).unwrap();
        let o = tgv(&["train", "--ppo", file.to_str().unwrap(), "--out", run.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{text}: {err}");
        assert!(err.contains("ppo.json") && err.contains(says) && !err.contains("panicked"), "{text}: {err}");
        assert!(!run.exists(), "{text}: nothing may be written");
    }
    let file = dir.path().join("good.json");
    std::fs::write(&file, r#"{"n_steps": 8, "gamma": 0}"#).unwrap();
    let config = tgv_twin::commands::read_ppo_config(&file).unwrap();
    assert_eq!((config.n_steps, config.gamma, config.batch_size), (8, 0.0, 64), "left out: SB3's default");
}
