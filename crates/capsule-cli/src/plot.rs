//! A PNG of estimated against ground-truth trajectories: a top view (x-y) and a side view
//! (x-z), equal scales on both axes, millimetre ticks, a legend. Drawn with `image` alone (lines
//! and a built-in 5x7 bitmap font), so nothing needs installing.

use std::path::Path;

use anyhow::Context as _;
use image::{Rgb, RgbImage};

/// One trajectory to draw: its positions (metres, world frame), label and colour.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub color: [u8; 3],
    pub points: Vec<[f64; 3]>,
}

const WIDTH: u32 = 1200;
const HEIGHT: u32 = 640;
const PANEL_TOP: i64 = 50;
const PANEL_HEIGHT: i64 = 460;
const PANEL_WIDTH: i64 = 500;
const PANEL_LEFT: [i64; 2] = [80, 680];
const FONT_SCALE: i64 = 2;
const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
const INK: Rgb<u8> = Rgb([30, 30, 30]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);

/// Draws `series` into a PNG at `path`; `title` goes above the legend.
pub fn write_plot(path: &Path, title: &str, series: &[Series]) -> anyhow::Result<()> {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, BACKGROUND);
    for (panel, (name, axes)) in [("TOP VIEW (X-Y)", [0usize, 1]), ("SIDE VIEW (X-Z)", [0, 2])].into_iter().enumerate()
    {
        draw_panel(&mut img, PANEL_LEFT[panel], name, axes, series);
    }
    // Legend, one entry per series, below the panels.
    let mut x = PANEL_LEFT[0];
    let y = PANEL_TOP + PANEL_HEIGHT + 70;
    for s in series {
        let c = Rgb(s.color);
        for dx in 0..36 {
            thick_point(&mut img, x + dx, y + 6, c);
        }
        draw_text(&mut img, x + 44, y, &s.label, INK);
        x += 44 + text_width(&s.label) + 40;
    }
    draw_text(&mut img, PANEL_LEFT[0], y + 30, title, INK);
    img.save(path).with_context(|| format!("cannot write {}", path.display()))
}

/// Largest coordinate drawn, metres: anything farther is a diverged estimate, left out so that
/// it does not squash the axes of the others.
const MAX_PLOTTED_M: f64 = 100.0;

fn plottable(p: &[f64; 3], axes: [usize; 2]) -> bool {
    axes.iter().all(|&a| p[a].is_finite() && p[a].abs() <= MAX_PLOTTED_M)
}

fn draw_panel(img: &mut RgbImage, left: i64, name: &str, axes: [usize; 2], series: &[Series]) {
    let (top, w, h) = (PANEL_TOP, PANEL_WIDTH, PANEL_HEIGHT);
    draw_text(img, left, top - 34, name, INK);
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
    let span = [(hi[0] - lo[0]).max(1e-3), (hi[1] - lo[1]).max(1e-3)];
    let scale = ((w as f64) / (span[0] * 1.16)).min((h as f64) / (span[1] * 1.16));
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let to_px = |u: f64, v: f64| -> (i64, i64) {
        let x = left as f64 + w as f64 / 2.0 + (u - centre[0]) * scale;
        let y = top as f64 + h as f64 / 2.0 - (v - centre[1]) * scale;
        (x.round() as i64, y.round() as i64)
    };
    let visible = [w as f64 / scale, h as f64 / scale];
    let step = [nice_step(visible[0]), nice_step(visible[1])];
    // Grid and tick labels.
    for k in 0..2 {
        let first = ((centre[k] - visible[k] / 2.0) / step[k]).ceil() as i64;
        let last = ((centre[k] + visible[k] / 2.0) / step[k]).floor() as i64;
        for i in first..=last {
            let value = i as f64 * step[k];
            let label = format_tick(value, step[k]);
            if k == 0 {
                let (x, _) = to_px(value, centre[1]);
                line(img, (x, top), (x, top + h), GRID, false);
                draw_text(img, x - text_width(&label) / 2, top + h + 8, &label, INK);
            } else {
                let (_, y) = to_px(centre[0], value);
                line(img, (left, y), (left + w, y), GRID, false);
                draw_text(img, left - text_width(&label) - 8, y - 7, &label, INK);
            }
        }
    }
    let names = ["X", "Y", "Z"];
    let x_label = format!("{} (MM)", names[axes[0]]);
    draw_text(img, left + w / 2 - text_width(&x_label) / 2, top + h + 30, &x_label, INK);
    draw_text(img, left - 70, top - 14, &format!("{} (MM)", names[axes[1]]), INK);
    // Trajectories, then the frame on top.
    for s in series {
        let c = Rgb(s.color);
        let pts: Vec<(i64, i64)> =
            s.points.iter().filter(|p| plottable(p, axes)).map(|p| to_px(p[axes[0]] * 1e3, p[axes[1]] * 1e3)).collect();
        for pair in pts.windows(2) {
            line(img, pair[0], pair[1], c, true);
        }
        if let Some(&first) = pts.first() {
            for d in -3..=3 {
                thick_point(img, first.0 + d, first.1, c);
                thick_point(img, first.0, first.1 + d, c);
            }
        }
    }
    for (a, b) in [((left, top), (left + w, top)), ((left + w, top), (left + w, top + h))] {
        line(img, a, b, INK, false);
    }
    for (a, b) in [((left, top + h), (left + w, top + h)), ((left, top), (left, top + h))] {
        line(img, a, b, INK, false);
    }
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

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && x < i64::from(img.width()) && y < i64::from(img.height()) {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn thick_point(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
        put(img, x + dx, y + dy, c);
    }
}

/// Bresenham's line, two pixels wide when `thick`.
fn line(img: &mut RgbImage, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb<u8>, thick: bool) {
    // Points far outside the image (a diverged estimate) are not walked pixel by pixel.
    let limit = 4 * i64::from(WIDTH.max(HEIGHT));
    if [x0, y0, x1, y1].iter().any(|v| v.abs() > limit) {
        return;
    }
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let (mut x, mut y, mut err) = (x0, y0, dx + dy);
    loop {
        if thick {
            thick_point(img, x, y, c);
        } else {
            put(img, x, y, c);
        }
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

fn text_width(text: &str) -> i64 {
    text.chars().count() as i64 * 6 * FONT_SCALE
}

/// Draws `text` (upper-cased; characters without a glyph as spaces) with its top-left at (x, y).
fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, c: Rgb<u8>) {
    for (i, ch) in text.chars().flat_map(char::to_uppercase).enumerate() {
        let rows = glyph(ch);
        let gx = x + i as i64 * 6 * FONT_SCALE;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) != 0 {
                    for sy in 0..FONT_SCALE {
                        for sx in 0..FONT_SCALE {
                            put(img, gx + col * FONT_SCALE + sx, y + r as i64 * FONT_SCALE + sy, c);
                        }
                    }
                }
            }
        }
    }
}

/// A 5x7 glyph, one row per entry, the leftmost column in bit 4.
fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x11, 0x1F, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        _ => [0; 7],
    }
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

/// Two side-by-side panels of curves, linear x, logarithmic y (decade grid), a legend below
/// (the curves of the first panel), `title` under it. Non-positive or non-finite points are
/// left out.
pub fn write_curves(path: &Path, title: &str, panels: &[Panel; 2]) -> anyhow::Result<()> {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, BACKGROUND);
    for (panel, left) in panels.iter().zip(PANEL_LEFT) {
        draw_curves(&mut img, left, panel);
    }
    let mut x = PANEL_LEFT[0];
    let mut y = PANEL_TOP + PANEL_HEIGHT + 60;
    for c in &panels[0].curves {
        let label = c.label.to_uppercase();
        if x + 80 + text_width(&label) > i64::from(WIDTH) {
            x = PANEL_LEFT[0];
            y += 22;
        }
        for dx in 0..36 {
            thick_point(&mut img, x + dx, y + 6, Rgb(c.color));
        }
        draw_text(&mut img, x + 44, y, &label, INK);
        x += 44 + text_width(&label) + 40;
    }
    draw_text(&mut img, PANEL_LEFT[0], y + 28, &title.to_uppercase(), INK);
    img.save(path).with_context(|| format!("cannot write {}", path.display()))
}

fn draw_curves(img: &mut RgbImage, left: i64, panel: &Panel) {
    let (top, w, h) = (PANEL_TOP, PANEL_WIDTH, PANEL_HEIGHT);
    let ok = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && y > 0.0;
    let pts = || panel.curves.iter().flat_map(|c| c.points.iter().copied()).filter(ok);
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for (x, y) in pts() {
        (x0, x1) = (x0.min(x), x1.max(x));
        (y0, y1) = (y0.min(y.log10()), y1.max(y.log10()));
    }
    if !(x0.is_finite() && y0.is_finite()) {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let (x0, x1) = (0.0f64.min(x0), if x1 > x0 { x1 * 1.05 } else { x0 + 1.0 });
    let (y0, y1) = (y0.floor(), if y1.ceil() > y0.floor() { y1.ceil() } else { y0.floor() + 1.0 });
    let to_px = |x: f64, ly: f64| -> (i64, i64) {
        let px = left as f64 + (x - x0) / (x1 - x0) * w as f64;
        let py = top as f64 + h as f64 - (ly - y0) / (y1 - y0) * h as f64;
        (px.round() as i64, py.round() as i64)
    };
    let step = nice_step(x1 - x0);
    let mut i = (x0 / step).ceil() as i64;
    while (i as f64) * step <= x1 {
        let v = i as f64 * step;
        let (px, _) = to_px(v, y0);
        line(img, (px, top), (px, top + h), GRID, false);
        let label = format_tick(v, step);
        draw_text(img, px - text_width(&label) / 2, top + h + 8, &label, INK);
        i += 1;
    }
    let mut d = y0 as i64;
    while d as f64 <= y1 {
        for m in [1.0, 2.0, 5.0] {
            let ly = d as f64 + f64::log10(m);
            if ly > y1 + 1e-9 {
                break;
            }
            let (_, py) = to_px(x0, ly);
            line(img, (left, py), (left + w, py), GRID, false);
            let v = 10f64.powf(ly);
            let label = format_tick(v, 10f64.powf(d as f64));
            draw_text(img, left - text_width(&label) - 8, py - 7, &label, INK);
        }
        d += 1;
    }
    let x_label = panel.x_label.to_uppercase();
    draw_text(img, left + w / 2 - text_width(&x_label) / 2, top + h + 30, &x_label, INK);
    draw_text(img, left - 70, top - 30, &panel.y_label.to_uppercase(), INK);
    for c in &panel.curves {
        let px: Vec<(i64, i64)> = c.points.iter().filter(|p| ok(p)).map(|&(x, y)| to_px(x, y.log10())).collect();
        for pair in px.windows(2) {
            line(img, pair[0], pair[1], Rgb(c.color), true);
        }
        for &(x, y) in &px {
            for dd in -3..=3 {
                thick_point(img, x + dd, y, Rgb(c.color));
                thick_point(img, x, y + dd, Rgb(c.color));
            }
        }
    }
    for (a, b) in [
        ((left, top), (left + w, top)),
        ((left + w, top), (left + w, top + h)),
        ((left, top + h), (left + w, top + h)),
        ((left, top), (left, top + h)),
    ] {
        line(img, a, b, INK, false);
    }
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
