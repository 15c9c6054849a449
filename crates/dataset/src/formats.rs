//! The labels in the layouts detector tooling reads, all derived from the
//! dataset's COCO file:
//!
//! - one COCO file per split, `annotations_train.json` and
//!   `annotations_val.json` (torchvision's and Detectron2's loaders take one
//!   file per split);
//! - YOLO labels: `labels/NNNNNN.txt` beside `images/NNNNNN.png` (one line
//!   per instance: class, box centre and size as fractions of the image),
//!   `train.txt` and `val.txt` listing the images, and `data.yaml` naming the
//!   classes (Ultralytics' layout);
//! - for Hugging Face `datasets`: `metadata.jsonl` (per image its file, split
//!   and objects: COCO boxes and class indices), the same per split
//!   (`metadata_train.jsonl`, `metadata_val.jsonl`), and a dataset card
//!   (`README.md`) that makes `datasets.load_dataset(FOLDER)` read them as the
//!   splits `train` and `validation`.

use std::io::Write;
use std::path::Path;

use crate::coco::{CocoFile, CocoImage};
use tgv_metrology::io_util::write_atomically;

/// The splits a dataset is drawn into.
pub const SPLITS: [&str; 2] = ["train", "val"];

/// The files [`write`] makes, for the manifest: (key, what).
pub const FILES: [(&str, &str); 4] = [
    ("coco_splits", "annotations_train.json, annotations_val.json: the COCO file of each split"),
    ("yolo", "labels/NNNNNN.txt, train.txt, val.txt, data.yaml: YOLO labels (class cx cy w h, fractions)"),
    ("metadata", "metadata.jsonl, metadata_train.jsonl, metadata_val.jsonl, README.md: per image its file, split and objects, and the card by which Hugging Face's load_dataset(FOLDER) reads the splits"),
    ("licenses", "licenses in every COCO file: the dataset's, to be set by whoever publishes it"),
];

/// A category's YOLO class: its place in the COCO file's categories.
fn class_of(coco: &CocoFile, category_id: u32) -> usize {
    coco.categories.iter().position(|c| c.id == category_id).expect("every annotation's category is listed")
}

/// `images/000001.png` → `000001`.
fn stem(image: &CocoImage) -> &str {
    let name = image.file_name.rsplit('/').next().unwrap_or(&image.file_name);
    name.rsplit_once('.').map_or(name, |(s, _)| s)
}

/// Writes every layout of `coco` into the dataset folder `out`.
pub fn write(out: &Path, coco: &CocoFile) -> std::io::Result<()> {
    for split in SPLITS {
        let images: Vec<CocoImage> = coco.images.iter().filter(|i| i.split == split).cloned().collect();
        let ids: std::collections::BTreeSet<u64> = images.iter().map(|i| i.id).collect();
        let part = CocoFile {
            images,
            annotations: coco.annotations.iter().filter(|a| ids.contains(&a.image_id)).cloned().collect(),
            ..coco.clone()
        };
        write_atomically(&out.join(format!("annotations_{split}.json")), |w| {
            serde_json::to_writer(&mut *w, &part)?;
            writeln!(w)
        })?;
        // "./" makes Ultralytics read a list's paths from the list's folder
        // (without it, from wherever the trainer runs).
        write_atomically(&out.join(format!("{split}.txt")), |w| {
            part.images.iter().try_for_each(|i| writeln!(w, "./{}", i.file_name))
        })?;
    }
    std::fs::create_dir_all(out.join("labels"))?;
    for image in &coco.images {
        let (w, h) = (image.width as f64, image.height as f64);
        write_atomically(&out.join("labels").join(format!("{}.txt", stem(image))), |f| {
            for a in coco.annotations.iter().filter(|a| a.image_id == image.id) {
                let [x, y, bw, bh] = a.bbox.map(f64::from);
                let class = class_of(coco, a.category_id);
                writeln!(
                    f,
                    "{class} {:.6} {:.6} {:.6} {:.6}",
                    (x + bw / 2.0) / w,
                    (y + bh / 2.0) / h,
                    bw / w,
                    bh / h
                )?;
            }
            Ok(())
        })?;
    }
    write_atomically(&out.join("data.yaml"), |f| {
        writeln!(f, "# YOLO (Ultralytics) dataset of tgv-twin: paths relative to this file")?;
        writeln!(f, "train: train.txt\nval: val.txt\nnames:")?;
        coco.categories.iter().enumerate().try_for_each(|(k, c)| writeln!(f, "  {k}: {}", c.name))
    })?;
    // Hugging Face: every image in metadata.jsonl, each split's in its own
    // file, and a dataset card naming those as the splits.
    let row = |image: &CocoImage| {
        let (boxes, classes): (Vec<[u32; 4]>, Vec<usize>) = coco
            .annotations
            .iter()
            .filter(|a| a.image_id == image.id)
            .map(|a| (a.bbox, class_of(coco, a.category_id)))
            .unzip();
        serde_json::json!({
            "file_name": image.file_name,
            "split": image.split,
            "objects": {"bbox": boxes, "category": classes},
        })
    };
    let write_rows = |name: &str, split: Option<&str>| {
        write_atomically(&out.join(name), |f| {
            let chosen = coco.images.iter().filter(|i| split.is_none_or(|s| i.split == s));
            chosen.map(row).try_for_each(|line| writeln!(f, "{line}"))
        })
    };
    write_rows("metadata.jsonl", None)?;
    let mut splits = Vec::new();
    for split in SPLITS {
        if coco.images.iter().any(|i| i.split == split) {
            write_rows(&format!("metadata_{split}.jsonl"), Some(split))?;
            splits.push(split);
        }
    }
    write_atomically(&out.join("README.md"), |f| write!(f, "{}", dataset_card(&splits)))
}

/// Hugging Face's name of a split.
fn hub_split(split: &str) -> &str {
    if split == "val" {
        "validation"
    } else {
        split
    }
}

/// The dataset card: its YAML makes `datasets.load_dataset(FOLDER)` read each
/// split's images with its own metadata file. Without it, `datasets` takes
/// the splits from file names, and `train.txt` or `annotations_train.json`
/// would be read as the train split's files (no images).
fn dataset_card(splits: &[&str]) -> String {
    let mut card = String::from("---\nconfigs:\n- config_name: default\n  data_files:\n");
    for split in splits {
        card += &format!(
            "  - split: {}\n    path:\n    - metadata_{split}.jsonl\n    - images/*.png\n",
            hub_split(split)
        );
    }
    card += "  metadata_filenames:\n";
    for split in splits {
        card += &format!("  - metadata_{split}.jsonl\n");
    }
    card += "---\n\n# Synthetic TGV inspection images (tgv-twin)\n\n\
        Rendered by tgv-twin's digital twin (Blender Cycles). Each image's `objects` are COCO boxes\n\
        `[x, y, width, height]` in pixels and category indices (the names are in `data.yaml`).\n\
        Load with Hugging Face `datasets`: `datasets.load_dataset(\"path/to/this/folder\")`.\n\
        The same labels are in `annotations.json` (COCO), `annotations_train.json` and\n\
        `annotations_val.json`, and `labels/` (YOLO).\n";
    card
}
