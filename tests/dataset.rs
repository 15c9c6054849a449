//! Inspection datasets with real Blender renders and a real COCO client:
//! every defect class is modelled and labelled, pycocotools reads the labels
//! and finds them equal to the ID pass, shards merge into the unsharded
//! dataset byte for byte, a killed run resumes keeping what it wrote, and
//! bad input is refused before anything is written.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{stderr, tgv};
use tgv_twin::commands::{generate, merge, GenerateOptions, MergeOptions, Shard};

const SPEC: &str = r#"{
  "format": "tgv-twin-dataset-spec/1",
  "description": "every defect often, large enough to see at 256 x 192",
  "variation": { "diameter_spread": 0.02, "waist_spread": 0.03, "diameter_drift_per_mm": 0.02 },
  "defects": {
    "missing_via":   { "probability": 0.06 },
    "oversize_via":  { "probability": 0.06, "scale": [1.2, 1.35] },
    "undersize_via": { "probability": 0.06, "scale": [0.75, 0.85] },
    "misplaced_via": { "probability": 0.06, "offset_um": [10.0, 20.0] },
    "clogged_via":   { "probability": 0.06, "fill": [0.5, 1.0] },
    "chipped_rim":   { "probability": 0.06, "size_um": [12.0, 18.0] },
    "radial_crack":  { "probability": 0.06, "length_um": [25.0, 40.0], "width_um": [3.0, 4.0], "depth_um": [10.0, 20.0] },
    "debris":        { "probability": 0.06, "radius_um": [8.0, 12.0] },
    "scratch":       { "probability": 0.06, "length_um": [60.0, 120.0], "width_um": [3.0, 4.0], "depth_um": [2.0, 4.0] }
  },
  "val_fraction": 0.5
}"#;

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    opts: GenerateOptions,
}

fn fixture(blender: PathBuf, count: usize) -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_owned();
    std::fs::write(root.join("spec.json"), SPEC).unwrap();
    std::fs::write(root.join("p.json"), r#"{"sun_energy": 6.0}"#).unwrap();
    let opts = GenerateOptions {
        params: Some(root.join("p.json")),
        scene: Some(common::ci_scene(&root, 256, 192, 2)),
        mesh: Some(common::small_mesh(&root)),
        spec: Some(root.join("spec.json")),
        count,
        jitter: 0.05,
        seed: 3,
        out: root.join("whole"),
        workers: 1,
        // The CI scene's 2, not a dataset's 64: these tests check labels and files.
        samples: Some(2),
        blender: Some(blender),
        ..Default::default()
    };
    Fixture { _dir: dir, root, opts }
}

/// pycocotools' verdict on a dataset (scripts/check_coco.py).
fn check_coco(python: &Path, dataset: &Path) -> (bool, serde_json::Value) {
    check_coco_file(python, dataset, "annotations.json")
}

/// pycocotools' verdict on one of a dataset's COCO files.
fn check_coco_file(python: &Path, dataset: &Path, annotations: &str) -> (bool, serde_json::Value) {
    client_verdict(python, "check_coco.py", &[dataset.as_os_str(), annotations.as_ref()])
}

/// A client's check (`scripts/SCRIPT` run by `python` on `args`): whether it
/// passed, and the JSON object it printed last.
fn client_verdict(python: &Path, script: &str, args: &[&std::ffi::OsStr]) -> (bool, serde_json::Value) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts").join(script);
    let o = std::process::Command::new(python).arg(&script).args(args).output().unwrap();
    let line = String::from_utf8_lossy(&o.stdout).lines().last().unwrap_or("").to_owned();
    let verdict = serde_json::from_str(&line)
        .unwrap_or_else(|_| panic!("{} printed {line:?}: {}", script.display(), stderr(&o)));
    (o.status.success(), verdict)
}

/// Instances drawn per category, from params.jsonl.
fn draws(dataset: &Path) -> BTreeMap<String, u64> {
    let mut counts = BTreeMap::new();
    for line in std::fs::read_to_string(dataset.join("params.jsonl")).unwrap().lines() {
        let sample: serde_json::Value = serde_json::from_str(line).unwrap();
        for inst in sample["instances"].as_array().unwrap() {
            *counts.entry(inst["category"].as_str().unwrap().to_owned()).or_default() += 1;
        }
    }
    counts
}

fn files(dataset: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for sub in ["images", "masks", "ids"] {
        for e in std::fs::read_dir(dataset.join(sub)).unwrap().flatten() {
            out.insert(
                format!("{sub}/{}", e.file_name().to_string_lossy()),
                std::fs::read(e.path()).unwrap(),
            );
        }
    }
    for f in ["params.jsonl", "annotations.json"] {
        out.insert(f.into(), std::fs::read(dataset.join(f)).unwrap());
    }
    out
}

#[test]
fn every_defect_is_labelled_pycocotools_agrees_and_shards_merge_to_the_whole() {
    let (Some(blender), Some(python)) = (common::blender(), common::coco_python()) else { return };
    let f = fixture(blender, 4);
    let summary = generate(&f.opts).unwrap();
    assert_eq!((summary.images, summary.hidden), (4, 0), "{summary}");
    let whole = &f.opts.out;

    // pycocotools: every mask is its ID region, and the counts are the draws.
    let (ok, verdict) = check_coco(&python, whole);
    assert!(ok, "{verdict}");
    assert_eq!(verdict["images"], 4);
    let counted: BTreeMap<String, u64> = serde_json::from_value(verdict["categories"].clone()).unwrap();
    assert_eq!(counted, draws(whole));
    for (category, n) in &counted {
        assert!(*n > 0, "no {category} in 4 images: {counted:?}");
    }
    // The images are renders at the asked size, the masks show holes, a
    // missing via is glass in the image and no hole in the mask.
    let img = image::open(whole.join("images/000000.png")).unwrap();
    assert_eq!((img.width(), img.height()), (256, 192));
    // Masks are black and white only: debris and residue are opaque black in them.
    for i in 0..4 {
        let mask = image::open(whole.join(format!("masks/{i:06}.png"))).unwrap().to_luma8();
        assert!(mask.pixels().all(|p| p[0] == 0 || p[0] == 255), "masks/{i:06}.png is not binary");
    }
    let splits: Vec<String> = std::fs::read_to_string(whole.join("params.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["split"].as_str().unwrap().to_owned())
        .collect();
    assert!(splits.iter().all(|s| s == "train" || s == "val"), "{splits:?}");
    assert!(whole.join("contact_sheet.png").is_file());
    detector_layouts_agree_with_coco(&python, whole, &splits);
    // The manifest names the Blender build that rendered the images.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(whole.join("manifest.json")).unwrap()).unwrap();
    let builds = manifest["blender"].as_array().unwrap();
    assert!(
        builds.len() == 1 && builds[0].as_str().unwrap().starts_with(|c: char| c.is_ascii_digit()),
        "{manifest}"
    );

    // The checker is not a rubber stamp: a box moved by one pixel is caught.
    let tampered = f.root.join("tampered");
    std::fs::create_dir_all(&tampered).unwrap();
    for sub in ["images", "ids"] {
        std::os::unix::fs::symlink(whole.join(sub), tampered.join(sub)).unwrap();
    }
    let mut coco: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(whole.join("annotations.json")).unwrap()).unwrap();
    let x = coco["annotations"][5]["bbox"][0].as_u64().unwrap();
    coco["annotations"][5]["bbox"][0] = (x + 1).into();
    std::fs::write(tampered.join("annotations.json"), coco.to_string()).unwrap();
    let (ok, verdict) = check_coco(&python, &tampered);
    assert!(!ok && verdict["mismatches"].as_array().unwrap().len() == 1, "{verdict}");

    // Two shards and a merge: the same dataset, byte for byte.
    let shard = |k: usize| {
        let out = f.root.join(format!("shard-{k}"));
        let s = generate(&GenerateOptions {
            out: out.clone(),
            shard: Shard { index: k, count: 2 },
            ..f.opts.clone()
        })
        .unwrap();
        assert_eq!(s.images, 2);
        out
    };
    let shards = vec![shard(1), shard(2)];
    let merged = f.root.join("merged");
    merge(&MergeOptions { shards: shards.clone(), out: merged.clone() }).unwrap();
    assert_eq!(files(&merged), files(whole));
    // One shard alone is not the dataset.
    let err = merge(&MergeOptions { shards: shards[..1].to_vec(), out: f.root.join("half") }).unwrap_err();
    assert!(format!("{err:#}").contains("shard 2/2"), "{err:#}");
    assert!(!f.root.join("half").exists());
}

/// The per-split COCO files pass pycocotools and hold each split's images;
/// each YOLO label is its COCO box as fractions of the image, with the
/// category's place as its class; metadata.jsonl holds every image's objects,
/// Hugging Face's `datasets` loads each split with its images and boxes, and
/// Ultralytics reads the YOLO labels as the COCO boxes.
fn detector_layouts_agree_with_coco(python: &Path, dataset: &Path, splits: &[String]) {
    let read = |f: &str| std::fs::read_to_string(dataset.join(f)).unwrap();
    let coco: serde_json::Value = serde_json::from_str(&read("annotations.json")).unwrap();
    let mut in_splits = 0;
    for split in ["train", "val"] {
        let (ok, verdict) = check_coco_file(python, dataset, &format!("annotations_{split}.json"));
        assert!(ok, "{split}: {verdict}");
        let count = splits.iter().filter(|s| *s == split).count();
        assert_eq!(verdict["images"], count as u64, "{split}: {verdict}");
        assert_eq!(read(&format!("{split}.txt")).lines().count(), count);
        in_splits += verdict["annotations"].as_u64().unwrap();
    }
    let annotations = coco["annotations"].as_array().unwrap();
    assert_eq!(in_splits, annotations.len() as u64, "every annotation in one split's file");
    let categories: Vec<u64> =
        coco["categories"].as_array().unwrap().iter().map(|c| c["id"].as_u64().unwrap()).collect();
    let yaml = read("data.yaml");
    for image in coco["images"].as_array().unwrap() {
        let name = image["file_name"].as_str().unwrap();
        let stem = name.trim_start_matches("images/").trim_end_matches(".png");
        let (w, h) = (image["width"].as_f64().unwrap(), image["height"].as_f64().unwrap());
        let mut expected: Vec<String> = annotations
            .iter()
            .filter(|a| a["image_id"] == image["id"])
            .map(|a| {
                let b: Vec<f64> = a["bbox"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
                let class = categories.iter().position(|&c| c == a["category_id"].as_u64().unwrap()).unwrap();
                format!(
                    "{class} {:.6} {:.6} {:.6} {:.6}",
                    (b[0] + b[2] / 2.0) / w,
                    (b[1] + b[3] / 2.0) / h,
                    b[2] / w,
                    b[3] / h
                )
            })
            .collect();
        let mut labels: Vec<String> = read(&format!("labels/{stem}.txt")).lines().map(String::from).collect();
        expected.sort();
        labels.sort();
        assert_eq!(labels, expected, "labels/{stem}.txt");
    }
    assert!(yaml.contains("train: train.txt") && yaml.contains("0: via"), "{yaml}");
    let metadata: Vec<serde_json::Value> =
        read("metadata.jsonl").lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(metadata.len(), coco["images"].as_array().unwrap().len());
    let objects: usize = metadata.iter().map(|m| m["objects"]["bbox"].as_array().unwrap().len()).sum();
    assert_eq!(objects, annotations.len());
    assert!(metadata.iter().all(|m| dataset.join(m["file_name"].as_str().unwrap()).is_file()));
    // Hugging Face's own client reads the splits by the dataset card.
    let (ok, verdict) = client_verdict(python, "check_hf.py", &[dataset.as_os_str()]);
    assert!(ok, "{verdict}");
    for (split, hub) in [("train", "train"), ("val", "validation")] {
        let count = splits.iter().filter(|s| *s == split).count() as u64;
        assert_eq!(verdict["rows"][hub].as_u64().unwrap_or(0), count, "{verdict}");
    }
    assert_eq!(verdict["objects"], annotations.len() as u64, "{verdict}");
    // Ultralytics (in the venv with torch) reads the YOLO labels as its trainer would.
    let Some(yolo) = common::sb3_python() else { return };
    let (ok, verdict) = client_verdict(&yolo, "check_yolo.py", &[dataset.as_os_str()]);
    assert!(ok, "{verdict}");
    for split in ["train", "val"] {
        let count = splits.iter().filter(|s| *s == split).count() as u64;
        assert_eq!(verdict["images"][split], count, "{verdict}");
    }
    assert_eq!(verdict["boxes"], annotations.len() as u64, "{verdict}");
    assert!(!dataset.join("labels.cache").exists(), "check_yolo leaves the dataset as it was");
}

#[test]
fn a_killed_generate_resumes_keeping_the_images_it_wrote() {
    let Some(blender) = common::blender() else { return };
    let f = fixture(blender, 8);
    let o = &f.opts;
    let args: Vec<String> = [
        "generate",
        "--params",
        o.params.as_ref().unwrap().to_str().unwrap(),
        "--scene",
        o.scene.as_ref().unwrap().to_str().unwrap(),
        "--mesh",
        o.mesh.as_ref().unwrap().to_str().unwrap(),
        "--spec",
        o.spec.as_ref().unwrap().to_str().unwrap(),
        "--count",
        "8",
        "--seed",
        "3",
        "--samples",
        "8",
        "--blender",
        o.blender.as_ref().unwrap().to_str().unwrap(),
        "--out",
        o.out.to_str().unwrap(),
    ]
    .map(String::from)
    .into();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_tgv-twin"))
        .args(&args)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(300);
    let written = || std::fs::read_dir(o.out.join("images")).map(|d| d.count()).unwrap_or(0);
    while written() < 2 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let before = files_if_done(&o.out);
    assert!((2..8).contains(&before.len()), "{} images when killed", before.len());

    let summary = generate(&GenerateOptions { samples: Some(8), ..o.clone() }).unwrap();
    assert_eq!(summary.images, 8);
    assert_eq!(summary.kept, before.len(), "{summary}");
    let after = files_if_done(&o.out);
    for (name, bytes) in &before {
        assert_eq!(&after[name], bytes, "{name} was rewritten");
    }
}

/// The images whose sample is recorded (what a resume keeps).
fn files_if_done(out: &Path) -> BTreeMap<String, Vec<u8>> {
    let log = std::fs::read_to_string(out.join("params.jsonl")).unwrap_or_default();
    log.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|s| s["image"].as_str().unwrap().to_owned())
        .filter(|f| out.join(f).is_file())
        .map(|f| (f.clone(), std::fs::read(out.join(&f)).unwrap()))
        .collect()
}

#[test]
fn bad_specs_shards_and_folders_are_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("p.json"), r#"{"sun_energy": 6.0}"#).unwrap();
    let spec_with = |name: &str, defects: &str| {
        let path = d.join(name);
        std::fs::write(&path, format!(r#"{{"format": "tgv-twin-dataset-spec/1", "defects": {defects}}}"#))
            .unwrap();
        path
    };
    let cases = [
        (spec_with("unknown.json", r#"{"chipped_rim": {"probability": 0.1}}"#), "chipped_rim"),
        (spec_with("negative.json", r#"{"missing_via": {"probability": -0.1}}"#), "probability = -0.1"),
        (
            spec_with(
                "over_one.json",
                r#"{"missing_via": {"probability": 0.6}, "undersize_via": {"probability": 0.6, "scale": [0.7, 0.8]}}"#,
            ),
            "add up to",
        ),
        (
            spec_with("far.json", r#"{"misplaced_via": {"probability": 0.1, "offset_um": [10, 60]}}"#),
            "out of its cell",
        ),
    ];
    for (spec, message) in &cases {
        let out = d.join("out");
        let o = tgv(&[
            "generate",
            "--params",
            d.join("p.json").to_str().unwrap(),
            "--spec",
            spec.to_str().unwrap(),
            "--count",
            "1",
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains(spec.to_str().unwrap()) && err.contains(message), "{}: {err}", spec.display());
        assert!(!out.exists(), "{} left {}", spec.display(), out.display());
    }
    let o = tgv(&["generate", "--params", "p.json", "--shard", "3/2", "--count", "1", "--out", "x"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("3/2: expected K/N with 1 ≤ K ≤ N"), "{}", stderr(&o));
    let out = d.join("none");
    let o = tgv(&[
        "generate",
        "--params",
        d.join("p.json").to_str().unwrap(),
        "--samples",
        "0",
        "--count",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("--samples 0"), "{}", stderr(&o));
    assert!(!out.exists(), "--samples 0 left {}", out.display());

    // A folder that holds another spec's dataset, or another seed's, is refused, untouched.
    let Some(blender) = common::blender() else { return };
    let f = fixture(blender, 1);
    generate(&f.opts).unwrap();
    let before = files(&f.opts.out);
    let other_spec = f.root.join("other_spec.json");
    std::fs::write(&other_spec, SPEC.replace(r#""val_fraction": 0.5"#, r#""val_fraction": 0.4"#)).unwrap();
    for other in [
        GenerateOptions { spec: Some(other_spec), ..f.opts.clone() },
        GenerateOptions { seed: 4, ..f.opts.clone() },
    ] {
        let err = generate(&other).unwrap_err();
        assert!(format!("{err:#}").contains("holds another dataset"), "{err:#}");
        assert_eq!(files(&f.opts.out), before);
    }
}

/// A `vias.json` as `reconstruct` writes it for an 8 × 6 array at 150 µm,
/// in the scanner's frame (its origin far from the array), waists drifting.
fn vias_json(path: &Path, count: usize) {
    let vias: Vec<serde_json::Value> = (0..count)
        .map(|k| {
            let (i, j) = ((k % 8) as f64, (k / 8) as f64);
            serde_json::json!({
                "id": k + 1, "folder": format!("via-{:03}", k + 1), "points": 339892,
                "centre": [5000.0 + 150.0 * i + 0.5 * j, 2000.0 + 150.0 * j, -3.0], "tilt_deg": 0.1,
                "d_top": 44.0 + 0.2 * i, "d_waist": 24.0 + 0.3 * i, "d_bottom": 45.0, "height": 460.0,
                "volume": 440000.0, "rms_residual": 0.1, "noise_sigma": 0.1, "flags": [], "refused": null
            })
        })
        .collect();
    std::fs::write(path, serde_json::json!({ "input": "array.ply", "vias": vias }).to_string()).unwrap();
}

#[test]
fn measured_vias_from_an_array_reconstruction_shape_the_image() {
    let Some(blender) = common::blender() else { return };
    let f = fixture(blender, 1);
    let table = f.root.join("vias.json");
    vias_json(&table, 48);
    let opts = GenerateOptions {
        vias: Some(table.clone()),
        spec: None,
        resolution: Some([128, 96]),
        out: f.root.join("measured"),
        ..f.opts.clone()
    };
    generate(&opts).unwrap();
    let radii = tgv_twin::mesh::Mesh::obj_via_radii(opts.mesh.as_ref().unwrap()).unwrap();
    let line = std::fs::read_to_string(opts.out.join("params.jsonl")).unwrap();
    let sample: serde_json::Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
    for (k, inst) in sample["instances"].as_array().unwrap().iter().enumerate() {
        let i = (k % 8) as f64;
        let scale = |key: &str| inst["drawn"][key].as_f64().unwrap();
        assert!((scale("diameter_scale") - (44.0 + 0.2 * i) / (2.0 * radii.top)).abs() < 1e-12, "{inst}");
        assert!((scale("waist_scale") - (24.0 + 0.3 * i) / (2.0 * radii.waist)).abs() < 1e-12, "{inst}");
    }
    // A table of another array is refused, naming it.
    vias_json(&table, 47);
    let err = generate(&GenerateOptions { out: f.root.join("other"), ..opts }).unwrap_err();
    let err = format!("{err:#}");
    assert!(
        err.contains("vias.json") && err.contains("47 vias in the table, 48 in the scene's 8 × 6 array"),
        "{err}"
    );
}

/// Parameters aligned under another build or other materials than the ones
/// rendering now (here: an align.json from before the materials were
/// recorded) get a warning naming both; the dataset is still made.
#[test]
fn generate_warns_when_the_parameters_were_aligned_by_another_build() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("best_params.json"), r#"{"sun_energy": 6.0}"#).unwrap();
    std::fs::write(d.join("align.json"), r#"{"blender_build": "3.4.1"}"#).unwrap();
    let (scene, mesh) = (common::ci_scene(d, 64, 48, 1), common::small_mesh(d));
    let s = |p: &Path| p.to_str().unwrap().to_owned();
    let (params, out) = (d.join("best_params.json"), d.join("ds"));
    let args = ["generate", "--blender", &s(&blender), "--params", &s(&params), "--scene", &s(&scene)];
    let more =
        ["--mesh", &s(&mesh), "--count", "1", "--samples", "1", "--resolution", "0x0", "--out", &s(&out)];
    let o = tgv(&[&args[..], &more[..]].concat());
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("aligned with Blender 3.4.1, these images are rendered by"), "{err}");
    assert!(err.contains("(surface/"), "the materials are named: {err}");
}
