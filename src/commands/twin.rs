//! `tgv-twin render` and `tgv-twin histogram`.

use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::geometry::{template_mesh, TgvParams, TgvProfile};
use crate::io_util::write_atomically;
use crate::report::figure::{LineChart, Mark, Series};
use crate::twin::{
    self, Histogram, Physical, RenderJob, Renderer, RendererOptions, SceneSpec, Timeouts, TwinError,
};

/// Reads a parameter file: physical values `{"name": value, …}` (a subset;
/// the rest keep the scene's defaults) or an action `{"action": [a₁, …]}` in [-1, 1].
pub fn read_params(path: &Path, scene: &SceneSpec) -> Result<Physical> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not valid JSON", path.display()))?;
    let Some(object) = value.as_object() else {
        bail!("{}: expected a JSON object of parameter values or {{\"action\": [...]}}", path.display());
    };
    let physical = if let Some(action) = object.get("action") {
        let action: Vec<f64> = serde_json::from_value(action.clone())
            .with_context(|| format!("{}: 'action' must be an array of numbers", path.display()))?;
        scene.physical_from_action(&action).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?
    } else {
        let mut p = Physical::new();
        for (name, v) in object {
            let Some(x) = v.as_f64() else {
                bail!("{}: parameter '{name}' must be a number, got {v}", path.display())
            };
            p.insert(name.clone(), x);
        }
        p
    };
    scene.check_physical(&physical).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let mut full = scene.defaults();
    full.extend(physical);
    Ok(full)
}

#[derive(Debug, Serialize)]
pub struct RenderSummary {
    pub out: PathBuf,
    pub blender: String,
    pub render_s: f64,
    pub wall_s: f64,
    pub params: Physical,
}

impl fmt::Display for RenderSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "wrote {} (Blender {}, render {:.2} s, {:.2} s with start-up)",
            self.out.display(),
            self.blender,
            self.render_s,
            self.wall_s
        )?;
        for (k, v) in &self.params {
            writeln!(f, "  {k:<20} {v:.4}")?;
        }
        Ok(())
    }
}

/// What `render` renders; `None`s are the defaults (the shipped scene,
/// the scene's parameters and samples, `TGV_BLENDER` or `blender`).
#[derive(Debug, Clone)]
pub struct RenderRequest {
    pub blender: Option<PathBuf>,
    /// Where and on what the workers render (default: local, the scene's device).
    pub backend: crate::twin::Backend,
    pub scene: Option<PathBuf>,
    pub mesh: PathBuf,
    pub params: Option<PathBuf>,
    pub out: PathBuf,
    pub seed: u64,
    pub samples: Option<u32>,
    pub timeouts: Timeouts,
}

/// Starts one worker, renders once, shuts it down. A stop request stops
/// Blender and writes nothing.
pub fn render(req: &RenderRequest) -> Result<RenderSummary> {
    let started = Instant::now();
    let scene_path = req.scene.clone().unwrap_or_else(twin::default_scene);
    let scene = SceneSpec::load(&scene_path)?;
    let params = match &req.params {
        Some(p) => read_params(p, &scene)?,
        None => scene.defaults(),
    };
    let name = req.out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    if !name.ends_with(".png") || name.starts_with('.') {
        bail!("{}: the output must be a .png file", req.out.display());
    }
    let dir = req.out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")).to_path_buf();
    // Blender writes a temporary name; the rename makes the output appear whole.
    let partial = format!("{}.rendering.png", name.trim_end_matches(".png"));
    let blender = twin::resolve_blender(req.blender.as_deref());
    let opts = RendererOptions::new(&blender, &scene_path, &req.mesh, &dir)
        .timeouts(req.timeouts)
        .backend(req.backend.clone());
    let job = RenderJob { samples: req.samples, ..RenderJob::new(params, &partial, req.seed) };
    let (rendered, hello) = match Renderer::render_once(&opts, job) {
        Err(TwinError::Interrupted) => bail!("interrupted: Blender stopped, nothing written"),
        r => r?,
    };
    std::fs::rename(&rendered.path, &req.out)
        .with_context(|| format!("moving the render to {}", req.out.display()))?;
    Ok(RenderSummary {
        out: req.out.clone(),
        blender: hello.blender,
        render_s: rendered.render_s,
        wall_s: started.elapsed().as_secs_f64(),
        params: rendered.applied,
    })
}

#[derive(Debug, Serialize)]
pub struct HistogramSummary {
    pub image: PathBuf,
    pub width: u32,
    pub height: u32,
    pub channel_means: [f64; 3],
    /// The image's noise, standard deviation in 8-bit levels (`twin::noise::estimate_noise`).
    pub noise_estimate: f64,
    /// KL(target ‖ image) and the reward −KL, when a target is given.
    pub kl_from_target: Option<f64>,
    pub reward: Option<f64>,
    pub bins: Vec<f64>,
}

impl fmt::Display for HistogramSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{}: {} × {} pixels, 768 bins (R, G, B × 256)",
            self.image.display(),
            self.width,
            self.height
        )?;
        let [r, g, b] = self.channel_means;
        write!(f, "  mean R {r:.2}  G {g:.2}  B {b:.2} (8-bit)")?;
        write!(f, "\n  noise {:.2} levels (standard deviation, 8-bit)", self.noise_estimate)?;
        if let (Some(kl), Some(reward)) = (self.kl_from_target, self.reward) {
            write!(f, "\n  KL(target ‖ image) {kl:.6}   reward {reward:.6}")?;
        }
        Ok(())
    }
}

/// What `histogram` reads: an image, optionally a target and a plot to write.
#[derive(Debug, Clone)]
pub struct HistogramRequest {
    pub image: PathBuf,
    pub target: Option<PathBuf>,
    pub plot: Option<PathBuf>,
}

/// The 768-bin histogram of `image`, optionally the KL from a target, and a plot.
pub fn histogram(req: &HistogramRequest) -> Result<HistogramSummary> {
    let (image, target, plot) = (req.image.as_path(), req.target.as_deref(), req.plot.as_deref());
    let rgb = twin::load_rgb(image)?;
    let h = Histogram::of_rgb(&rgb);
    let target_h = target.map(Histogram::of_file).transpose()?;
    let kl = target_h.as_ref().map(|q| q.kl_from(&h));
    if let Some(plot) = plot {
        let mut series: Vec<Series> = ["red", "green", "blue"]
            .iter()
            .enumerate()
            .map(|(c, name)| Series {
                name: format!(
                    "{name} ({})",
                    image.file_name().map_or("image".into(), |n| n.to_string_lossy())
                ),
                points: (0..256).map(|i| (i as f64, h.0[256 * c + i])).collect(),
                mark: Mark::Line,
            })
            .collect();
        if let Some(q) = &target_h {
            series.extend(["red", "green", "blue"].iter().enumerate().map(|(c, name)| Series {
                name: format!("{name} (target)"),
                points: (0..256).map(|i| (i as f64, q.0[256 * c + i])).collect(),
                mark: Mark::Dots,
            }));
        }
        let title = match kl {
            Some(kl) => format!("RGB histogram, KL(target ‖ image) = {kl:.4}"),
            None => "RGB histogram".into(),
        };
        LineChart {
            title,
            x_label: "8-bit value".into(),
            y_label: "fraction of the 3·pixels values".into(),
            series,
        }
        .write_png(plot, (1000, 600))?;
    }
    Ok(HistogramSummary {
        image: image.to_owned(),
        width: rgb.width(),
        height: rgb.height(),
        channel_means: h.channel_means(),
        noise_estimate: twin::noise::estimate_noise(&rgb),
        kl_from_target: kl,
        reward: kl.map(|k| -k),
        bins: h.0,
    })
}

/// A copy of scene `src` in folder `out` at another render size and sample
/// count (0 keeps the scene's own). A copy at another count renders
/// everything at it: its `search_samples` is dropped.
pub fn scene_at_size(src: &Path, out: &Path, resolution: (u32, u32), samples: u32) -> Result<PathBuf> {
    let mut v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(src).with_context(|| format!("reading {}", src.display()))?,
    )?;
    if resolution.0 > 0 {
        v["render"]["resolution_x"] = resolution.0.into();
        v["render"]["resolution_y"] = resolution.1.into();
    }
    if samples > 0 {
        v["render"]["samples"] = samples.into();
        if let Some(render) = v["render"].as_object_mut() {
            render.remove("search_samples");
        }
    }
    let path = out.join(src.file_name().context("scene file name")?);
    std::fs::write(&path, serde_json::to_string_pretty(&v)?)?;
    crate::twin::SceneSpec::load(&path)?;
    Ok(path)
}

/// Scene `src` with `pins` held ([`SceneSpec::pin`]), checked before anything is written.
pub fn pinned_spec(src: &Path, pins: &[twin::Pin]) -> Result<SceneSpec> {
    SceneSpec::load(src)?.pinning(pins).with_context(|| format!("{}: --pin", src.display()))
}

/// `spec` written into folder `out` as `<src's stem>_pinned.json` (so never
/// over `src`), where it pins anything; `src` itself where it does not.
pub fn write_pinned(spec: &SceneSpec, src: &Path, out: &Path) -> Result<PathBuf> {
    if spec.pinned.is_empty() {
        return Ok(src.to_owned());
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let stem = src.file_stem().context("scene file name")?.to_string_lossy();
    let path = out.join(format!("{stem}_pinned.json"));
    spec.write_effective(&path).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// The scene a search or a training renders: [`scene_at_size`] at
/// `samples`, or at the scene's `search_samples` where that is 0.
pub fn search_scene(src: &Path, out: &Path, resolution: (u32, u32), samples: u32) -> Result<PathBuf> {
    let samples = match samples {
        0 => crate::twin::SceneSpec::load(src)?.render.search_samples(),
        n => n,
    };
    scene_at_size(src, out, resolution, samples)
}

/// The given mesh, or the paper's via written to `dir/via.obj` (the default where none is given).
pub(crate) fn mesh_or_paper_via(mesh: Option<&Path>, dir: &Path) -> Result<PathBuf> {
    match mesh {
        Some(m) => Ok(m.to_owned()),
        None => {
            let m = dir.join("via.obj");
            write_paper_via(&m)?;
            Ok(m)
        }
    }
}

/// Writes the paper's via as the twin's mesh (the default where none is given).
pub fn write_paper_via(path: &Path) -> Result<()> {
    template_mesh(&TgvProfile::new(TgvParams::default())?, 64, 8).write(path)?;
    Ok(())
}

/// [`strip`] of images in memory.
pub(crate) fn strip_images(loaded: &[image::RgbImage], out: &Path) -> Result<()> {
    let height = loaded.iter().map(|i| i.height()).min().unwrap_or(1);
    let scaled: Vec<image::RgbImage> = loaded
        .iter()
        .map(|i| {
            let w = (i.width() as f64 * height as f64 / i.height() as f64).round().max(1.0) as u32;
            image::imageops::resize(i, w, height, image::imageops::FilterType::Triangle)
        })
        .collect();
    let gap = 4;
    let width = scaled.iter().map(|i| i.width() + gap).sum::<u32>() - gap;
    let mut canvas = image::RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    let mut x = 0;
    for i in &scaled {
        image::imageops::overlay(&mut canvas, i, x as i64, 0);
        x += i.width() + gap;
    }
    write_atomically(out, |w| canvas.write_to(w, image::ImageFormat::Png).map_err(std::io::Error::other))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn search_samples_default_to_the_samples_and_a_copy_at_other_samples_drops_them() {
        let dir = tempfile::tempdir().unwrap();
        let copy = scene_at_size(&crate::twin::default_scene(), dir.path(), (0, 0), 8).unwrap();
        let render = SceneSpec::load(&copy).unwrap().render;
        assert_eq!((render.samples, render.search_samples, render.search_samples()), (8, None, 8));
        let search = search_scene(&crate::twin::default_scene(), dir.path(), (64, 48), 0).unwrap();
        let render = SceneSpec::load(&search).unwrap().render;
        assert_eq!((render.resolution_x, render.samples, render.search_samples()), (64, 16, 16));
    }
}
