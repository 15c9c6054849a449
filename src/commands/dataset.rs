//! `tgv-twin dataset merge`: joins the folders of `generate --shard K/N`
//! into one dataset, as if it had been rendered unsharded. Image and
//! annotation ids are the same in every shard by construction
//! (`dataset::coco::image_id`, `annotation_id`), so merging renumbers nothing;
//! it checks that the shards are one dataset's and that none is missing.

use std::collections::BTreeMap;
use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::dataset_folder::{read_samples, write_manifest, Manifest, Sample, Shard, DATASET_FORMAT};
use crate::dataset::CocoFile;
use crate::io_util::write_atomically;

#[derive(Debug, Clone)]
pub struct MergeOptions {
    pub shards: Vec<PathBuf>,
    pub out: PathBuf,
}

#[derive(Debug, Serialize)]
pub struct MergeSummary {
    pub out: PathBuf,
    pub shards: usize,
    pub images: usize,
    pub annotations: usize,
}

impl fmt::Display for MergeSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: {} shards merged, {} images, {} COCO annotations",
            self.out.display(),
            self.shards,
            self.images,
            self.annotations
        )
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{}: not what tgv-twin generate writes", path.display()))
}

/// A hard link where the file system allows, else a copy.
fn place(from: &Path, to: &Path) -> Result<()> {
    if std::fs::hard_link(from, to).is_err() {
        std::fs::copy(from, to).with_context(|| format!("copying {} to {}", from.display(), to.display()))?;
    }
    Ok(())
}

/// The shards by index, each of the same dataset and all N of them there.
fn check_shards<'a>(shards: &'a [PathBuf], manifests: &[Manifest]) -> Result<BTreeMap<usize, &'a PathBuf>> {
    let first = &shards[0];
    let n = manifests[0].identity.shard.count;
    let mut seen = BTreeMap::new();
    for (dir, m) in shards.iter().zip(manifests) {
        let mut id = m.identity.clone();
        id.shard = manifests[0].identity.shard;
        if m.format != DATASET_FORMAT || id != manifests[0].identity || m.count != manifests[0].count {
            bail!("{} is a shard of another dataset than {}", dir.display(), first.display());
        }
        if let Some(other) = seen.insert(m.identity.shard.index, dir) {
            bail!("{} and {} are both shard {}/{n}", other.display(), dir.display(), m.identity.shard.index);
        }
    }
    if let Some(k) = (1..=n).find(|k| !seen.contains_key(k)) {
        bail!("shard {k}/{n} is not among the folders given: render it (generate --shard {k}/{n}) and merge again");
    }
    Ok(seen)
}

pub fn merge(opts: &MergeOptions) -> Result<MergeSummary> {
    if opts.shards.is_empty() {
        bail!("give the shards' folders to merge");
    }
    let manifests: Vec<Manifest> =
        opts.shards.iter().map(|d| read_json(&d.join("manifest.json"))).collect::<Result<_>>()?;
    let n = manifests[0].identity.shard.count;
    let seen = check_shards(&opts.shards, &manifests)?;
    let count = manifests[0].count;
    let mut samples: BTreeMap<usize, (Sample, &PathBuf)> = BTreeMap::new();
    let mut coco: Option<CocoFile> = None;
    for dir in &opts.shards {
        for (i, s) in read_samples(dir) {
            samples.insert(i, (s, dir));
        }
        let part: CocoFile = read_json(&dir.join("annotations.json"))?;
        match &mut coco {
            None => coco = Some(part),
            Some(c) => {
                c.images.extend(part.images);
                c.annotations.extend(part.annotations);
            }
        }
    }
    if let Some(i) = (0..count).find(|i| !samples.contains_key(i)) {
        let k = i % n + 1;
        bail!(
            "image {i} of {count} is missing from shard {k}/{n} ({}): finish that shard first",
            seen[&k].display()
        );
    }
    let mut coco = coco.expect("at least one shard");
    coco.images.sort_by_key(|im| im.id);
    coco.annotations.sort_by_key(|a| a.id);
    if coco.images.len() != count || coco.annotations.windows(2).any(|w| w[0].id == w[1].id) {
        bail!("the shards' annotations.json do not hold each image once: rerun generate in each shard to rewrite them");
    }
    let annotations = coco.annotations.len();
    super::reconstruct::write_all_or_nothing(&opts.out, |staging| {
        for dir in ["images", "masks", "ids"] {
            std::fs::create_dir_all(staging.join(dir))?;
        }
        for (s, dir) in samples.values() {
            for file in [&s.image, &s.mask, &s.ids] {
                place(&dir.join(file), &staging.join(file))?;
            }
        }
        write_atomically(&staging.join("params.jsonl"), |w| {
            for (s, _) in samples.values() {
                writeln!(w, "{}", serde_json::to_string(s)?)?;
            }
            Ok(())
        })?;
        write_atomically(&staging.join("annotations.json"), |w| {
            serde_json::to_writer(&mut *w, &coco)?;
            writeln!(w)
        })?;
        let mut id = manifests[0].identity.clone();
        id.shard = Shard::default();
        let mut builds: Vec<String> = Vec::new();
        for b in manifests.iter().flat_map(|m| &m.blender) {
            if !builds.contains(b) {
                builds.push(b.clone());
            }
        }
        write_manifest(staging, &id, count, &builds)?;
        crate::dataset::formats::write(staging, &coco).context("writing the merged labels")?;
        crate::dataset::contact_sheet::draw(staging, &coco, &staging.join("contact_sheet.png"))?;
        Ok(())
    })?;
    Ok(MergeSummary { out: opts.out.clone(), shards: opts.shards.len(), images: count, annotations })
}
