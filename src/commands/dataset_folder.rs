//! A dataset's folder: its manifest (what makes two folders the same
//! dataset), `params.jsonl` (one line per image) and the COCO labels made
//! from the ID passes. `generate` writes it, `dataset merge` joins shards.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::dataset::coco::{self, CocoAnnotation, CocoFile, CocoImage};
use crate::dataset::draw::Instance;
use crate::dataset::DatasetSpec;
use crate::io_util::write_atomically;
use crate::twin::Physical;

pub const DATASET_FORMAT: &str = "tgv-twin-dataset/2";

/// Which part of the dataset a `generate` renders: image `i` is in shard
/// `index` of `count` when `i % count == index - 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// 1-based.
    pub index: usize,
    pub count: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Self { index: 1, count: 1 }
    }
}

impl Shard {
    pub fn holds(&self, image: usize) -> bool {
        image % self.count == self.index - 1
    }
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s}: expected K/N with 1 ≤ K ≤ N, as in 2/8");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (k.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if index == 0 || index > count {
            return Err(bad());
        }
        Ok(Self { index, count })
    }
}

/// One line of `params.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sample {
    pub index: usize,
    pub image: String,
    pub mask: String,
    pub ids: String,
    pub seed: u64,
    /// "train" or "val".
    pub split: String,
    pub params: Physical,
    /// Every via and defect drawn, with its id in the ID pass.
    pub instances: Vec<Instance>,
}

/// What makes two folders the same dataset: a folder holds one, and a
/// `generate` into a folder holding another is refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Identity {
    pub scene: PathBuf,
    pub mesh: PathBuf,
    pub base_params: Physical,
    pub spec: DatasetSpec,
    /// The measured vias' table and its SHA-256, when they replace the variation.
    pub vias: Option<(PathBuf, String)>,
    pub jitter: f64,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    /// The samples per pixel every image is rendered with (None in datasets
    /// made before they were always recorded: the scene's).
    pub samples: Option<u32>,
    pub shard: Shard,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub count: usize,
    #[serde(flatten)]
    pub identity: Identity,
    /// The Blender builds that rendered the images, in the order they were
    /// first used (two builds render the same scene differently: BENCHMARKS.md).
    #[serde(default)]
    pub blender: Vec<String>,
    pub files: BTreeMap<String, String>,
}

/// Writes the manifest of a new dataset folder, or checks that the folder
/// holds this same dataset.
pub(super) fn claim_folder(out: &Path, id: &Identity, count: usize) -> Result<(usize, Vec<String>)> {
    let path = out.join("manifest.json");
    let count = match std::fs::read_to_string(&path) {
        Ok(text) => {
            let old: Manifest = serde_json::from_str(&text)
                .with_context(|| format!("{}: not a tgv-twin dataset manifest", path.display()))?;
            if old.format != DATASET_FORMAT || &old.identity != id {
                bail!(
                    "{} holds another dataset (another spec, seed, jitter, size, scene, run or shard; see {}): \
                     give a new --out",
                    out.display(),
                    path.display()
                );
            }
            (old.count.max(count), old.blender)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => (count, Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    write_manifest(out, id, count.0, &count.1)?;
    Ok(count)
}

pub(super) fn write_manifest(out: &Path, id: &Identity, count: usize, blender: &[String]) -> Result<()> {
    let files = [
        ("images", "images/NNNNNN.png: 8-bit sRGB RGB renders"),
        ("masks", "masks/NNNNNN.png: white where the stage shows through a via, black elsewhere"),
        ("ids", "ids/NNNNNN.png: instance ids, red + 256 × green (0: background); see annotations.json"),
        ("annotations", "annotations.json: COCO instances (RLE masks, bboxes, areas), one image per index"),
        (
            "params",
            "params.jsonl: per image its files, Cycles seed, split, physical parameters and instances",
        ),
        ("contact_sheet", "contact_sheet.png: some images with their instances outlined"),
    ];
    let files = files.iter().chain(&crate::dataset::formats::FILES);
    let manifest = Manifest {
        format: DATASET_FORMAT.into(),
        count,
        identity: id.clone(),
        blender: blender.to_vec(),
        files: files.map(|(k, v)| (k.to_string(), v.to_string())).collect(),
    };
    let path = out.join("manifest.json");
    crate::io_util::write_json(&path, &manifest).with_context(|| format!("writing {}", path.display()))
}

/// Reads `params.jsonl`: the samples whose files are all there.
pub(super) fn read_samples(out: &Path) -> BTreeMap<usize, Sample> {
    std::fs::read_to_string(out.join("params.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Sample>(l).ok())
        .filter(|s| [&s.image, &s.mask, &s.ids].iter().all(|f| out.join(f).is_file()))
        .map(|s| (s.index, s))
        .collect()
}

/// COCO annotations of `samples`, read from their ID passes; also the number
/// of drawn instances that no pixel shows.
fn annotate(out: &Path, samples: &BTreeMap<usize, Sample>) -> Result<(CocoFile, usize)> {
    let mut coco = CocoFile {
        info: serde_json::json!({"description": "tgv-twin synthetic TGV inspection images", "version": DATASET_FORMAT}),
        licenses: coco::licenses(),
        images: Vec::new(),
        annotations: Vec::new(),
        categories: coco::categories(),
    };
    let mut hidden = 0;
    for s in samples.values() {
        let path = out.join(&s.ids);
        let (width, height, regions) = coco::regions(&path)?;
        let by_id: BTreeMap<u32, &Instance> = s.instances.iter().map(|i| (i.id, i)).collect();
        if let Some(stray) = regions.keys().find(|id| !by_id.contains_key(id)) {
            bail!(
                "{}: instance id {stray} is in no record of params.jsonl (a label mismatch)",
                path.display()
            );
        }
        hidden += by_id.keys().filter(|id| !regions.contains_key(id)).count();
        coco.images.push(CocoImage {
            id: coco::image_id(s.index),
            file_name: s.image.clone(),
            ids_file: s.ids.clone(),
            width,
            height,
            split: s.split.clone(),
            license: coco::licenses()[0].id,
        });
        for (id, region) in regions {
            coco.annotations.push(CocoAnnotation {
                id: coco::annotation_id(s.index, id),
                image_id: coco::image_id(s.index),
                category_id: by_id[&id].category.id(),
                segmentation: region.rle,
                area: region.area,
                bbox: region.bbox,
                iscrowd: 0,
            });
        }
    }
    Ok((coco, hidden))
}

/// Writes the index-ordered `params.jsonl`, `annotations.json` and the
/// contact sheet of the samples in `out`.
pub(super) fn write_labels(out: &Path, samples: &BTreeMap<usize, Sample>) -> Result<(usize, usize)> {
    write_atomically(&out.join("params.jsonl"), |w| {
        for s in samples.values() {
            writeln!(w, "{}", serde_json::to_string(s)?)?;
        }
        Ok(())
    })?;
    let (coco, hidden) = annotate(out, samples)?;
    write_atomically(&out.join("annotations.json"), |w| {
        serde_json::to_writer(&mut *w, &coco)?;
        writeln!(w)
    })?;
    crate::dataset::formats::write(out, &coco)
        .with_context(|| format!("writing the labels into {}", out.display()))?;
    crate::dataset::contact_sheet::draw(out, &coco, &out.join("contact_sheet.png"))?;
    Ok((coco.annotations.len(), hidden))
}
