//! PNG line charts with a title, labelled axes and a legend (plotters, bitmap
//! backend). Text needs a TrueType font: DejaVu Sans from the system
//! (`fonts-dejavu-core`, which scripts/setup installs) or `TGV_FONT=path.ttf`.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;

use tgv_metrology::io_util::write_atomically;

#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    #[error(
        "no TrueType font for figures: install fonts-dejavu-core (scripts/setup does) or set TGV_FONT=/path/to/font.ttf ({0})"
    )]
    NoFont(String),
    #[error("{}: drawing the figure: {message}", path.display())]
    Draw { path: PathBuf, message: String },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
}

const FONT_CANDIDATES: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers the font once per process; later calls return the first result.
fn ensure_font() -> Result<(), FigureError> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<String> = std::env::var("TGV_FONT")
            .into_iter()
            .chain(FONT_CANDIDATES.iter().map(|s| s.to_string()))
            .collect();
        let path = candidates.iter().find(|p| Path::new(p).is_file()).ok_or_else(|| candidates.join(", "))?;
        let bytes = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;
        // plotters keeps fonts for the life of the process.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{path}: not a usable TrueType font"))
    })
    .clone()
    .map_err(FigureError::NoFont)
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy)]
pub enum Mark {
    Line,
    Dots,
    LineAndDots,
}

#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub mark: Mark,
}

#[derive(Debug, Clone)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// Matplotlib's tab10, grey first: ten series before a colour repeats.
const COLOURS: [RGBColor; 10] = [
    RGBColor(120, 120, 120),
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// A chart whose values are all positive and span more than this ratio has a
/// log y axis: a convergence from a distance of 500 to 0.05 is a flat line
/// at zero on a linear one.
const LOG_AXIS_SPAN: f64 = 100.0;

impl LineChart {
    /// Draws the chart to a PNG of `size` pixels, atomically.
    pub fn write_png(&self, path: &Path, size: (u32, u32)) -> Result<(), FigureError> {
        let (mut x0, mut x1, mut y0, mut y1) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for (x, y) in self.finite_points() {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
        // No finite point yet (a first update that ended no episode): an empty frame.
        if !x0.is_finite() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if !(x0 < x1) {
            (x0, x1) = (x0 - 1.0, x0 + 1.0);
        }
        if !(y0 < y1) {
            (y0, y1) = (y0 - 1.0, y0 + 1.0);
        }
        let log = y0 > 0.0 && y1 / y0 > LOG_AXIS_SPAN;
        let pad = 0.05 * (y1 - y0);
        render_png(path, size, |root| {
            let mut builder = ChartBuilder::on(root);
            builder
                .caption(&self.title, ("sans-serif", 22))
                .margin(12)
                .x_label_area_size(48)
                .y_label_area_size(64);
            if log {
                let chart = builder.build_cartesian_2d(x0..x1, (y0 / 1.3..y1 * 1.3).log_scale())?;
                self.draw(chart, x1 - x0, &format!("{} (log)", self.y_label))
            } else {
                let chart = builder.build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))?;
                self.draw(chart, x1 - x0, &self.y_label)
            }
        })
    }

    fn finite_points(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|(x, y)| x.is_finite() && y.is_finite())
    }

    /// The mesh, the series and the legend, on a linear or a log y axis.
    fn draw<'a, 'b: 'a, Y>(
        &self,
        mut chart: ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, Y>>,
        x_span: f64,
        y_label: &str,
    ) -> DrawResult
    where
        Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
    {
        // Steps, renders and 8-bit values are whole numbers: no ".0" on their ticks.
        let whole = |x: &f64| {
            if x_span >= 20.0 {
                format!("{x:.0}")
            } else {
                format!("{x:.3}").trim_end_matches('0').trim_end_matches('.').to_string()
            }
        };
        chart
            .configure_mesh()
            .x_label_formatter(&whole)
            .x_desc(&self.x_label)
            .y_desc(y_label)
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 16))
            .draw()?;
        for (i, s) in self.series.iter().enumerate() {
            let colour = COLOURS[i % COLOURS.len()];
            let pts = s.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite());
            let anchor = match s.mark {
                Mark::Line | Mark::LineAndDots => {
                    chart.draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))?
                }
                Mark::Dots => chart.draw_series(pts.clone().map(|p| Circle::new(p, 2, colour.filled())))?,
            };
            anchor
                .label(&s.name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(3)));
            if let Mark::LineAndDots = s.mark {
                chart.draw_series(pts.map(|p| Circle::new(p, 3, colour.filled())))?;
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperMiddle)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
        Ok(())
    }
}

/// A bar chart of named values (the paper's Fig. 5: KL per stage).
#[derive(Debug, Clone)]
pub struct BarChart {
    pub title: String,
    pub y_label: String,
    pub bars: Vec<(String, f64)>,
}

impl BarChart {
    pub fn write_png(&self, path: &Path, size: (u32, u32)) -> Result<(), FigureError> {
        let top =
            self.bars.iter().map(|b| b.1).filter(|v| v.is_finite()).fold(0.0, f64::max).max(1e-12) * 1.15;
        let n = self.bars.len().max(1);
        render_png(path, size, |root| {
            let mut chart = ChartBuilder::on(root)
                .caption(&self.title, ("sans-serif", 22))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(0.0..n as f64, 0.0..top)?;
            let label = centred_labels(self.bars.iter().map(|b| b.0.clone()).collect());
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(2 * n + 1)
                .x_label_formatter(&label)
                .y_desc(&self.y_label)
                .label_style(("sans-serif", 14))
                .axis_desc_style(("sans-serif", 16))
                .draw()?;
            chart.draw_series(self.bars.iter().enumerate().map(|(i, (_, v))| {
                let colour = COLOURS[(i + 1) % COLOURS.len()];
                Rectangle::new([(i as f64 + 0.2, 0.0), (i as f64 + 0.8, v.max(0.0))], colour.filled())
            }))?;
            chart.draw_series(self.bars.iter().enumerate().map(|(i, (_, v))| {
                Text::new(format!("{v:.4}"), (i as f64 + 0.3, v.max(0.0) + 0.02 * top), ("sans-serif", 14))
            }))?;
            Ok(())
        })
    }
}

/// A tick formatter that writes `names[i]` under the centre of bar i (the
/// half-integer i + 0.5) and nothing elsewhere.
fn centred_labels(names: Vec<String>) -> impl Fn(&f64) -> String {
    move |x: &f64| {
        let i = x.floor() as usize;
        if (x - x.floor() - 0.5).abs() < 1e-6 && i < names.len() {
            names[i].clone()
        } else {
            String::new()
        }
    }
}

/// Groups of bars on a log scale, one bar per series in each group, with a
/// dashed threshold line (the identifiability figure: the unresolvable error
/// of each parameter under each reward, against the 5 % tolerance).
#[derive(Debug, Clone)]
pub struct GroupedBars {
    pub title: String,
    pub y_label: String,
    pub groups: Vec<String>,
    /// (name, one value per group); values are clamped to the axis: one at
    /// or below its floor (a profile's rise of zero or less) is an outlined
    /// stub marked "≤ floor", an infinite one reaches the top, NaN draws nothing.
    pub series: Vec<(String, Vec<f64>)>,
    pub threshold: Option<(String, f64)>,
    /// The axis spans [low, high].
    pub range: (f64, f64),
}

impl GroupedBars {
    pub fn write_png(&self, path: &Path, size: (u32, u32)) -> Result<(), FigureError> {
        let (low, high) = self.range;
        let n = self.groups.len().max(1);
        let k = self.series.len().max(1);
        render_png(path, size, |root| {
            let mut chart = ChartBuilder::on(root)
                .caption(&self.title, ("sans-serif", 22))
                .margin(12)
                .x_label_area_size(90)
                .y_label_area_size(70)
                .build_cartesian_2d(0.0..n as f64, (low..high).log_scale())?;
            let label = centred_labels(self.groups.clone());
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(2 * n + 1)
                .x_label_formatter(&label)
                .x_label_style(("sans-serif", 13).into_font().transform(FontTransform::Rotate90))
                .y_desc(&self.y_label)
                .label_style(("sans-serif", 14))
                .axis_desc_style(("sans-serif", 16))
                .draw()?;
            let width = 0.8 / k as f64;
            for (s, (name, values)) in self.series.iter().enumerate() {
                let colour = COLOURS[(s + 1) % COLOURS.len()];
                let x = |g: usize| g as f64 + 0.1 + s as f64 * width;
                let shown = values.iter().enumerate().filter(|(_, v)| !v.is_nan() && **v > low);
                chart
                    .draw_series(shown.map(|(g, v)| {
                        let top = if v.is_finite() { v.min(high) } else { high };
                        Rectangle::new([(x(g), low), (x(g) + width * 0.9, top)], colour.filled())
                    }))?
                    .label(name)
                    .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], colour.filled()));
                // At or below the floor: a stub, so that it does not read as missing.
                let stub = low * (high / low).powf(0.03);
                let floored: Vec<usize> = (0..values.len()).filter(|&g| values[g] <= low).collect();
                chart.draw_series(floored.iter().map(|&g| {
                    Rectangle::new([(x(g), low), (x(g) + width * 0.9, stub)], colour.stroke_width(2))
                }))?;
                chart.draw_series(floored.iter().map(|&g| {
                    Text::new(
                        format!("≤ {low}"),
                        (x(g) + 0.2 * width, stub * (high / low).powf(0.07)),
                        ("sans-serif", 13),
                    )
                }))?;
            }
            if let Some((name, t)) = &self.threshold {
                let t = *t;
                chart
                    .draw_series(DashedLineSeries::new(
                        [(0.0, t), (n as f64, t)],
                        8,
                        5,
                        BLACK.stroke_width(2),
                    ))?
                    .label(name)
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLACK.stroke_width(2)));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()?;
            Ok(())
        })
    }
}

pub(crate) type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// Places seen from above, each a disc coloured by a value on a blue → red
/// scale with a colour bar (the array map: vias by waist diameter); crosses
/// mark places without a value.
#[derive(Debug, Clone)]
pub struct MapChart {
    pub title: String,
    pub value_label: String,
    /// (x, y, value); a NaN value is drawn as a cross.
    pub places: Vec<(f64, f64, f64)>,
    /// Disc radius in data units (half the pitch fills the cells).
    pub radius: f64,
    /// The colour scale spans at least this much around the values' middle,
    /// so that values within a measurement's noise look alike, not red and blue.
    pub min_span: f64,
}

/// Blue (0) through white (0.5) to red (1).
fn diverging(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    let mix = |a: f64, b: f64, u: f64| (a + (b - a) * u).round() as u8;
    if t < 0.5 {
        let u = t / 0.5;
        RGBColor(mix(33.0, 247.0, u), mix(102.0, 247.0, u), mix(172.0, 247.0, u))
    } else {
        let u = (t - 0.5) / 0.5;
        RGBColor(mix(247.0, 178.0, u), mix(247.0, 24.0, u), mix(247.0, 43.0, u))
    }
}

impl MapChart {
    pub fn write_png(&self, path: &Path, size: (u32, u32)) -> Result<(), FigureError> {
        let fold = |f: fn(&(f64, f64, f64)) -> f64| {
            self.places
                .iter()
                .map(f)
                .filter(|v| v.is_finite())
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| (l.min(v), h.max(v)))
        };
        let ((x0, x1), (y0, y1), (v0, v1)) = (fold(|p| p.0), fold(|p| p.1), fold(|p| p.2));
        let r = self.radius;
        let (v0, v1) = if v0.is_finite() {
            let (mid, half) = (0.5 * (v0 + v1), 0.5 * (v1 - v0).max(self.min_span));
            (mid - half, mid + half)
        } else {
            (0.0, 1.0)
        };
        render_png(path, size, |root| {
            let (plot, bar) = root.split_horizontally(size.0 - 150);
            let mut chart = ChartBuilder::on(&plot)
                .caption(&self.title, ("sans-serif", 22))
                .margin(12)
                .x_label_area_size(48)
                .y_label_area_size(64)
                .build_cartesian_2d((x0 - 2.0 * r)..(x1 + 2.0 * r), (y0 - 2.0 * r)..(y1 + 2.0 * r))?;
            chart
                .configure_mesh()
                .x_desc("x (µm)")
                .y_desc("y (µm)")
                .label_style(("sans-serif", 14))
                .draw()?;
            let scale = plot.get_pixel_range().0.len() as f64 / (x1 - x0 + 4.0 * r);
            let px = ((r * scale).round() as i32).max(3);
            for &(x, y, v) in &self.places {
                if v.is_finite() {
                    let c = diverging((v - v0) / (v1 - v0));
                    chart.draw_series(std::iter::once(Circle::new((x, y), px, c.filled())))?;
                    chart.draw_series(std::iter::once(Circle::new((x, y), px, BLACK.stroke_width(1))))?;
                } else {
                    chart.draw_series(std::iter::once(Cross::new((x, y), px, BLACK.stroke_width(2))))?;
                }
            }
            // The colour bar: the value scale, top = largest.
            let mut legend = ChartBuilder::on(&bar)
                .margin_top(60)
                .margin_bottom(60)
                .margin_right(70)
                .y_label_area_size(0)
                .right_y_label_area_size(60)
                .caption(&self.value_label, ("sans-serif", 14))
                .build_cartesian_2d(0.0..1.0, v0..v1)?;
            legend
                .configure_mesh()
                .disable_x_mesh()
                .disable_y_mesh()
                .disable_x_axis()
                .label_style(("sans-serif", 12))
                .draw()?;
            let steps = 100;
            legend.draw_series((0..steps).map(|k| {
                let (a, b) = (
                    v0 + (v1 - v0) * k as f64 / steps as f64,
                    v0 + (v1 - v0) * (k + 1) as f64 / steps as f64,
                );
                Rectangle::new([(0.0, a), (1.0, b)], diverging(k as f64 / (steps - 1) as f64).filled())
            }))?;
            Ok(())
        })
    }
}

/// Draws on a white bitmap of `size` and saves it as PNG, atomically.
pub fn render_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> DrawResult,
) -> Result<(), FigureError> {
    ensure_font()?;
    let mut buffer = vec![0u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, size).into_drawing_area();
        let drawn: DrawResult = (|| {
            root.fill(&WHITE)?;
            draw(&root)?;
            root.present()?;
            Ok(())
        })();
        drawn.map_err(|e| FigureError::Draw { path: path.to_owned(), message: e.to_string() })?;
    }
    save_png(path, size, buffer)
}

/// Encodes an RGB buffer of `size` as PNG and writes it atomically.
fn save_png(path: &Path, size: (u32, u32), buffer: Vec<u8>) -> Result<(), FigureError> {
    let image = image::RgbImage::from_raw(size.0, size.1, buffer).expect("buffer has the image's size");
    write_atomically(path, |out| image.write_to(out, image::ImageFormat::Png).map_err(std::io::Error::other))
        .map_err(|source| FigureError::Io { path: path.to_owned(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A value at or below the axis's floor leaves a stub in its series'
    /// colour (it is not missing); NaN leaves nothing.
    #[test]
    fn grouped_bars_show_a_floored_value_and_skip_nan() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.png");
        GroupedBars {
            title: "t".into(),
            y_label: "y".into(),
            groups: vec!["floored".into(), "missing".into()],
            series: vec![("s".into(), vec![-0.08, f64::NAN])],
            threshold: None,
            range: (1e-2, 1e2),
        }
        .write_png(&path, (600, 400))
        .unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        let RGBColor(r, g, b) = COLOURS[1];
        // The rows with the colour in them, over columns `xs`.
        let rows = |xs: std::ops::Range<u32>| {
            (0..img.height()).filter(|&y| xs.clone().any(|x| img.get_pixel(x, y).0 == [r, g, b])).count()
        };
        let half = img.width() / 2;
        assert!(rows(0..half) >= 5, "the floored value's stub, some pixels tall");
        assert_eq!(rows(half..img.width()), 0, "nothing for NaN");
    }

    #[test]
    fn charts_without_finite_points_draw_an_empty_frame() {
        let dir = tempfile::tempdir().unwrap();
        for points in [vec![], vec![(8.0, f64::NAN)], vec![(8.0, -3.0)]] {
            let path = dir.path().join("c.png");
            LineChart {
                title: "t".into(),
                x_label: "x".into(),
                y_label: "y".into(),
                series: vec![Series { name: "s".into(), points, mark: Mark::LineAndDots }],
            }
            .write_png(&path, (200, 150))
            .unwrap();
            assert_eq!(image::open(&path).unwrap().width(), 200);
        }
    }

    #[test]
    fn positive_values_spanning_decades_get_a_log_axis() {
        let dir = tempfile::tempdir().unwrap();
        // 1.58, the geometric mean of 50 and 0.05: the middle of a log axis,
        // 3 % above the bottom of a linear one.
        let row_of_the_middle_dot = |top: f64| {
            let path = dir.path().join("c.png");
            let series = vec![
                Series { name: "ends".into(), points: vec![(0.0, top), (1.0, 0.05)], mark: Mark::Dots },
                Series { name: "middle".into(), points: vec![(0.1, 1.58)], mark: Mark::Dots },
            ];
            LineChart { title: "t".into(), x_label: "x".into(), y_label: "y".into(), series }
                .write_png(&path, (800, 600))
                .unwrap();
            let image = image::open(&path).unwrap().to_rgb8();
            // The second series is red; the legend is in the middle at the top, away from x = 0.1.
            let rows: Vec<u32> = image
                .enumerate_pixels()
                .filter(|(x, _, p)| *x < 300 && p.0 == [214, 39, 40])
                .map(|(_, y, _)| y)
                .collect();
            assert!(!rows.is_empty());
            rows.iter().sum::<u32>() as f64 / rows.len() as f64 / 600.0
        };
        let log = row_of_the_middle_dot(50.0);
        assert!((0.35..0.65).contains(&log), "{log}");
        // Within two decades (0.05 to 5) the axis stays linear: 1.58 is 31 % up
        // it, where a log axis would put it 75 % up.
        let linear = row_of_the_middle_dot(5.0);
        assert!(linear > 0.5, "{linear}");
    }
}
