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
//! - `metadata.jsonl` for Hugging Face `datasets`' imagefolder: per image its
//!   file, split and objects (COCO boxes and class indices).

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
    ("metadata", "metadata.jsonl: per image its file, split and objects, for Hugging Face imagefolder"),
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
        write_atomically(&out.join(format!("{split}.txt")), |w| {
            part.images.iter().try_for_each(|i| writeln!(w, "{}", i.file_name))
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
    write_atomically(&out.join("metadata.jsonl"), |f| {
        for image in &coco.images {
            let (boxes, classes): (Vec<[u32; 4]>, Vec<usize>) = coco
                .annotations
                .iter()
                .filter(|a| a.image_id == image.id)
                .map(|a| (a.bbox, class_of(coco, a.category_id)))
                .unzip();
            let line = serde_json::json!({
                "file_name": image.file_name,
                "split": image.split,
                "objects": {"bbox": boxes, "category": classes},
            });
            writeln!(f, "{line}")?;
        }
        Ok(())
    })
}
