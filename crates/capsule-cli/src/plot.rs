//! A PNG of estimated against ground-truth trajectories: a top view (x-y) and a side view
//! (x-z), equal scales on both axes, millimetre ticks, a legend. Drawn with `plotters` on its
//! bitmap backend, text in DejaVu Sans (vendored under `assets/fonts/` with its licence, read
//! by `ab_glyph`), so nothing needs installing.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::Context as _;
use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

/// One trajectory to draw: its positions (metres, world frame), label and colour.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub color: [u8; 3],
    pub points: Vec<[f64; 3]>,
}

const WIDTH: u32 = 1200;
const HEIGHT: u32 = 640;
/// Height of the band under the panels holding the legend and the title, pixels.
const LEGEND_HEIGHT: u32 = 90;
const MARGIN: u32 = 12;
const X_LABEL_AREA: u32 = 50;
const Y_LABEL_AREA: u32 = 70;
const INK: RGBColor = RGBColor(30, 30, 30);
const GRID: RGBColor = RGBColor(225, 225, 225);
/// The family the vendored font is registered as.
const FONT: &str = "sans-serif";
static FONT_BYTES: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");

/// Registers the vendored font once; an error if it cannot be read (a broken build).
fn font() -> anyhow::Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok());
    anyhow::ensure!(ok, "the vendored plot font assets/fonts/DejaVuSans.ttf cannot be read");
    Ok(())
}

fn drawing<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> anyhow::Error {
    anyhow::anyhow!("drawing the plot failed: {e}")
}

/// Draws `series` into a PNG at `path`; `title` goes under the legend.
pub fn write_plot(path: &Path, title: &str, series: &[Series]) -> anyhow::Result<()> {
    font()?;
    let mut pixels = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(drawing)?;
        let (panels, legend) = root.split_vertically(HEIGHT - LEGEND_HEIGHT);
        let halves = panels.split_evenly((1, 2));
        for (area, (name, axes)) in halves.iter().zip([("top view (x-y)", [0usize, 1]), ("side view (x-z)", [0, 2])]) {
            draw_panel(area, name, axes, series)?;
        }
        draw_legend(&legend, title, series)?;
        root.present().map_err(drawing)?;
    }
    let img = RgbImage::from_raw(WIDTH, HEIGHT, pixels).context("the plot buffer has the wrong size")?;
    img.save(path).with_context(|| format!("cannot write {}", path.display()))
}

/// One entry per series (a line in its colour, its label), then the title.
fn draw_legend(area: &DrawingArea<BitMapBackend<'_>, Shift>, title: &str, series: &[Series]) -> anyhow::Result<()> {
    let text = (FONT, 18).into_font().color(&INK);
    let mut x = (MARGIN + Y_LABEL_AREA) as i32;
    let y = 20;
    for s in series {
        let style = RGBColor(s.color[0], s.color[1], s.color[2]).stroke_width(3);
        area.draw(&PathElement::new(vec![(x, y + 9), (x + 36, y + 9)], style)).map_err(drawing)?;
        area.draw(&Text::new(s.label.clone(), (x + 44, y), text.clone())).map_err(drawing)?;
        let (w, _) = area.estimate_text_size(&s.label, &text).map_err(drawing)?;
        x += 44 + w as i32 + 40;
    }
    area.draw(&Text::new(title.to_string(), ((MARGIN + Y_LABEL_AREA) as i32, y + 34), text)).map_err(drawing)?;
    Ok(())
}

/// Largest coordinate drawn, metres: anything farther is a diverged estimate, left out so that
/// it does not squash the axes of the others.
const MAX_PLOTTED_M: f64 = 100.0;

fn plottable(p: &[f64; 3], axes: [usize; 2]) -> bool {
    axes.iter().all(|&a| p[a].is_finite() && p[a].abs() <= MAX_PLOTTED_M)
}

fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    name: &str,
    axes: [usize; 2],
    series: &[Series],
) -> anyhow::Result<()> {
    let area = area.titled(name, (FONT, 22).into_font().color(&INK)).map_err(drawing)?;
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for p in series.iter().flat_map(|s| &s.points).filter(|p| plottable(p, axes)) {
        for (k, &a) in axes.iter().enumerate() {
            lo[k] = lo[k].min(p[a] * 1e3);
            hi[k] = hi[k].max(p[a] * 1e3);
        }
    }
    if !(lo[0].is_finite() && lo[1].is_finite()) {
        lo = [0.0; 2];
        hi = [1.0; 2];
    }
    // Equal scale on both axes (millimetres per pixel), the data centred, 8 % margin.
    let (aw, ah) = area.dim_in_pixel();
    let w = f64::from(aw.saturating_sub(2 * MARGIN + Y_LABEL_AREA).max(1));
    let h = f64::from(ah.saturating_sub(2 * MARGIN + X_LABEL_AREA).max(1));
    let span = [(hi[0] - lo[0]).max(1e-3), (hi[1] - lo[1]).max(1e-3)];
    let scale = (w / (span[0] * 1.16)).min(h / (span[1] * 1.16));
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let visible = [w / scale, h / scale];
    let step = [nice_step(visible[0]), nice_step(visible[1])];
    let range = |k: usize| (centre[k] - visible[k] / 2.0)..(centre[k] + visible[k] / 2.0);
    let ticks = |k: usize| ((visible[k] / step[k]).floor() as usize + 1).max(2);
    let mut chart = ChartBuilder::on(&area)
        .margin(MARGIN)
        .x_label_area_size(X_LABEL_AREA)
        .y_label_area_size(Y_LABEL_AREA)
        .build_cartesian_2d(range(0), range(1))
        .map_err(drawing)?;
    let names = ["x", "y", "z"];
    let (x_desc, y_desc) = (format!("{} (mm)", names[axes[0]]), format!("{} (mm)", names[axes[1]]));
    let x_label = |v: &f64| format_tick(*v, step[0]);
    let y_label = |v: &f64| format_tick(*v, step[1]);
    chart
        .configure_mesh()
        .x_labels(ticks(0))
        .y_labels(ticks(1))
        .x_label_formatter(&x_label)
        .y_label_formatter(&y_label)
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 15).into_font().color(&INK))
        .axis_desc_style((FONT, 17).into_font().color(&INK))
        .bold_line_style(GRID)
        .light_line_style(WHITE)
        .axis_style(INK)
        .draw()
        .map_err(drawing)?;
    for s in series {
        let color = RGBColor(s.color[0], s.color[1], s.color[2]);
        let points: Vec<(f64, f64)> =
            s.points.iter().filter(|p| plottable(p, axes)).map(|p| (p[axes[0]] * 1e3, p[axes[1]] * 1e3)).collect();
        // The start is marked with a cross.
        if let Some(&first) = points.first() {
            chart.draw_series(std::iter::once(Cross::new(first, 6, color.stroke_width(2)))).map_err(drawing)?;
        }
        chart.draw_series(LineSeries::new(points, color.stroke_width(2))).map_err(drawing)?;
    }
    Ok(())
}

/// A round step (1, 2 or 5 times a power of ten) giving about 5 ticks over `span`.
fn nice_step(span: f64) -> f64 {
    let raw = (span / 5.0).max(1e-9);
    let power = 10f64.powf(raw.log10().floor());
    let mantissa = raw / power;
    let m = if mantissa < 1.5 {
        1.0
    } else if mantissa < 3.5 {
        2.0
    } else if mantissa < 7.5 {
        5.0
    } else {
        10.0
    };
    m * power
}

fn format_tick(value: f64, step: f64) -> String {
    let decimals = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    let v = if value.abs() < step * 1e-6 { 0.0 } else { value };
    format!("{v:.decimals$}")
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn ticks_are_round() {
        assert_eq!(nice_step(10.0), 2.0);
        assert_eq!(nice_step(40.0), 10.0);
        assert_eq!(nice_step(0.9), 0.2);
        assert_eq!(format_tick(-0.4, 0.2), "-0.4");
        assert_eq!(format_tick(20.0, 5.0), "20");
    }

    #[test]
    fn draws_every_series_in_its_colour() {
        let dir = std::env::temp_dir().join(format!("capsule-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.png");
        let circle = |r: f64| {
            (0..100).map(move |k| {
                let a = k as f64 * 0.0628;
                [r * a.cos(), r * a.sin(), 0.05 + 0.001 * a]
            })
        };
        let series = vec![
            Series { label: "ground truth".into(), color: [0, 0, 0], points: circle(0.02).collect() },
            Series { label: "fused".into(), color: [0, 90, 200], points: circle(0.018).collect() },
            Series { label: "diverged".into(), color: [200, 0, 0], points: vec![[1e30, f64::NAN, 0.0]] },
        ];
        write_plot(&path, "test", &series).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!((img.width(), img.height()), (WIDTH, HEIGHT));
        let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        assert!(count([0, 90, 200]) > 500, "the fused line is drawn in both panels");
        assert!(count([0, 0, 0]) > 500);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// One curve of [`write_curves`]: `(x, y)` points, label and colour.
#[derive(Debug, Clone)]
pub struct Curve {
    pub label: String,
    pub color: [u8; 3],
    pub points: Vec<(f64, f64)>,
}

/// One panel of [`write_curves`]: axis labels and its curves.
#[derive(Debug, Clone)]
pub struct Panel {
    pub x_label: String,
    pub y_label: String,
    pub curves: Vec<Curve>,
}

/// Distinct colours for up to eight curves (then repeating).
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

/// Two side-by-side panels of curves, linear x, logarithmic y, a legend below (the curves of
/// the first panel), `title` under it. Non-positive or non-finite points are left out.
pub fn write_curves(path: &Path, title: &str, panels: &[Panel; 2]) -> anyhow::Result<()> {
    font()?;
    let mut pixels = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(drawing)?;
        let (top, legend) = root.split_vertically(HEIGHT - LEGEND_HEIGHT);
        for (area, panel) in top.split_evenly((1, 2)).iter().zip(panels) {
            draw_curves(area, panel)?;
        }
        let text = (FONT, 18).into_font().color(&INK);
        let mut x = (MARGIN + Y_LABEL_AREA) as i32;
        let mut y = 12;
        for c in &panels[0].curves {
            let (w, _) = legend.estimate_text_size(&c.label, &text).map_err(drawing)?;
            if x + 84 + w as i32 > WIDTH as i32 {
                x = (MARGIN + Y_LABEL_AREA) as i32;
                y += 24;
            }
            let style = RGBColor(c.color[0], c.color[1], c.color[2]).stroke_width(3);
            legend.draw(&PathElement::new(vec![(x, y + 9), (x + 36, y + 9)], style)).map_err(drawing)?;
            legend.draw(&Text::new(c.label.clone(), (x + 44, y), text.clone())).map_err(drawing)?;
            x += 44 + w as i32 + 40;
        }
        legend.draw(&Text::new(title.to_string(), ((MARGIN + Y_LABEL_AREA) as i32, y + 30), text)).map_err(drawing)?;
        root.present().map_err(drawing)?;
    }
    let img = RgbImage::from_raw(WIDTH, HEIGHT, pixels).context("the plot buffer has the wrong size")?;
    img.save(path).with_context(|| format!("cannot write {}", path.display()))
}

fn draw_curves(area: &DrawingArea<BitMapBackend<'_>, Shift>, panel: &Panel) -> anyhow::Result<()> {
    let ok = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && y > 0.0;
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for (x, y) in panel.curves.iter().flat_map(|c| c.points.iter().copied()).filter(ok) {
        (x0, x1) = (x0.min(x), x1.max(x));
        (y0, y1) = (y0.min(y), y1.max(y));
    }
    if !(x0.is_finite() && y0.is_finite()) {
        (x0, x1, y0, y1) = (0.0, 1.0, 1.0, 10.0);
    }
    let (x0, x1) = (0.0f64.min(x0), if x1 > x0 { x1 * 1.05 } else { x0 + 1.0 });
    // Whole decades around the data.
    let (y0, y1) = (10f64.powf(y0.log10().floor()), 10f64.powf(y1.log10().ceil().max(y0.log10().floor() + 1.0)));
    let step = nice_step(x1 - x0);
    let x_label = |v: &f64| format_tick(*v, step);
    let y_label = |v: &f64| format_tick(*v, 10f64.powf(v.log10().floor()));
    let mut chart = ChartBuilder::on(area)
        .margin(MARGIN)
        .x_label_area_size(X_LABEL_AREA)
        .y_label_area_size(Y_LABEL_AREA)
        .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
        .map_err(drawing)?;
    chart
        .configure_mesh()
        .x_label_formatter(&x_label)
        .y_label_formatter(&y_label)
        .x_desc(panel.x_label.clone())
        .y_desc(panel.y_label.clone())
        .label_style((FONT, 15).into_font().color(&INK))
        .axis_desc_style((FONT, 17).into_font().color(&INK))
        .bold_line_style(GRID)
        .light_line_style(WHITE)
        .axis_style(INK)
        .draw()
        .map_err(drawing)?;
    for c in &panel.curves {
        let color = RGBColor(c.color[0], c.color[1], c.color[2]);
        let points: Vec<(f64, f64)> = c.points.iter().copied().filter(|p| ok(p)).collect();
        chart.draw_series(LineSeries::new(points.clone(), color.stroke_width(2))).map_err(drawing)?;
        chart.draw_series(points.into_iter().map(|p| Circle::new(p, 4, color.filled()))).map_err(drawing)?;
    }
    Ok(())
}

/// `capsule eval --plot`: every method's mean relative error against path length (the paper's
/// Figs. 8-9), translation and rotation.
pub fn write_length_plot(path: &Path, report: &capsule_train::eval::EvalReport) -> anyhow::Result<()> {
    let curves = |rotation: bool| -> Vec<Curve> {
        report
            .methods
            .iter()
            .zip(PALETTE.iter().cycle())
            .map(|(m, &color)| Curve {
                label: m.method.clone(),
                color,
                points: m
                    .by_length
                    .iter()
                    .map(|l| (l.length_m * 1e3, if rotation { l.rotation_deg } else { l.translation_m * 1e3 }))
                    .collect(),
            })
            .collect()
    };
    let panels = [
        Panel { x_label: "path length (mm)".into(), y_label: "translation error (mm)".into(), curves: curves(false) },
        Panel { x_label: "path length (mm)".into(), y_label: "rotation error (deg)".into(), curves: curves(true) },
    ];
    write_curves(path, &format!("error against path length, {} split", report.split), &panels)
}
