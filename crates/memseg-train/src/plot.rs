//! Line charts (training curves, robustness sweeps, the demo's comparison) drawn with plotters:
//! title, axis labels with units, a legend, ticks at the data's values. The font (DejaVu Sans)
//! is built in, so charts need no system fonts. PNG for reports and viewers, SVG beside it where
//! a report wants to scale.

use anyhow::{Context, Result, anyhow};
use image::{Rgb, RgbImage};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// One curve of a chart.
#[derive(Clone, Debug)]
pub struct Series {
    /// The legend's entry.
    pub name: String,
    /// (x, y) points; non-finite y values are left out.
    pub points: Vec<(f64, f64)>,
    pub color: Rgb<u8>,
    /// Mark every point (for a few measured values, such as shift strengths).
    pub markers: bool,
    /// Join the points with a line (off for values with no order between them, such as seeds).
    pub line: bool,
}

impl Series {
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>, color: Rgb<u8>) -> Self {
        Self {
            name: name.into(),
            points,
            color,
            markers: false,
            line: true,
        }
    }

    pub fn with_markers(mut self) -> Self {
        self.markers = true;
        self
    }

    /// Markers only, no line.
    pub fn points_only(mut self) -> Self {
        self.markers = true;
        self.line = false;
        self
    }
}

/// A chart: what it shows (title), its axes (names with units) and its curves.
#[derive(Clone, Debug)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Ticks of the x axis at these values (e.g. the strengths a sweep measured); else evenly
    /// spaced.
    pub x_ticks: Option<Vec<f64>>,
}

impl Chart {
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            x_ticks: None,
        }
    }

    pub fn series(mut self, s: Series) -> Self {
        self.series.push(s);
        self
    }

    pub fn x_ticks(mut self, ticks: Vec<f64>) -> Self {
        self.x_ticks = Some(ticks);
        self
    }
}

/// A qualitative palette for curves (matplotlib's first colours, which readers know).
pub const COLORS: [Rgb<u8>; 6] = [
    Rgb([31, 119, 180]),
    Rgb([214, 39, 40]),
    Rgb([44, 160, 44]),
    Rgb([255, 127, 14]),
    Rgb([148, 103, 189]),
    Rgb([140, 86, 75]),
];

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .unwrap_or_else(|_| panic!("the built-in DejaVu Sans font is a valid TrueType font"));
    });
}

/// The range of `values`, widened when it is a single value.
fn range(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if lo > hi {
        return None;
    }
    let pad = if hi - lo < 1e-12 {
        0.5_f64.max(lo.abs() * 0.05)
    } else {
        0.0
    };
    Some((lo - pad, hi + pad))
}

/// An x axis with ticks exactly at given values (plotters' own key-point wrapper offers no label
/// formatting for f64).
struct TickedAxis {
    range: std::ops::Range<f64>,
    ticks: Vec<f64>,
}

impl Ranged for TickedAxis {
    type FormatOption = plotters::coord::ranged1d::DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let t = (value - self.range.start) / (self.range.end - self.range.start);
        limit.0 + (t * (limit.1 - limit.0) as f64).round() as i32
    }

    fn key_points<Hint: plotters::coord::ranged1d::KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        // Bold lines and labels at the ticks; no light lines between them.
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.range.clone()
    }
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, chart: &Chart) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("drawing the chart '{}': {e:?}", chart.title);
    root.fill(&WHITE).map_err(err)?;
    let finite = || {
        chart
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|p| p.0.is_finite() && p.1.is_finite())
    };
    let (Some((x0, x1)), Some((y0, y1))) = (range(finite().map(|p| p.0)), range(finite().map(|p| p.1))) else {
        // Nothing to draw: say so on the canvas rather than leave it blank.
        root.draw(&Text::new(
            format!("{}: no data", chart.title),
            (20, 20),
            ("sans-serif", 18).into_font(),
        ))
        .map_err(err)?;
        return Ok(());
    };
    // Room above the data for the legend (upper right).
    let legend = chart.series.iter().any(|s| !s.name.is_empty());
    let (y_below, y_above) = (0.04 * (y1 - y0), if legend { 0.25 } else { 0.04 } * (y1 - y0));
    // Marked points keep off the frame; unjoined ones (categories such as seeds) more so.
    let x_pad = (x1 - x0)
        * if chart.series.iter().all(|s| !s.line) {
            0.12
        } else if chart.series.iter().any(|s| s.markers) {
            0.03
        } else {
            0.0
        };
    let (x0, x1) = (x0 - x_pad, x1 + x_pad);
    let x_ticks = match &chart.x_ticks {
        Some(t) => t.iter().copied().filter(|v| v.is_finite()).collect(),
        None => nice_ticks(x0, x1, 7),
    };
    let mut ctx = ChartBuilder::on(root)
        .caption(&chart.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(
            TickedAxis {
                range: x0..x1,
                ticks: x_ticks,
            },
            (y0 - y_below)..(y1 + y_above),
        )
        .map_err(err)?;
    ctx.configure_mesh()
        .x_desc(&chart.x_label)
        .y_desc(&chart.y_label)
        .axis_desc_style(("sans-serif", 15))
        .label_style(("sans-serif", 13))
        .x_label_formatter(&|v| format_tick(*v, x1 - x0))
        .y_label_formatter(&|v| format_tick(*v, y1 - y0))
        .max_light_lines(1)
        .light_line_style(RGBColor(240, 240, 240))
        .draw()
        .map_err(err)?;
    for s in &chart.series {
        let Rgb([r, g, b]) = s.color;
        let color = RGBColor(r, g, b);
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .collect();
        let entry = if s.line {
            ctx.draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(err)?
        } else {
            ctx.draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
                .map_err(err)?
        };
        entry.label(&s.name).legend(move |(x, y)| {
            EmptyElement::at((x, y))
                + PathElement::new(vec![(0, 0), (20, 0)], color.stroke_width(2))
                + Circle::new((10, 0), 3, color.filled())
        });
        // A lone point draws no line: mark it.
        if s.markers || pts.len() < 2 {
            ctx.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(err)?;
        }
    }
    if legend {
        ctx.configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// About `n` evenly spaced ticks at round values (steps of 1, 2 or 5 times a power of ten)
/// within [lo, hi].
fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let raw = (hi - lo) / n.max(1) as f64;
    let power = 10f64.powf(raw.log10().floor());
    // The round step nearest the raw one (in ratio).
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * power)
        .min_by(|a, b| (a / raw).ln().abs().total_cmp(&(b / raw).ln().abs()))
        .unwrap_or(power);
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// A tick value on an axis spanning `span`, with the digits that tell its ticks apart and no
/// trailing zeros.
fn format_tick(v: f64, span: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e5).contains(&a) && span < 1e5 * a {
        return format!("{v:.1e}");
    }
    // Ticks are about span / 7 apart: one digit more than that step needs.
    let decimals = if span > 0.0 {
        (1.0 - (span / 7.0).log10().floor()).clamp(0.0, 9.0) as usize
    } else {
        3
    };
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        &s
    };
    if s == "-0" { "0".into() } else { s.to_string() }
}

/// The chart as an RGB image of `width` x `height` pixels.
pub fn render(chart: &Chart, width: u32, height: u32) -> Result<RgbImage> {
    register_font();
    let mut buf = vec![0u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        draw(&root, chart)?;
    }
    RgbImage::from_raw(width, height, buf).ok_or_else(|| anyhow!("chart buffer has the wrong size"))
}

/// The chart as an SVG document.
pub fn render_svg(chart: &Chart, width: u32, height: u32) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        draw(&root, chart)?;
    }
    Ok(svg)
}

/// Writes the chart to `path` (a PNG, 800x450) atomically, and with `svg` the same chart beside
/// it (same name, `.svg`).
pub fn write_chart(chart: &Chart, path: &Path, svg: bool) -> Result<()> {
    let (w, h) = (800, 450);
    memseg_data::io::write_png_rgb(path, &render(chart, w, h)?)?;
    if svg {
        let svg_path = path.with_extension("svg");
        memseg_data::io::atomic_write(&svg_path, render_svg(chart, w, h)?.as_bytes())
            .with_context(|| format!("{}: cannot write", svg_path.display()))?;
    }
    Ok(())
}

/// 3 x 5 glyphs for the characters numbers need, for labels drawn into pictures (heatmap
/// scales), where a chart library has no place.
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0, 0, 0, 0, 0b010],
        '-' => [0, 0, 0b111, 0, 0],
        _ => [0; 5],
    }
}

/// Draws `text` (digits, '.', '-') at (x, y), each glyph pixel `scale` pixels wide.
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: i64, color: Rgb<u8>) {
    for (i, c) in text.chars().enumerate() {
        let g = glyph(c);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (0b100 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let px = x + (i as i64 * 4 + col) * scale + dx;
                            let py = y + row as i64 * scale + dy;
                            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                                img.put_pixel(px as u32, py as u32, color);
                            }
                        }
                    }
                }
            }
        }
    }
}

fn jsonl_values(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).with_context(|| format!("{}: corrupt line", path.display())))
        .collect()
}

/// (x, y) of every row, NaN where a row lacks y.
pub fn series_of(values: &[serde_json::Value], x: &str, y: &str) -> Vec<(f64, f64)> {
    values
        .iter()
        .map(|v| (v[x].as_f64().unwrap_or(0.0), v[y].as_f64().unwrap_or(f64::NAN)))
        .collect()
}

/// The per-iteration log of a run folder, for curves.
pub fn read_metrics(run_dir: &Path) -> Result<Vec<serde_json::Value>> {
    jsonl_values(&run_dir.join(METRICS_FILE))
}

/// The curves of a run folder: `loss.png` (total, main CE, aux CE and triplet per iteration),
/// `lr.png`, and `miou.png` (validation mIoU per iteration) once a validation ran.
pub fn training_curves(run_dir: &Path) -> Result<()> {
    let steps = read_metrics(run_dir)?;
    let mut loss = Chart::new("Training loss", "iteration", "loss (per pixel, nats)");
    for (k, (key, name)) in [
        ("loss", "total"),
        ("main", "main cross entropy"),
        ("aux", "auxiliary cross entropy"),
        ("triplet", "triplet (memory)"),
    ]
    .into_iter()
    .enumerate()
    {
        let points = series_of(&steps, "iteration", key);
        // A part the network does not have (no aux head, no memory) is logged as 0 or absent.
        if points.iter().any(|p| p.1.is_finite() && p.1 != 0.0) {
            loss = loss.series(Series::new(name, points, COLORS[k]));
        }
    }
    write_chart(&loss, &run_dir.join("loss.png"), false)?;
    let lr = Chart::new("Learning rate (poly schedule)", "iteration", "learning rate").series(Series::new(
        "backbone lr",
        series_of(&steps, "iteration", "lr"),
        COLORS[0],
    ));
    write_chart(&lr, &run_dir.join("lr.png"), false)?;
    let val_path = run_dir.join(VALIDATION_FILE);
    if val_path.exists() {
        let val = jsonl_values(&val_path)?;
        let miou: Vec<(f64, f64)> = series_of(&val, "iteration", "miou")
            .into_iter()
            .map(|(x, y)| (x, 100.0 * y))
            .collect();
        let chart = Chart::new("Validation mIoU", "iteration", "mIoU (%)")
            .series(Series::new("validation split", miou, COLORS[0]).with_markers());
        write_chart(&chart, &run_dir.join("miou.png"), false)?;
    }
    Ok(())
}

/// Per-iteration and per-validation logs of a run folder.
pub const METRICS_FILE: &str = "metrics.jsonl";
pub const VALIDATION_FILE: &str = "validation.jsonl";

#[cfg(test)]
mod tests {
    use super::*;

    fn chart() -> Chart {
        Chart::new("Robustness to dusk", "shift strength", "mIoU (%)")
            .series(Series::new("baseline", vec![(0.0, 40.0), (0.5, 30.0), (1.0, 10.0)], COLORS[0]).with_markers())
            .series(Series::new(
                "memory",
                vec![(0.0, 41.0), (0.5, f64::NAN), (1.0, 15.0)],
                COLORS[1],
            ))
            .x_ticks(vec![0.0, 0.5, 1.0])
    }

    fn count(img: &RgbImage, color: Rgb<u8>) -> usize {
        img.pixels().filter(|p| **p == color).count()
    }

    #[test]
    fn curves_titles_and_legend_are_drawn() {
        let img = render(&chart(), 640, 360).unwrap();
        assert_eq!(img.dimensions(), (640, 360));
        // Both curves are drawn in their own colour.
        assert!(count(&img, COLORS[0]) > 200, "baseline curve");
        assert!(count(&img, COLORS[1]) > 100, "memory curve");
        // Text (title, axis names, tick labels, legend) puts dark pixels outside the curves.
        let dark = img.pixels().filter(|p| p.0.iter().all(|&c| c < 80)).count();
        assert!(dark > 1500, "{dark} dark pixels: the text is missing");
        let svg = render_svg(&chart(), 640, 360).unwrap();
        let texts: Vec<&str> = svg
            .split("</text>")
            .filter_map(|t| t.rsplit_once('>').map(|(_, text)| text.trim()))
            .collect();
        // Title, axis names, legend entries, and x ticks exactly at the measured strengths.
        for text in [
            "Robustness to dusk",
            "shift strength",
            "mIoU (%)",
            "baseline",
            "memory",
            "0",
            "0.5",
            "1",
        ] {
            assert!(texts.contains(&text), "the SVG lacks {text:?}: {texts:?}");
        }
    }

    #[test]
    fn a_chart_without_data_says_so() {
        let empty =
            Chart::new("Validation mIoU", "iteration", "mIoU (%)").series(Series::new("val", vec![], COLORS[0]));
        let svg = render_svg(&empty, 320, 200).unwrap();
        assert!(svg.contains("no data"), "{svg}");
    }

    #[test]
    fn ticks_need_few_digits() {
        assert_eq!(format_tick(2.0, 10.0), "2");
        assert_eq!(format_tick(0.25, 1.0), "0.25");
        assert_eq!(format_tick(0.0001, 0.001), "1.0e-4");
        // A narrow range keeps the digits that tell its ticks apart.
        assert_eq!(format_tick(3.1642, 0.002), "3.1642");
        assert_eq!(format_tick(3.1646, 0.002), "3.1646");
        assert_eq!(format_tick(1200.0, 5000.0), "1200");
        assert_eq!(nice_ticks(0.0, 1000.0, 5), [0.0, 200.0, 400.0, 600.0, 800.0, 1000.0]);
        let t = nice_ticks(0.3, 1.2, 4);
        let expected = [0.4, 0.6, 0.8, 1.0, 1.2];
        assert!(
            t.len() == 5 && t.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-12),
            "{t:?}"
        );
    }
}
