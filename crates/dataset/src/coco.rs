//! COCO instance annotations from ID passes: each instance's region is the
//! set of pixels showing its colour, encoded as COCO's compressed RLE (what
//! `pycocotools.mask.encode` writes), with its bounding box and area.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::draw::Category;
use tgv_render::layout::id_of_pixel;
use tgv_render::{load_rgb, ImageError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rle {
    /// [height, width], as COCO writes it.
    pub size: [u32; 2],
    pub counts: String,
}

/// One instance's pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    pub area: u64,
    /// [x, y, width, height] in pixels.
    pub bbox: [u32; 4],
    pub rle: Rle,
}

/// Every instance's region in an ID pass, by instance id (0, the
/// background, left out).
pub fn regions(ids_png: &Path) -> Result<(u32, u32, BTreeMap<u32, Region>), ImageError> {
    let img = load_rgb(ids_png)?;
    let (w, h) = img.dimensions();
    let ids: Vec<u32> = img.pixels().map(|p| id_of_pixel(p.0)).collect();
    let mut boxes: BTreeMap<u32, (u64, [u32; 4])> = BTreeMap::new();
    for (k, &id) in ids.iter().enumerate() {
        if id == 0 {
            continue;
        }
        let (x, y) = (k as u32 % w, k as u32 / w);
        let e = boxes.entry(id).or_insert((0, [x, y, x, y]));
        e.0 += 1;
        e.1 = [e.1[0].min(x), e.1[1].min(y), e.1[2].max(x), e.1[3].max(y)];
    }
    let regions = boxes
        .into_iter()
        .map(|(id, (area, [x0, y0, x1, y1]))| {
            let mask = |x: u32, y: u32| ids[(y * w + x) as usize] == id;
            let region = Region { area, bbox: [x0, y0, x1 - x0 + 1, y1 - y0 + 1], rle: encode(w, h, mask) };
            (id, region)
        })
        .collect();
    Ok((w, h, regions))
}

/// COCO's compressed RLE of a mask: runs in column-major order starting
/// with a run of zeros, each run written as the difference to the run two
/// before it (from the third on) in 5-bit groups offset by '0' (48), the
/// sixth bit saying another group follows (pycocotools' `rleToString`).
pub fn encode(w: u32, h: u32, mask: impl Fn(u32, u32) -> bool) -> Rle {
    let mut runs: Vec<i64> = Vec::new();
    let (mut current, mut run) = (false, 0i64);
    for x in 0..w {
        for y in 0..h {
            if mask(x, y) != current {
                runs.push(run);
                current = !current;
                run = 0;
            }
            run += 1;
        }
    }
    runs.push(run);
    let mut counts = String::new();
    for i in 0..runs.len() {
        let mut x = if i > 2 { runs[i] - runs[i - 2] } else { runs[i] };
        loop {
            let mut c = (x & 0x1f) as u8;
            x >>= 5;
            let more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            counts.push((c + 48) as char);
            if !more {
                break;
            }
        }
    }
    Rle { size: [h, w], counts }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoImage {
    pub id: u64,
    pub file_name: String,
    /// The ID pass the annotations were read from.
    pub ids_file: String,
    pub width: u32,
    pub height: u32,
    /// "train" or "val".
    pub split: String,
    /// Its entry in the file's `licenses`.
    #[serde(default = "the_license")]
    pub license: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoAnnotation {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u32,
    pub segmentation: Rle,
    pub area: u64,
    pub bbox: [u32; 4],
    pub iscrowd: u8,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoCategory {
    pub id: u32,
    pub name: String,
    pub supercategory: String,
}

/// A COCO `licenses` entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct License {
    pub id: u32,
    pub name: String,
    pub url: String,
}

/// The one license entry: a synthetic dataset's terms are its publisher's to set.
pub fn licenses() -> Vec<License> {
    vec![License {
        id: the_license(),
        name: "unspecified: set by whoever publishes the dataset".into(),
        url: String::new(),
    }]
}

fn the_license() -> u32 {
    1
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CocoFile {
    pub info: serde_json::Value,
    #[serde(default = "licenses")]
    pub licenses: Vec<License>,
    pub images: Vec<CocoImage>,
    pub annotations: Vec<CocoAnnotation>,
    pub categories: Vec<CocoCategory>,
}

pub fn categories() -> Vec<CocoCategory> {
    Category::ALL
        .iter()
        .map(|c| CocoCategory {
            id: c.id(),
            name: c.name().into(),
            supercategory: if *c == Category::Via { "via" } else { "defect" }.into(),
        })
        .collect()
}

/// Image `index`'s COCO id (its index + 1: the same in every shard).
pub fn image_id(index: usize) -> u64 {
    index as u64 + 1
}

/// The id of instance `instance` of image `index`: unique in the whole
/// dataset and the same in every shard, so that merging needs no renumbering.
pub fn annotation_id(index: usize, instance: u32) -> u64 {
    image_id(index) << 16 | u64::from(instance)
}

/// The instance (its id in the ID pass) an annotation id names.
pub fn instance_of(annotation_id: u64) -> u32 {
    (annotation_id & 0xFFFF) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn annotation_ids_name_their_image_and_instance() {
        let id = annotation_id(41, 300);
        assert_eq!((instance_of(id), id >> 16), (300, image_id(41)));
    }

    #[test]
    fn rle_matches_pycocotools() {
        // pycocotools.mask.encode of a 4×3 (h×w) mask, column-major
        // [0,1,1,0, 0,1,1,0, 0,0,0,0]: runs 1,2,2,2,5, the last two
        // written as differences (0, 3): "12203" (checked with pycocotools).
        let mask = [[0, 0, 0], [1, 1, 0], [1, 1, 0], [0, 0, 0]];
        let rle = encode(3, 4, |x, y| mask[y as usize][x as usize] == 1);
        assert_eq!(rle.size, [4, 3]);
        assert_eq!(rle.counts, "12203");
        // Long runs take several 5-bit groups: 1000 zeros then one pixel.
        let rle = encode(1, 1001, |_, y| y == 1000);
        assert_eq!(rle.counts, "Xo01");
    }
}
