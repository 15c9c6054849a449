//! A dataset's contact sheet: a few of its images, each instance outlined in
//! its category's colour, with a legend, so a person checks the labels at a
//! glance. Images with the most defects come first.

use std::path::Path;

use image::{imageops, Rgb, RgbImage};
use plotters::prelude::*;

use crate::coco::{self, CocoFile};
use crate::Category;
use tgv_render::layout::id_of_pixel;
use tgv_report::figure::{render_png, FigureError};

const TILE: (u32, u32) = (400, 300);
const COLUMNS: u32 = 3;
const ROWS: u32 = 2;
const CAPTION: u32 = 22;
const LEGEND: u32 = 64;

fn colour(c: Category) -> [u8; 3] {
    match c {
        Category::Via => [60, 200, 255],
        Category::MissingVia => [255, 60, 60],
        Category::OversizeVia => [255, 160, 0],
        Category::UndersizeVia => [200, 80, 255],
        Category::MisplacedVia => [255, 255, 0],
        Category::CloggedVia => [255, 120, 200],
        Category::ChippedRim => [255, 255, 255],
        Category::RadialCrack => [0, 90, 255],
        Category::Debris => [0, 255, 120],
        Category::Scratch => [140, 255, 0],
    }
}

/// One tile: the image scaled to fit, outlines drawn at the tile's scale
/// from the ID pass (its pixels on an instance's edge take its colour).
fn tile(dataset: &Path, coco: &CocoFile, image: usize) -> Result<RgbImage, FigureError> {
    let img = &coco.images[image];
    let io = |path: &Path, e: image::ImageError| FigureError::Io {
        path: path.to_owned(),
        source: std::io::Error::other(e.to_string()),
    };
    let path = dataset.join(&img.file_name);
    let picture = image::open(&path).map_err(|e| io(&path, e))?.to_rgb8();
    let ids_path = dataset.join(&img.ids_file);
    let ids = image::open(&ids_path).map_err(|e| io(&ids_path, e))?.to_rgb8();
    let s = (TILE.0 as f64 / img.width as f64).min(TILE.1 as f64 / img.height as f64);
    let (w, h) = ((img.width as f64 * s) as u32, (img.height as f64 * s) as u32);
    let mut out = imageops::resize(&picture, w, h, imageops::FilterType::Triangle);
    let id_at = |x: u32, y: u32| {
        let (sx, sy) = (((x as f64 + 0.5) / s) as u32, ((y as f64 + 0.5) / s) as u32);
        id_of_pixel(ids.get_pixel(sx.min(img.width - 1), sy.min(img.height - 1)).0)
    };
    let category: std::collections::BTreeMap<u32, Category> = coco
        .annotations
        .iter()
        .filter(|a| a.image_id == img.id)
        .filter_map(|a| Some((coco::instance_of(a.id), Category::from_id(a.category_id)?)))
        .collect();
    for y in 0..h {
        for x in 0..w {
            let id = id_at(x, y);
            let Some(&c) = category.get(&id) else { continue };
            let edge = x == 0
                || y == 0
                || x + 1 == w
                || y + 1 == h
                || [(x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)].iter().any(|&(a, b)| id_at(a, b) != id);
            if edge {
                out.put_pixel(x, y, Rgb(colour(c)));
            }
        }
    }
    Ok(out)
}

/// Draws the contact sheet of the dataset in `dataset` to `path`.
pub fn draw(dataset: &Path, coco: &CocoFile, path: &Path) -> Result<(), FigureError> {
    let defects = |i: usize| {
        coco.annotations
            .iter()
            .filter(|a| a.image_id == coco.images[i].id && a.category_id != Category::Via.id())
            .count()
    };
    let mut order: Vec<usize> = (0..coco.images.len()).collect();
    order.sort_by_key(|&i| (std::cmp::Reverse(defects(i)), i));
    order.truncate((COLUMNS * ROWS) as usize);
    let tiles: Vec<(String, RgbImage)> = order
        .iter()
        .map(|&i| {
            Ok((format!("{} ({} defects)", coco.images[i].file_name, defects(i)), tile(dataset, coco, i)?))
        })
        .collect::<Result<_, FigureError>>()?;
    let columns = (tiles.len() as u32).clamp(1, COLUMNS);
    let rows = (tiles.len() as u32).div_ceil(COLUMNS).max(1);
    let size = (columns.max(2) * TILE.0, rows * (TILE.1 + CAPTION) + LEGEND);
    render_png(path, size, |root| {
        for (k, (caption, picture)) in tiles.iter().enumerate() {
            let (x0, y0) = ((k as u32 % COLUMNS) * TILE.0, (k as u32 / COLUMNS) * (TILE.1 + CAPTION));
            root.draw(&Text::new(caption.clone(), (x0 as i32 + 4, y0 as i32 + 3), ("sans-serif", 15)))?;
            for (x, y, p) in picture.enumerate_pixels() {
                root.draw_pixel(((x0 + x) as i32, (y0 + CAPTION + y) as i32), &RGBColor(p[0], p[1], p[2]))?;
            }
        }
        let (mut x, mut y) = (8, (rows * (TILE.1 + CAPTION) + 8) as i32);
        for c in Category::ALL {
            let advance = 30 + 9 * c.name().len() as i32;
            if x + advance > size.0 as i32 {
                (x, y) = (8, y + 26);
            }
            let [r, g, b] = colour(c);
            root.draw(&Rectangle::new([(x, y), (x + 16, y + 16)], RGBColor(r, g, b).filled()))?;
            root.draw(&Rectangle::new([(x, y), (x + 16, y + 16)], BLACK.stroke_width(1)))?;
            root.draw(&Text::new(c.name(), (x + 22, y), ("sans-serif", 15)))?;
            x += advance;
        }
        Ok(())
    })
}
