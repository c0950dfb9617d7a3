//! The figures of run folders, drawn with `plotters` into an RGB buffer and encoded as PNG:
//!
//! - [`line_charts`]: stacked panels of per-iteration curves (`progress.png` of `gcl train` and
//!   `gcl optimize`),
//! - [`heat_map`]: a 2D scalar field with trajectories drawn over it (`cost_map.png`),
//! - [`xy_chart`]: curves or 2D trajectory sketches on shared axes with a legend (the
//!   experiments' figures),
//! - [`frame_strip`] and [`Canvas::stack`]: rendered frames side by side, figures one above
//!   another.
//!
//! plotters lays the charts out and rasterizes shapes onto a [`Canvas`] through a small backend
//! of ours, which sets text with `ab_glyph` from DejaVu Sans compiled into the binary: a headless
//! machine without fonts or fontconfig draws the same figure. Nothing here panics on odd data:
//! non-finite values are skipped (they break a line), empty or constant series and degenerate
//! ranges get a sensible axis, and every line is clipped to its axes before plotters sees it, so
//! a far-away point costs nothing and cannot overflow a pixel coordinate.

use std::convert::Infallible;
use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, Glyph, PxScale, ScaleFont, point};
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, VPos};
use plotters_backend::{BackendColor, BackendCoord, BackendTextStyle, DrawingErrorKind};

/// The font family named in text styles; the backend sets every family in DejaVu Sans.
const FONT: &str = "sans-serif";
const BACKGROUND: [u8; 3] = [255, 255, 255];
const TEXT: RGBColor = RGBColor(30, 30, 30);
const AXIS: RGBColor = RGBColor(120, 120, 120);
const GRID: RGBColor = RGBColor(225, 225, 225);
const GRID_FINE: RGBColor = RGBColor(242, 242, 242);
const MISSING: [u8; 3] = [200, 200, 200];

/// Distinguishable line colors for series, in order.
pub const PALETTE: [[u8; 3]; 6] =
    [[31, 119, 180], [214, 39, 40], [44, 160, 44], [255, 127, 14], [148, 103, 189], [90, 90, 90]];

/// The width of every chart, so that figures of one run line up.
const WIDTH: u32 = 720;
/// The band at the top that holds a figure's title.
const TITLE_H: u32 = 34;
/// Space left of the plot area for tick labels (and the y-axis description).
const Y_LABELS_W: u32 = 76;

type Area<'a> = DrawingArea<Backend<'a>, Shift>;
type Chart<'a> = ChartContext<'a, Backend<'a>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;
type Fallible = Result<(), Box<dyn std::error::Error>>;

/// DejaVu Sans, parsed once; `None` only if the embedded file were unreadable (text is then
/// left out, the rest drawn).
fn dejavu() -> Option<&'static FontRef<'static>> {
    static FONT_REF: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT_REF.get_or_init(|| FontRef::try_from_slice(dejavu::sans::regular()).ok()).as_ref()
}

fn font(size: f64) -> TextStyle<'static> {
    (FONT, size).into_font().color(&TEXT)
}

fn color(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// `text` set in one line at `size` pixels (ascent to descent): its glyphs positioned with the
/// baseline at the ascent, so that the box runs from `(0, 0)` to the returned width and height.
fn set_text(font: &FontRef<'static>, text: &str, size: f64) -> (Vec<Glyph>, f32, f32) {
    let scale = PxScale::from(if size.is_finite() { size.clamp(1.0, 1000.0) } else { 12.0 } as f32);
    let f = font.as_scaled(scale);
    let (mut x, mut prev, mut glyphs) = (0.0, None, Vec::new());
    for c in text.chars() {
        let id = f.glyph_id(c);
        if let Some(p) = prev {
            x += f.kern(p, id);
        }
        glyphs.push(id.with_scale_and_position(scale, point(x, f.ascent())));
        x += f.h_advance(id);
        prev = Some(id);
    }
    (glyphs, x, f.ascent() - f.descent())
}

/// The width in pixels of `text` at `size`, as drawn.
fn text_width(text: &str, size: f64) -> i32 {
    dejavu().map_or(7 * text.chars().count() as i32, |f| set_text(f, text, size).1.ceil() as i32)
}

/// What plotters draws on: a [`Canvas`], pixel by pixel with alpha blending (plotters' own
/// rasterizers turn lines, circles and polygons into pixels), with text set here with
/// `ab_glyph`. plotters 0.3.7's own `ab_glyph` text drops each glyph's left side bearing, which
/// spaces letters unevenly ("l ast"); setting text here also makes a global font registry
/// unnecessary.
struct Backend<'a> {
    canvas: &'a mut Canvas,
}

impl DrawingBackend for Backend<'_> {
    type ErrorType = Infallible;

    fn get_size(&self) -> (u32, u32) {
        (self.canvas.width, self.canvas.height)
    }

    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Infallible>> {
        Ok(())
    }

    fn present(&mut self) -> Result<(), DrawingErrorKind<Infallible>> {
        Ok(())
    }

    fn draw_pixel(&mut self, (x, y): BackendCoord, c: BackendColor) -> Result<(), DrawingErrorKind<Infallible>> {
        self.canvas.blend(x, y, [c.rgb.0, c.rgb.1, c.rgb.2], c.alpha);
        Ok(())
    }

    fn draw_text<S: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &S,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<Infallible>> {
        let c = style.color();
        let Some(font) = dejavu().filter(|_| c.alpha > 0.0) else { return Ok(()) };
        let (glyphs, w, h) = set_text(font, text, style.size());
        let anchor = style.anchor();
        let dx = match anchor.h_pos {
            HPos::Left => 0.0,
            HPos::Center => -w / 2.0,
            HPos::Right => -w,
        };
        let dy = match anchor.v_pos {
            VPos::Top => 0.0,
            VPos::Center => -h / 2.0,
            VPos::Bottom => -h,
        };
        let (dx, dy) = (dx.round() as i32, dy.round() as i32);
        let transform = style.transform();
        let rgb = [c.rgb.0, c.rgb.1, c.rgb.2];
        for glyph in glyphs {
            let Some(outline) = font.outline_glyph(glyph) else { continue };
            let b = outline.px_bounds();
            let (x0, y0) = (b.min.x as i32 + dx, b.min.y as i32 + dy);
            outline.draw(|gx, gy, coverage| {
                let (x, y) = transform.transform(x0 + gx as i32, y0 + gy as i32);
                self.canvas.blend(pos.0 + x, pos.1 + y, rgb, c.alpha * f64::from(coverage));
            });
        }
        Ok(())
    }

    fn estimate_text_size<S: BackendTextStyle>(
        &self,
        text: &str,
        style: &S,
    ) -> Result<(u32, u32), DrawingErrorKind<Infallible>> {
        Ok(dejavu().map_or((0, 0), |f| {
            let (_, w, h) = set_text(f, text, style.size());
            (w.ceil() as u32, h.ceil() as u32)
        }))
    }
}

/// An RGB raster image: what the chart functions return, what renderers' frames are read into.
#[derive(Clone, Debug, PartialEq)]
pub struct Canvas {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

impl Canvas {
    /// A `width`×`height` canvas with a white background.
    pub fn new(width: u32, height: u32) -> Canvas {
        Canvas { width, height, rgb: BACKGROUND.repeat(width as usize * height as usize) }
    }

    /// The width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// The height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The color at `(x, y)`, `y` counted from the top; outside the canvas it reads as the
    /// background, so that probing near edges never panics.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        if x >= self.width || y >= self.height {
            return BACKGROUND;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// A canvas holding `rgb` (row-major `[height, width, 3]`), e.g. a rendered frame; `None`
    /// when the sizes disagree.
    pub fn from_rgb(width: u32, height: u32, rgb: Vec<u8>) -> Option<Canvas> {
        let len = (width as usize).checked_mul(height as usize)?.checked_mul(3)?;
        (rgb.len() == len).then_some(Canvas { width, height, rgb })
    }

    /// Decodes a PNG of any color type and depth (what [`Canvas::to_png`] and renderers write),
    /// dropping alpha; `None` if it is not a PNG.
    pub fn from_png(bytes: &[u8]) -> Option<Canvas> {
        let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        decoder.set_transformations(png::Transformations::normalize_to_color8());
        let mut reader = decoder.read_info().ok()?;
        let mut buf = vec![0; reader.output_buffer_size()?];
        let info = reader.next_frame(&mut buf).ok()?;
        let px = buf.get(..info.buffer_size())?;
        let rgb = match info.color_type {
            png::ColorType::Rgb => px.to_vec(),
            png::ColorType::Rgba => px.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
            png::ColorType::Grayscale => px.iter().flat_map(|&g| [g; 3]).collect(),
            png::ColorType::GrayscaleAlpha => px.chunks_exact(2).flat_map(|p| [p[0]; 3]).collect(),
            png::ColorType::Indexed => return None,
        };
        Canvas::from_rgb(info.width, info.height, rgb)
    }

    /// Encodes as PNG (8-bit RGB). A zero-sized canvas is an error, since PNG has no empty images.
    pub fn to_png(&self) -> std::io::Result<Vec<u8>> {
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header()?;
        writer.write_image_data(&self.rgb)?;
        writer.finish()?;
        Ok(out)
    }

    /// Writes the PNG to `path` atomically (a temporary file renamed over it), so that a viewer
    /// reloading it during a run never sees half a file.
    pub fn save(&self, path: &std::path::Path) -> crate::Result<()> {
        let png = self.to_png().map_err(|e| crate::Error::File {
            path: path.display().to_string(),
            reason: format!("encoding the PNG: {e}"),
        })?;
        crate::run::write_atomic(path, &png)
    }

    /// Copies `src` with its top-left corner at `(x, y)`, clipped to this canvas.
    pub fn blit(&mut self, src: &Canvas, x: u32, y: u32) {
        let w = src.width.min(self.width.saturating_sub(x)) as usize;
        if w == 0 {
            return;
        }
        for sy in 0..src.height.min(self.height.saturating_sub(y)) {
            let from = sy as usize * src.width as usize * 3;
            let to = ((y + sy) as usize * self.width as usize + x as usize) * 3;
            self.rgb[to..to + w * 3].copy_from_slice(&src.rgb[from..from + w * 3]);
        }
    }

    /// `parts` one above the other, left-aligned, on a background as wide as the widest.
    pub fn stack(parts: &[&Canvas]) -> Canvas {
        let width = parts.iter().map(|c| c.width).max().unwrap_or(0);
        let mut out = Canvas::new(width, parts.iter().map(|c| c.height).sum());
        let mut y = 0;
        for c in parts {
            out.blit(c, 0, y);
            y += c.height;
        }
        out
    }

    /// Mixes `rgb` into the pixel at `(x, y)` with opacity `alpha`; outside the canvas, nothing.
    fn blend(&mut self, x: i32, y: i32, rgb: [u8; 3], alpha: f64) {
        let (Ok(x), Ok(y)) = (u32::try_from(x), u32::try_from(y)) else { return };
        if x >= self.width || y >= self.height || alpha.is_nan() || alpha <= 0.0 {
            return;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        let a = alpha.min(1.0);
        for (old, new) in self.rgb[i..i + 3].iter_mut().zip(rgb) {
            *old = (f64::from(*old) * (1.0 - a) + f64::from(new) * a).round() as u8;
        }
    }

    /// Runs `f` on a plotters drawing area over this canvas. Drawing errors (layout errors of
    /// plotters; none are expected) leave the figure partly drawn rather than failing a run for
    /// the sake of a plot; unit tests turn them into failures so that they are seen.
    fn draw(&mut self, f: impl FnOnce(&Area<'_>) -> Fallible) {
        // plotters keeps pixel coordinates in `i32`.
        if self.width == 0 || self.height == 0 || i32::try_from(self.width.max(self.height)).is_err() {
            return;
        }
        let root = Backend { canvas: self }.into_drawing_area();
        let result = f(&root);
        #[cfg(test)]
        if let Err(e) = &result {
            panic!("drawing failed: {e}");
        }
        let _ = result;
    }
}

/// A figure's title, left-aligned in its band.
fn title(area: &Area<'_>, text: &str) -> Fallible {
    area.draw(&Text::new(text.to_string(), (12, 9), font(18.0)))?;
    Ok(())
}

/// The finite bounds of `values`, clamped to ±1e300 so that a span stays finite (values beyond
/// are drawn clipped at the edge); `None` if there is no finite value.
fn bounds(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) =
        values.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    (lo <= hi).then(|| (lo.clamp(-1e300, 1e300), hi.clamp(-1e300, 1e300)))
}

/// An axis showing `b` with a 4% margin on either side. A single value (or a span too small to
/// label) gets half its magnitude either side, so that the ticks around it show the value (±0.5
/// around zero); no data, the unit interval.
fn axis_range(b: Option<(f64, f64)>) -> (f64, f64) {
    let Some((lo, hi)) = b else { return (0.0, 1.0) };
    let magnitude = lo.abs().max(hi.abs());
    if hi - lo <= 1e-9 * magnitude || hi <= lo {
        let c = 0.5 * (lo + hi);
        let h = if magnitude > 0.0 { 0.5 * magnitude } else { 0.5 };
        return (c - h, c + h);
    }
    let pad = 0.04 * (hi - lo);
    (lo - pad, hi + pad)
}

/// A caller's range made drawable: kept when finite and increasing, widened around a point,
/// otherwise the unit interval.
fn exact_range((lo, hi): (f64, f64)) -> (f64, f64) {
    // Clamped as in `bounds`, so that the span stays finite (NaN stays NaN).
    let (lo, hi) = (lo.clamp(-1e300, 1e300), hi.clamp(-1e300, 1e300));
    if hi > lo {
        (lo, hi)
    } else if lo == hi {
        axis_range(Some((lo, lo)))
    } else {
        (0.0, 1.0)
    }
}

/// A number in about 3 significant digits, in scientific notation when very small or large.
fn fmt_num(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if a == 0.0 {
        return "0".into();
    }
    if !(1e-2..1e4).contains(&a) {
        return sci(v, 2);
    }
    let decimals = (2 - a.log10().floor() as i64).max(0) as usize;
    trim_zeros(&format!("{v:.decimals$}")).to_string()
}

fn sci(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$e}");
    match s.split_once('e') {
        Some((m, e)) => format!("{}e{e}", trim_zeros(m)),
        None => s,
    }
}

fn trim_zeros(s: &str) -> &str {
    if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.') } else { s }
}

/// Tick labels for an axis over `range` with about `ticks` ticks: as many decimals as the tick
/// step needs (so that neighbours differ; plotters' own printer rounds 1000.0004 to 1e3),
/// scientific beyond 1e5 or below 1e-3, and a plain 0 where rounding left a tick a hair off zero.
fn tick_format(range: (f64, f64), ticks: usize) -> impl Fn(&f64) -> String {
    let step = (range.1 - range.0) / ticks.max(1) as f64;
    let magnitude = range.0.abs().max(range.1.abs());
    let step_exp = step.log10().floor();
    move |&v| {
        if v.abs() <= 1e-9 * step {
            return "0".into();
        }
        if !(1e-3..1e5).contains(&magnitude) {
            let digits = (v.abs().log10().floor() - step_exp).clamp(0.0, 6.0);
            return sci(v, digits as usize);
        }
        let decimals = (-step_exp).clamp(0.0, 9.0) as usize;
        trim_zeros(&format!("{v:.decimals$}")).to_string()
    }
}

/// Labels only at whole numbers (iteration indices); the rest of an `f64` axis's ticks stay bare.
fn integer_ticks(v: &f64) -> String {
    if (v - v.round()).abs() < 1e-6 { format!("{}", v.round()) } else { String::new() }
}

/// Liang–Barsky clipping of the segment `a`–`b` to the unit square. An end that needs no
/// clipping comes back bit for bit, so that [`Window::clip`] can tell where a polyline goes on.
/// A segment whose ends are further apart than an `f64` can hold is skipped.
fn clip_segment(a: (f64, f64), b: (f64, f64)) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    if ![a.0, a.1, dx, dy].iter().all(|v| v.is_finite()) {
        return None;
    }
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [(-dx, a.0), (dx, 1.0 - a.0), (-dy, a.1), (dy, 1.0 - a.1)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
            if t0 > t1 {
                return None;
            }
        }
    }
    // From the nearer end, which loses less to rounding when the ends are far apart; clamped so
    // that what rounding is left cannot put a point outside.
    let at = |t: f64| {
        let (x, y) = if t <= 0.5 { (a.0 + t * dx, a.1 + t * dy) } else { (b.0 - (1.0 - t) * dx, b.1 - (1.0 - t) * dy) };
        (x.clamp(0.0, 1.0), y.clamp(0.0, 1.0))
    };
    Some((if t0 == 0.0 { a } else { at(t0) }, if t1 == 1.0 { b } else { at(t1) }))
}

/// The data window of a chart: maps data to the unit square and back, and clips to it.
#[derive(Clone, Copy)]
struct Window {
    x: (f64, f64),
    y: (f64, f64),
}

impl Window {
    /// Halving first keeps the differences finite for ranges spanning most of `f64`.
    fn unit_at(self, (x, y): (f64, f64)) -> (f64, f64) {
        let u = |v: f64, r: (f64, f64)| (v * 0.5 - r.0 * 0.5) / (r.1 * 0.5 - r.0 * 0.5);
        (u(x, self.x), u(y, self.y))
    }

    fn data_at(self, (u, v): (f64, f64)) -> (f64, f64) {
        (self.x.0 + u * (self.x.1 - self.x.0), self.y.0 + v * (self.y.1 - self.y.0))
    }

    fn contains(self, p: (f64, f64)) -> bool {
        let (u, v) = self.unit_at(p);
        (0.0..=1.0).contains(&u) && (0.0..=1.0).contains(&v)
    }

    /// The visible pieces of a polyline, in data coordinates: broken at non-finite points,
    /// clipped to the window. A visible point without finite neighbours is a piece of one point.
    fn clip(self, line: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
        let mut pieces = Vec::new();
        let mut current: Vec<(f64, f64)> = Vec::new();
        let mut flush = |current: &mut Vec<(f64, f64)>| {
            if !current.is_empty() {
                pieces.push(std::mem::take(current).into_iter().map(|q| self.data_at(q)).collect::<Vec<_>>());
            }
        };
        let mut prev: Option<(f64, f64)> = None;
        for &p in line {
            let q = self.unit_at(p);
            if !(q.0.is_finite() && q.1.is_finite()) {
                flush(&mut current);
                prev = None;
                continue;
            }
            match prev {
                // The first point of a run starts a piece where it is visible.
                None if self.contains(p) => current.push(q),
                None => {}
                Some(a) => match clip_segment(a, q) {
                    Some((s, e)) => {
                        // Going on from where the last segment ended unclipped, or starting anew.
                        if current.last() != Some(&s) {
                            flush(&mut current);
                            current.push(s);
                        }
                        current.push(e);
                    }
                    None => flush(&mut current),
                },
            }
            prev = Some(q);
        }
        flush(&mut current);
        pieces
    }
}

/// Draws `line` (data coordinates) as visible pieces of `width` pixels; a lone point as a dot.
fn draw_line<'a>(chart: &mut Chart<'a>, window: Window, line: &[(f64, f64)], c: RGBColor, width: u32) -> Fallible {
    for piece in window.clip(line) {
        if let [p] = piece[..] {
            chart.draw_series(std::iter::once(Circle::new(p, width.div_ceil(2).max(1), c.filled())))?;
        } else {
            chart.draw_series(std::iter::once(PathElement::new(piece, c.stroke_width(width))))?;
        }
    }
    Ok(())
}

/// Dots of radius `r` at the points of `line` inside the window.
fn draw_dots<'a>(chart: &mut Chart<'a>, window: Window, line: &[(f64, f64)], c: RGBColor, r: u32) -> Fallible {
    let visible = line.iter().filter(|&&p| p.0.is_finite() && p.1.is_finite() && window.contains(p));
    chart.draw_series(visible.map(|&p| Circle::new(p, r, c.filled())))?;
    Ok(())
}

/// The height of one stacked panel of [`line_charts`], and the extra the bottom one needs for
/// the axis description.
const PANEL_H: u32 = 170;
const X_DESC_H: u32 = 18;

/// Stacked line-chart panels, one per `(name, values)` series against the index (the
/// iteration): each with its name as caption, ticks on both axes, a light grid, the series as a
/// line with dots (broken at non-finite values, which are skipped). A series without a finite
/// value gets an empty panel saying so. What `gcl train` and `gcl optimize` write as
/// `progress.png`.
pub fn line_charts(title_text: &str, series: &[(&str, &[f64])]) -> Canvas {
    let n = series.len() as u32;
    let height = TITLE_H + PANEL_H * n + if n > 0 { X_DESC_H } else { 0 } + 6;
    let mut c = Canvas::new(WIDTH, height);
    c.draw(|root| {
        let (head, mut rest) = root.split_vertically(TITLE_H);
        title(&head, title_text)?;
        for (i, (name, values)) in series.iter().enumerate() {
            let last = i + 1 == series.len();
            let (panel, below) = rest.split_vertically(PANEL_H + if last { X_DESC_H } else { 0 });
            line_panel(&panel, name, values, last)?;
            rest = below;
        }
        Ok(())
    });
    c
}

fn line_panel(area: &Area<'_>, name: &str, values: &[f64], x_desc: bool) -> Fallible {
    let last = values.len().saturating_sub(1) as f64;
    let finite = bounds(values.iter().copied());
    let yr = axis_range(finite);
    // A margin of about half an iteration keeps the end dots off the frame.
    let pad = (0.02 * last).max(0.4);
    let xr = (-pad, last + pad);
    let mut chart = ChartBuilder::on(area)
        .caption(name, font(13.0))
        .margin(4)
        .margin_right(20)
        .x_label_area_size(if x_desc { 22 + X_DESC_H } else { 22 })
        .y_label_area_size(Y_LABELS_W)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?;
    let y_fmt = tick_format(yr, 5);
    let mut mesh = chart.configure_mesh();
    mesh.x_labels(values.len().clamp(2, 10))
        .y_labels(5)
        .x_label_formatter(&integer_ticks)
        .y_label_formatter(&y_fmt)
        .label_style(font(11.0))
        .axis_desc_style(font(12.0))
        .bold_line_style(GRID)
        .light_line_style(GRID_FINE)
        .axis_style(AXIS);
    if x_desc {
        mesh.x_desc("iteration");
    }
    mesh.draw()?;
    if finite.is_none() {
        let text = if values.is_empty() { "no values yet" } else { "no finite values" };
        chart.draw_series(std::iter::once(Text::new(text, (xr.0 + 0.02 * (xr.1 - xr.0), 0.6), font(12.0))))?;
        return Ok(());
    }
    let window = Window { x: xr, y: yr };
    let points: Vec<(f64, f64)> = values.iter().enumerate().map(|(k, &v)| (k as f64, v)).collect();
    let c = color(PALETTE[0]);
    draw_line(&mut chart, window, &points, c, 2)?;
    // Dots show where the iterations are; beyond a few hundred they would only smear the line.
    if points.len() <= 200 {
        draw_dots(&mut chart, window, &points, c, 2)?;
    }
    Ok(())
}

/// A legend entry: a short line in the series' color (with the end marker where the series has
/// one), then the label.
struct Entry {
    label: String,
    color: RGBColor,
    width: u32,
    marker: bool,
}

const LEGEND_LEFT: i32 = Y_LABELS_W as i32 + 10;
const LEGEND_ROW: i32 = 20;

/// Each entry's `(x, row)` when laid out in rows within `width`, and the number of rows.
fn legend_layout(entries: &[Entry], width: i32) -> (Vec<(i32, i32)>, i32) {
    let mut at = Vec::new();
    let (mut x, mut rows) = (LEGEND_LEFT, if entries.is_empty() { 0 } else { 1 });
    for e in entries {
        let w = 34 + text_width(&e.label, 12.0) + 18;
        if x + w > width - 8 && x > LEGEND_LEFT {
            (x, rows) = (LEGEND_LEFT, rows + 1);
        }
        at.push((x, rows - 1));
        x += w;
    }
    (at, rows)
}

/// The height of a legend band holding `entries` and `notes` (one line each).
fn legend_height(entries: &[Entry], notes: usize) -> u32 {
    let rows = legend_layout(entries, WIDTH as i32).1 + notes as i32;
    if rows == 0 { 4 } else { (rows * LEGEND_ROW + 8) as u32 }
}

fn draw_legend(area: &Area<'_>, entries: &[Entry], notes: &[String]) -> Fallible {
    let (at, rows) = legend_layout(entries, area.dim_in_pixel().0 as i32);
    for (e, &(x, row)) in entries.iter().zip(&at) {
        let y = 4 + row * LEGEND_ROW + 8;
        let end = (x + 24, y);
        let width = e.width.clamp(1, 4);
        // A light line (white demos on the heat map) gets a dark rim to stand out on white.
        let RGBColor(r, g, b) = e.color;
        if u32::from(r) + u32::from(g) + u32::from(b) > 3 * 200 {
            area.draw(&PathElement::new(vec![(x, y), end], TEXT.stroke_width(width + 2)))?;
        }
        area.draw(&PathElement::new(vec![(x, y), end], e.color.stroke_width(width)))?;
        if e.marker {
            area.draw(&Circle::new(end, 5, TEXT.filled()))?;
            area.draw(&Circle::new(end, 4, e.color.filled()))?;
        }
        area.draw(&Text::new(e.label.clone(), (x + 34, y - 7), font(12.0)))?;
    }
    for (k, note) in notes.iter().enumerate() {
        let y = 4 + (rows + k as i32) * LEGEND_ROW + 1;
        area.draw(&Text::new(note.clone(), (LEGEND_LEFT, y), font(12.0)))?;
    }
    Ok(())
}

/// Polylines drawn on a heat map.
pub struct Overlay<'a> {
    /// The legend entry.
    pub label: &'a str,
    /// The line and marker color.
    pub color: [u8; 3],
    /// Line width in pixels, clamped to 1..=4.
    pub width: u32,
    /// Polylines as points in data coordinates.
    pub lines: Vec<Vec<(f64, f64)>>,
    /// Whether to mark each polyline's last point with a dot.
    pub end_marker: bool,
}

/// The height of the heat map's plot band (plot area plus tick labels).
const MAP_H: u32 = 520;
/// The width of the colorbar band at the right (bar plus its tick labels).
const BAR_W: u32 = 100;

/// Viridis, sampled at nine evenly spaced control points.
const VIRIDIS: [[u8; 3]; 9] = [
    [68, 1, 84],
    [71, 44, 122],
    [59, 81, 139],
    [44, 113, 142],
    [33, 144, 141],
    [39, 173, 129],
    [92, 200, 99],
    [170, 220, 50],
    [253, 231, 37],
];

fn colormap(t: f64) -> [u8; 3] {
    let s = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 } * (VIRIDIS.len() - 1) as f64;
    let i = (s.floor() as usize).min(VIRIDIS.len() - 2);
    let f = s - i as f64;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    [0, 1, 2].map(|k| (f64::from(a[k]) + f * (f64::from(b[k]) - f64::from(a[k]))).round() as u8)
}

/// Where `v` lies in `[lo, hi]`, clamped to `[0, 1]`; the middle when the range is empty.
fn unit(v: f64, lo: f64, hi: f64) -> f64 {
    let t = (v * 0.5 - lo * 0.5) / (hi * 0.5 - lo * 0.5);
    if hi > lo && t.is_finite() { t.clamp(0.0, 1.0) } else { 0.5 }
}

/// The color scale's bounds over the finite values, and whether the top was clipped. The top is
/// clipped at the 95th percentile only when the values above it span more than all those below,
/// i.e. when a few outliers would otherwise squash the rest of the field into one color.
fn color_range(values: impl Iterator<Item = f64>) -> Option<(f64, f64, bool)> {
    let mut v: Vec<f64> = values.filter(|v| v.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    let (&lo, &hi) = (v.first()?, v.last()?);
    let p95 = v[((v.len() - 1) as f64 * 0.95).round() as usize];
    if (hi * 0.5 - p95 * 0.5) > (p95 * 0.5 - lo * 0.5) && p95 > lo {
        Some((lo, p95, true))
    } else {
        Some((lo, hi, false))
    }
}

/// The field at fractional grid position `(gx, gy)`: bilinear where all four neighbours are finite,
/// otherwise the nearest node, otherwise `None`.
fn sample(cell: &impl Fn(usize, usize) -> Option<f64>, gx: f64, gy: f64, nx: usize, ny: usize) -> Option<f64> {
    if nx == 0 || ny == 0 {
        return None;
    }
    // Clamped because float rounding can land a huge grid's last pixel past its last node.
    let (j0, i0) = ((gx.floor() as usize).min(nx - 1), (gy.floor() as usize).min(ny - 1));
    let (j1, i1) = (j0.saturating_add(1).min(nx - 1), i0.saturating_add(1).min(ny - 1));
    let (fx, fy) = (gx - j0 as f64, gy - i0 as f64);
    let corners = [cell(i0, j0), cell(i0, j1), cell(i1, j0), cell(i1, j1)];
    if let [Some(a), Some(b), Some(c), Some(d)] = corners {
        let v = (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy;
        if v.is_finite() {
            return Some(v);
        }
    }
    let nearest = cell(if fy < 0.5 { i0 } else { i1 }, if fx < 0.5 { j0 } else { j1 });
    nearest.filter(|v| v.is_finite())
}

/// A 2D scalar field as a heat map with trajectories drawn over it (`cost_map.png`).
///
/// `field` is row-major `[ny, nx]`, sampled on a regular grid whose first and last columns lie at
/// `x_range.0` and `x_range.1` and whose first and last rows lie at `y_range.0` and `y_range.1`;
/// y points up, so row 0 is at the bottom. Values are bilinearly interpolated and colored with
/// viridis between the finite min and max (the top clipped at the 95th percentile when a few
/// outliers dominate, which the legend then says); missing or non-finite cells are gray. A
/// colorbar at the right shows the scale. Each overlay's polylines are clipped to the plot area;
/// a legend below lists the labels.
pub fn heat_map(
    title_text: &str,
    field: &[f64],
    nx: usize,
    ny: usize,
    x_range: (f64, f64),
    y_range: (f64, f64),
    overlays: &[Overlay],
) -> Canvas {
    let cells = nx.saturating_mul(ny).min(field.len());
    let range = color_range(field[..cells].iter().copied());
    let entries: Vec<Entry> = overlays
        .iter()
        .map(|o| Entry { label: o.label.into(), color: color(o.color), width: o.width, marker: o.end_marker })
        .collect();
    let notes: Vec<String> = match range {
        Some((_, hi, true)) => vec![format!("colors clipped above the 95th percentile ({})", fmt_num(hi))],
        None => vec!["no finite values in the field".into()],
        _ => vec![],
    };
    let legend_h = legend_height(&entries, notes.len());
    let mut c = Canvas::new(WIDTH, TITLE_H + MAP_H + legend_h);
    c.draw(|root| {
        let (head, body) = root.split_vertically(TITLE_H);
        title(&head, title_text)?;
        let (body, foot) = body.split_vertically(MAP_H);
        let (map, bar) = body.split_horizontally(WIDTH - BAR_W);
        let (xr, yr) = (exact_range(x_range), exact_range(y_range));
        let mut chart = ChartBuilder::on(&map)
            .margin(8)
            .margin_right(4)
            .x_label_area_size(30)
            .y_label_area_size(Y_LABELS_W)
            .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?;

        let (xs, ys) = chart.plotting_area().get_pixel_range();
        let (w, h) = (xs.len().max(1) as f64, ys.len().max(1) as f64);
        let cell =
            |i: usize, j: usize| i.checked_mul(nx).and_then(|k| k.checked_add(j)).and_then(|k| field.get(k)).copied();
        for (py, y) in ys.clone().enumerate() {
            // Pixel centres map onto the grid nodes: node 0 at the first pixel's edge, n-1 at the last.
            let gy = (1.0 - (py as f64 + 0.5) / h) * ny.saturating_sub(1) as f64;
            for (px, x) in xs.clone().enumerate() {
                let gx = (px as f64 + 0.5) / w * nx.saturating_sub(1) as f64;
                let rgb = match (sample(&cell, gx, gy, nx, ny), range) {
                    (Some(v), Some((lo, hi, _))) => colormap(unit(v, lo, hi)),
                    _ => MISSING,
                };
                root.draw_pixel((x, y), &color(rgb))?;
            }
        }
        let (x_fmt, y_fmt) = (tick_format(xr, 8), tick_format(yr, 8));
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(8)
            .y_labels(8)
            .x_label_formatter(&x_fmt)
            .y_label_formatter(&y_fmt)
            .label_style(font(11.0))
            .axis_style(AXIS)
            .draw()?;
        root.draw(&Rectangle::new([(xs.start - 1, ys.start - 1), (xs.end, ys.end)], AXIS))?;

        let window = Window { x: xr, y: yr };
        for o in overlays {
            let (c, width) = (color(o.color), o.width.clamp(1, 4));
            for line in &o.lines {
                draw_line(&mut chart, window, line, c, width)?;
            }
            if o.end_marker {
                let ends = o.lines.iter().filter_map(|l| l.iter().rev().find(|p| p.0.is_finite() && p.1.is_finite()));
                let ends: Vec<(f64, f64)> = ends.copied().filter(|&p| window.contains(p)).collect();
                // A dark rim, so that the marker stands out on both ends of the colormap.
                chart.draw_series(ends.iter().map(|&p| Circle::new(p, 5, TEXT.filled())))?;
                chart.draw_series(ends.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
            }
        }
        colorbar(&bar, range)?;
        draw_legend(&foot, &entries, &notes)
    });
    c
}

/// The color scale of [`heat_map`], aligned with its plot area (same margins and label band).
fn colorbar(area: &Area<'_>, range: Option<(f64, f64, bool)>) -> Fallible {
    let scale = match range {
        Some((lo, hi, _)) if hi > lo => (lo, hi),
        // A constant field is drawn in the middle color; the bar puts its value there.
        Some((v, ..)) => axis_range(Some((v, v))),
        None => (0.0, 1.0),
    };
    let mut chart = ChartBuilder::on(area)
        .margin(8)
        .margin_left(10)
        .x_label_area_size(30)
        .set_label_area_size(LabelAreaPosition::Right, 62)
        .build_cartesian_2d(0.0..1.0, scale.0..scale.1)?;
    // One band per pixel row, so that the bar is as smooth as the map.
    let rows = chart.plotting_area().dim_in_pixel().1.max(1);
    let at = |k: u32| scale.0 + (scale.1 - scale.0) * f64::from(k) / f64::from(rows);
    chart.draw_series((0..rows).map(|k| {
        let rgb = if range.is_some() { colormap((f64::from(k) + 0.5) / f64::from(rows)) } else { MISSING };
        Rectangle::new([(0.0, at(k)), (1.0, at(k + 1))], color(rgb).filled())
    }))?;
    let fmt = tick_format(scale, 8);
    let mut mesh = chart.configure_mesh();
    mesh.disable_mesh().disable_x_axis().y_labels(8).y_label_formatter(&fmt).label_style(font(11.0)).axis_style(AXIS);
    if range.is_none() {
        mesh.disable_y_axis();
    }
    mesh.draw()?;
    Ok(())
}

/// One series of an [`xy_chart`].
pub struct Series<'a> {
    /// The legend entry.
    pub label: &'a str,
    /// Line and dot color.
    pub color: [u8; 3],
    /// Polylines in data coordinates (one for a curve, several for a bundle of trajectories).
    pub lines: Vec<Vec<(f64, f64)>>,
    /// Dots at the points (curves of few points) or none (trajectories).
    pub dots: bool,
}

/// The height of an [`xy_chart`]'s plot band (plot area plus ticks and axis descriptions).
const XY_H: u32 = 480;

/// Series of points on shared axes with ticks, axis descriptions, a light grid and a legend
/// below: curves (distance against samples, cost against time) or 2D trajectory sketches
/// (`equal_aspect`: one unit is as long on both axes). Non-finite points break a line; a series
/// of several lines (a bundle of trajectories) is drawn thin.
pub fn xy_chart(title_text: &str, x_label: &str, y_label: &str, series: &[Series], equal_aspect: bool) -> Canvas {
    let entries: Vec<Entry> = series
        .iter()
        .map(|s| Entry { label: s.label.into(), color: color(s.color), width: 2, marker: false })
        .collect();
    let legend_h = legend_height(&entries, 0);
    let points = || series.iter().flat_map(|s| s.lines.iter().flatten());
    let (xb, yb) = (bounds(points().map(|p| p.0)), bounds(points().map(|p| p.1)));
    let mut c = Canvas::new(WIDTH, TITLE_H + XY_H + legend_h);
    c.draw(|root| {
        let (head, body) = root.split_vertically(TITLE_H);
        title(&head, title_text)?;
        let (body, foot) = body.split_vertically(XY_H);
        let (mut xr, mut yr) = (axis_range(xb), axis_range(yb));
        let build = |xr: (f64, f64), yr: (f64, f64)| {
            ChartBuilder::on(&body)
                .margin(8)
                .margin_right(24)
                .x_label_area_size(44)
                .y_label_area_size(Y_LABELS_W + 14)
                .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        };
        if equal_aspect {
            // Widen the narrower range so that data units per pixel agree; building the chart
            // draws nothing, so a first one only measures the plot area.
            let (w, h) = build(xr, yr)?.plotting_area().dim_in_pixel();
            let (w, h) = (f64::from(w.max(1)), f64::from(h.max(1)));
            let per_px = ((xr.1 - xr.0) / w).max((yr.1 - yr.0) / h);
            let (cx, cy) = (0.5 * (xr.0 + xr.1), 0.5 * (yr.0 + yr.1));
            xr = (cx - 0.5 * per_px * w, cx + 0.5 * per_px * w);
            yr = (cy - 0.5 * per_px * h, cy + 0.5 * per_px * h);
        }
        let mut chart = build(xr, yr)?;
        let (x_fmt, y_fmt) = (tick_format(xr, 10), tick_format(yr, 10));
        chart
            .configure_mesh()
            .x_labels(10)
            .y_labels(10)
            .x_label_formatter(&x_fmt)
            .y_label_formatter(&y_fmt)
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style(font(11.0))
            .axis_desc_style(font(13.0))
            .bold_line_style(GRID)
            .light_line_style(GRID_FINE)
            .axis_style(AXIS)
            .draw()?;
        let window = Window { x: xr, y: yr };
        for s in series {
            let c = color(s.color);
            // A bundle of trajectories in thin lines, so that the ones below still show.
            let width = if s.lines.len() > 1 { 1 } else { 2 };
            for line in &s.lines {
                draw_line(&mut chart, window, line, c, width)?;
                if s.dots {
                    draw_dots(&mut chart, window, line, c, 3)?;
                }
            }
        }
        draw_legend(&foot, &entries, &[])
    });
    c
}

/// Rendered frames side by side under `title`, each with its label above it (`frames.png`).
pub fn frame_strip(title_text: &str, frames: &[(String, Canvas)]) -> Canvas {
    const TOP: u32 = 44;
    const GAP: u32 = 8;
    let width = frames.iter().map(|(_, c)| c.width + GAP).sum::<u32>().max(WIDTH / 2);
    let height = TOP + frames.iter().map(|(_, c)| c.height).max().unwrap_or(0);
    let mut strip = Canvas::new(width, height);
    strip.draw(|root| {
        root.draw(&Text::new(title_text.to_string(), (6, 5), font(14.0)))?;
        let mut x = 0;
        for (label, c) in frames {
            root.draw(&Text::new(label.clone(), (x + 4, 25), font(12.0)))?;
            x += (c.width + GAP) as i32;
        }
        Ok(())
    });
    let mut x = 0;
    for (_, c) in frames {
        strip.blit(c, x, TOP);
        x += c.width + GAP;
    }
    strip
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [u8; 3], b: [u8; 3], tol: i32) -> bool {
        (0..3).all(|k| (i32::from(a[k]) - i32::from(b[k])).abs() <= tol)
    }

    /// The pixels of `c` in rows `ys` that are not background.
    fn inked(c: &Canvas, ys: std::ops::Range<u32>) -> usize {
        ys.flat_map(|y| (0..c.width()).map(move |x| (x, y))).filter(|&(x, y)| c.pixel(x, y) != BACKGROUND).count()
    }

    fn count(c: &Canvas, want: [u8; 3], tol: i32) -> usize {
        (0..c.height())
            .flat_map(|y| (0..c.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| close(c.pixel(x, y), want, tol))
            .count()
    }

    fn decoded_size(c: &Canvas) -> (u32, u32) {
        let bytes = c.to_png().unwrap();
        let reader = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().unwrap();
        let info = reader.info();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        (info.width, info.height)
    }

    #[test]
    fn the_embedded_font_registers_and_draws() {
        assert!(dejavu().is_some());
        let mut c = Canvas::new(120, 30);
        c.draw(|root| title(root, "Ab1 θ‖x‖"));
        assert!(inked(&c, 0..30) > 40, "text drew {} pixels", inked(&c, 0..30));
        assert!(text_width("wide text", 12.0) > text_width("w", 12.0));
    }

    #[test]
    fn png_round_trips_and_foreign_pngs_decode() {
        let mut c = Canvas::new(37, 21);
        c.draw(|root| {
            root.draw(&PathElement::new(vec![(0, 20), (36, 0)], RED.stroke_width(2)))?;
            Ok(())
        });
        let back = Canvas::from_png(&c.to_png().unwrap()).unwrap();
        assert_eq!(back, c);
        assert!(count(&c, [255, 0, 0], 0) > 30);
        assert_eq!(decoded_size(&c), (37, 21));
        // Gray and RGBA files (as renderers may write them) come back as RGB.
        for (ct, px) in
            [(png::ColorType::Grayscale, vec![10u8, 200]), (png::ColorType::Rgba, vec![1, 2, 3, 4, 5, 6, 7, 8])]
        {
            let mut bytes = Vec::new();
            let mut e = png::Encoder::new(&mut bytes, 2, 1);
            e.set_color(ct);
            e.write_header().unwrap().write_image_data(&px).unwrap();
            let c = Canvas::from_png(&bytes).unwrap();
            assert_eq!((c.width(), c.height()), (2, 1));
            let want = if ct == png::ColorType::Grayscale { [[10; 3], [200; 3]] } else { [[1, 2, 3], [5, 6, 7]] };
            assert_eq!([c.pixel(0, 0), c.pixel(1, 0)], want);
        }
        assert!(Canvas::from_png(b"not a png").is_none());
        assert!(Canvas::from_rgb(2, 2, vec![0; 11]).is_none());
        assert!(Canvas::from_rgb(u32::MAX, u32::MAX, vec![]).is_none());
        assert!(Canvas::new(0, 0).to_png().is_err());
    }

    #[test]
    fn line_charts_draw_title_panels_and_lines_and_survive_odd_series() {
        let empty: &[f64] = &[];
        let nan = [f64::NAN, f64::NAN];
        let constant = [2.0; 5];
        let mixed = [1.0, f64::INFINITY, 3.0, -1e308, 1e308, f64::NAN, 2.0];
        let normal: Vec<f64> = (0..30).map(|k| (f64::from(k) * 0.3).sin()).collect();
        let series = [("empty", empty), ("nan", &nan), ("constant", &constant), ("mixed", &mixed), ("sine", &normal)];
        let c = line_charts("gcl train", &series);
        let height = TITLE_H + 5 * PANEL_H + X_DESC_H + 6;
        assert_eq!((c.width(), c.height()), (WIDTH, height));
        assert_eq!(decoded_size(&c), (WIDTH, height));
        assert!(inked(&c, 0..TITLE_H) > 100, "the title is drawn");
        let line = PALETTE[0];
        let in_panel = |k: u32| {
            let ys = TITLE_H + k * PANEL_H..TITLE_H + (k + 1) * PANEL_H;
            ys.flat_map(|y| (0..WIDTH).map(move |x| (x, y))).filter(|&(x, y)| close(c.pixel(x, y), line, 40)).count()
        };
        assert_eq!((in_panel(0), in_panel(1)), (0, 0), "nothing to draw in the empty and NaN panels");
        for k in 2..5 {
            assert!(in_panel(k) > 200, "panel {k} has its line: {}", in_panel(k));
            assert!(inked(&c, TITLE_H + k * PANEL_H..TITLE_H + k * PANEL_H + 16) > 50, "panel {k} has its caption");
        }
        let none = line_charts("nothing", &[]);
        assert_eq!((none.width(), none.height()), (WIDTH, TITLE_H + 6));
        assert!(line_charts("one", &[("single", &[4.0])]).to_png().is_ok());
        assert!(line_charts("", &[("", &[f64::MAX, f64::MIN, f64::MIN_POSITIVE])]).to_png().is_ok());
    }

    #[test]
    fn heat_map_has_y_up_a_colorbar_and_its_overlays() {
        // The field grows with the row index, i.e. with y.
        let (nx, ny) = (5, 4);
        let field: Vec<f64> = (0..ny).flat_map(|i| (0..nx).map(move |_| i as f64)).collect();
        let red = [255, 0, 0];
        let overlay = Overlay {
            label: "demo ‖θ‖",
            color: red,
            width: 3,
            lines: vec![
                vec![(0.25, -0.5), (0.75, 0.5)],
                vec![(-5.0, 0.9), (0.5, 0.9), (1e300, f64::NAN), (f64::INFINITY, 0.0), (-1e308, 1e308)],
                vec![(2.0, 2.0)],
                vec![],
            ],
            end_marker: true,
        };
        let c = heat_map("y up", &field, nx, ny, (0.0, 1.0), (-1.0, 1.0), &[overlay]);
        assert_eq!(decoded_size(&c), (c.width(), c.height()));
        assert!(inked(&c, 0..TITLE_H) > 50, "the title is drawn");
        // Down a column of the map: the dark end of viridis below the bright end.
        let x = (WIDTH - BAR_W) / 2 + 30;
        let rows = |want: [u8; 3]| (0..c.height()).filter(|&y| close(c.pixel(x, y), want, 8)).collect::<Vec<_>>();
        let (dark, bright) = (rows(VIRIDIS[0]), rows(VIRIDIS[8]));
        assert!(!dark.is_empty() && !bright.is_empty());
        assert!(dark.iter().min() > bright.iter().max(), "y points up");
        // The colorbar, right of the map, has both ends too, bright at the top.
        let bar: Vec<(u32, u32)> = (WIDTH - BAR_W..WIDTH)
            .flat_map(|x| (0..c.height()).map(move |y| (x, y)))
            .filter(|&(x, y)| close(c.pixel(x, y), VIRIDIS[8], 8))
            .collect();
        assert!(bar.len() > 20, "colorbar top");
        assert!(count(&c, red, 0) > 200, "the overlays are drawn: {}", count(&c, red, 0));
        // Left of the plot area (tick labels), the clipped part of the second line is not drawn.
        let left = (0..c.height()).flat_map(|y| (0..Y_LABELS_W).map(move |x| (x, y)));
        assert!(left.filter(|&(x, y)| c.pixel(x, y) == red).count() < 40, "only the legend's sample line is there");
    }

    #[test]
    fn heat_map_survives_degenerate_input() {
        let f = [f64::NAN; 4];
        for (nx, ny, range) in [
            (0, 0, (0.0, 1.0)),
            (2, 2, (1.0, 1.0)),
            (9, 9, (f64::NAN, 1.0)),
            (usize::MAX, 2, (0.0, 1.0)),
            (2, 2, (1.0, 0.0)),
            (2, 2, (-1e308, 1e308)),
        ] {
            let o = Overlay {
                label: "",
                color: [0; 3],
                width: 0,
                lines: vec![vec![(0.5, 0.5), (0.6, 0.6)]],
                end_marker: true,
            };
            let c = heat_map("", &f, nx, ny, range, range, &[o]);
            assert!(c.to_png().is_ok());
            assert!(count(&c, MISSING, 0) > 1000, "missing cells are gray");
        }
        let constant = heat_map("", &[3.0; 6], 3, 2, (0.0, 1.0), (0.0, 1.0), &[]);
        assert!(count(&constant, colormap(0.5), 0) > 10_000, "a constant field is the middle color");
        let mut outliers: Vec<f64> = (0..100).map(f64::from).collect();
        outliers[99] = 1e9;
        let clipped = heat_map("clipped", &outliers, 10, 10, (0.0, 1.0), (0.0, 1.0), &[]);
        assert!(inked(&clipped, clipped.height() - 24..clipped.height()) > 50, "the clipping note is drawn");
    }

    #[test]
    fn a_few_outliers_clip_the_color_scale() {
        let mut v: Vec<f64> = (0..100).map(f64::from).collect();
        v[99] = 1e9;
        assert_eq!(color_range(v.into_iter()), Some((0.0, 94.0, true)));
        assert_eq!(color_range((0..100).map(f64::from)), Some((0.0, 99.0, false)));
        assert_eq!(color_range([f64::NAN].into_iter()), None);
    }

    #[test]
    fn xy_chart_draws_series_legend_and_keeps_equal_aspect() {
        let blue = [0, 0, 255];
        // A unit square on a wide range of x: with equal aspect it stays square in pixels.
        let square = vec![(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.0, 0.0)];
        let wide = vec![(-3.0, 0.5), (f64::NAN, 0.0), (4.0, 0.5)];
        let series = [
            Series { label: "square", color: blue, lines: vec![square], dots: false },
            Series { label: "wide", color: [0, 160, 0], lines: vec![wide], dots: true },
        ];
        let c = xy_chart("trajectories", "state[0]", "state[1]", &series, true);
        assert_eq!(decoded_size(&c), (c.width(), c.height()));
        assert!(inked(&c, 0..TITLE_H) > 50, "the title is drawn");
        let legend = TITLE_H + XY_H..c.height();
        assert!(inked(&c, legend) > 80, "the legend is drawn");
        let px: Vec<(u32, u32)> = (0..c.height())
            .flat_map(|y| (0..c.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| close(c.pixel(x, y), blue, 60) && y < TITLE_H + XY_H)
            .collect();
        let (x0, x1) = (px.iter().map(|p| p.0).min().unwrap(), px.iter().map(|p| p.0).max().unwrap());
        let (y0, y1) = (px.iter().map(|p| p.1).min().unwrap(), px.iter().map(|p| p.1).max().unwrap());
        assert!((i64::from(x1 - x0) - i64::from(y1 - y0)).abs() <= 3, "{x0}..{x1} × {y0}..{y1}");
        assert!(count(&c, [0, 160, 0], 40) > 20, "the dotted series");
        // Odd input: nothing to draw, points at the ends of f64, a constant series.
        let odd = [
            Series { label: "empty", color: blue, lines: vec![vec![], vec![(f64::NAN, 1.0)]], dots: true },
            Series {
                label: "huge",
                color: blue,
                lines: vec![vec![(-1e308, 1e308), (1e308, -1e308), (0.0, 0.0)]],
                dots: true,
            },
        ];
        for equal in [false, true] {
            assert!(xy_chart("", "", "", &odd, equal).to_png().is_ok());
            assert!(xy_chart("", "", "", &odd[..1], equal).to_png().is_ok());
            assert!(xy_chart("", "", "", &[], equal).to_png().is_ok());
            let flat = [Series { label: "c", color: blue, lines: vec![vec![(2.0, 5.0), (2.0, 5.0)]], dots: true }];
            assert!(count(&xy_chart("", "", "", &flat, equal), blue, 40) > 10);
        }
        // Many entries wrap onto more legend rows.
        let many: Vec<Series> =
            (0..12).map(|_| Series { label: "a long legend label", color: blue, lines: vec![], dots: false }).collect();
        assert!(xy_chart("", "", "", &many, false).height() > c.height() + LEGEND_ROW as u32);
    }

    #[test]
    fn frames_strip_and_stack_place_their_parts() {
        let a = Canvas::from_rgb(3, 2, vec![10; 18]).unwrap();
        let b = Canvas::from_rgb(5, 4, vec![20; 60]).unwrap();
        let s = Canvas::stack(&[&a, &b]);
        assert_eq!(
            (s.width(), s.height(), s.pixel(0, 0), s.pixel(4, 0), s.pixel(4, 5)),
            (5, 6, [10; 3], BACKGROUND, [20; 3])
        );
        let strip = frame_strip("last frames", &[("expert".into(), a.clone()), ("GCL".into(), b.clone())]);
        assert_eq!((strip.height(), strip.pixel(0, 44), strip.pixel(3 + 8, 44)), (48, [10; 3], [20; 3]));
        assert!(inked(&strip, 0..40) > 50, "title and labels are drawn");
        assert_eq!(frame_strip("", &[]).height(), 44);
        let mut small = Canvas::new(2, 2);
        small.blit(&b, 1, 1);
        assert_eq!((small.pixel(0, 0), small.pixel(1, 1)), (BACKGROUND, [20; 3]));
        for (x, y) in [(9, 9), (9, 0), (0, 9), (u32::MAX, u32::MAX)] {
            small.blit(&b, x, y);
        }
    }

    #[test]
    fn save_is_atomic_and_leaves_no_temporary_file() {
        let dir = std::env::temp_dir().join(format!("gcl-plot-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("plot.png");
        line_charts("a", &[("x", &[1.0, 2.0])]).save(&path).unwrap();
        Canvas::new(3, 2).save(&path).unwrap();
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("plot.png")]);
        assert_eq!(Canvas::from_png(&std::fs::read(&path).unwrap()).unwrap(), Canvas::new(3, 2));
        assert!(Canvas::new(0, 0).save(&path).is_err());
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn lines_are_clipped_to_the_window_and_broken_at_gaps() {
        let w = Window { x: (0.0, 1.0), y: (0.0, 1.0) };
        assert_eq!(w.clip(&[(0.5, 0.5), (2.0, 0.5)]), vec![vec![(0.5, 0.5), (1.0, 0.5)]]);
        assert_eq!(
            w.clip(&[(0.1, 0.1), (0.2, 0.2), (f64::NAN, 0.0), (0.3, 0.3)]),
            vec![vec![(0.1, 0.1), (0.2, 0.2)], vec![(0.3, 0.3)]]
        );
        // Out and back in: two pieces; wholly outside: none.
        let pieces = w.clip(&[(0.5, 0.5), (0.5, 2.0), (0.6, 0.5)]);
        assert_eq!(pieces.len(), 2);
        assert!(w.clip(&[(2.0, 2.0), (3.0, 3.0), (5.0, -1e308)]).is_empty());
        // Ends further apart than an f64 can say: skipped; far-away ends: inside the window.
        let pieces = w.clip(&[(-1e308, 0.5), (1e308, 0.5), (0.5, 0.5), (0.5, -1e300)]);
        assert!(pieces.iter().flatten().all(|&p| w.contains(p)), "{pieces:?}");
        assert_eq!(pieces.iter().flatten().filter(|&&p| p == (0.5, 0.0)).count(), 1, "{pieces:?}");
    }

    #[test]
    fn tick_labels_tell_neighbours_apart() {
        let f = tick_format((0.0, 1.0), 5);
        let labels = [f(&0.0), f(&0.2), f(&1.0), f(&(0.1 + 0.2)), f(&-2.8e-17)];
        assert_eq!(labels, ["0", "0.2", "1", "0.3", "0"]);
        let f = tick_format((1000.0, 1000.002), 5);
        assert_eq!([f(&1000.0004), f(&1000.0008)], ["1000.0004", "1000.0008"]);
        let f = tick_format((0.0, 3e6), 5);
        assert_eq!([f(&1e6), f(&1.5e6), f(&-5e-4)], ["1e6", "1.5e6", "0"]);
        assert_eq!([integer_ticks(&3.0), integer_ticks(&2.5)], ["3", ""]);
        let numbers =
            [fmt_num(0.0012345), fmt_num(123456.0), fmt_num(999.6), fmt_num(94.0), fmt_num(0.0), fmt_num(f64::NAN)];
        assert_eq!(numbers, ["1.23e-3", "1.23e5", "1000", "94", "0", "NaN"]);
        assert_eq!(axis_range(Some((2.0, 2.0))), (1.0, 3.0));
        assert_eq!(axis_range(Some((0.0, 0.0))), (-0.5, 0.5));
        assert_eq!(axis_range(Some((-0.004, -0.004))), (-0.006, -0.002));
        assert_eq!(axis_range(None), (0.0, 1.0));
        assert_eq!(exact_range((f64::NAN, 1.0)), (0.0, 1.0));
        assert_eq!(exact_range((1.0, 0.0)), (0.0, 1.0));
        assert_eq!(exact_range((-1e308, -1e305)), (-1.5e300, -0.5e300));
        assert_eq!(bounds([-1e308, -1e305, f64::NAN].into_iter()), Some((-1e300, -1e300)));
    }

    /// One of each figure, on data shaped like a run's (NaN gaps, a constant series, an empty
    /// one), saved and read back: every file decodes and has ink beyond its background. With
    /// `GCL_PLOT_SAMPLES=DIR` the files stay in DIR to look at after changing the layout.
    #[test]
    fn sample_figures() {
        let keep = std::env::var_os("GCL_PLOT_SAMPLES").map(std::path::PathBuf::from);
        let dir = keep
            .clone()
            .unwrap_or_else(|| std::env::temp_dir().join(format!("gcl-plot-samples-{}", std::process::id())));
        std::fs::create_dir_all(&dir).unwrap();
        let loss: Vec<f64> = (0..25).map(|k| 50.0 * (-0.2 * f64::from(k)).exp() + 3.0).collect();
        let ess: Vec<f64> = (0..25).map(|k| if k == 7 { f64::NAN } else { 1.0 + 0.1 * f64::from(k) }).collect();
        let flat = [0.0042; 25];
        let lines = line_charts(
            "gcl train",
            &[
                ("IOC loss (last minibatch)", &loss),
                ("effective sample size", &ess),
                ("constant", &flat),
                ("no data yet", &[]),
            ],
        );
        lines.save(&dir.join("line_charts.png")).unwrap();
        let (nx, ny) = (120u32, 100u32);
        let field: Vec<f64> = (0..ny)
            .flat_map(|j| {
                (0..nx).map(move |i| {
                    let (x, y) = (-1.0 + 3.0 * f64::from(i) / 119.0, -0.5 + 2.0 * f64::from(j) / 99.0);
                    (x - 1.5).powi(2) + (y - 1.0).powi(2) + 0.3 * (3.0 * x).sin()
                })
            })
            .collect();
        let demo: Vec<Vec<(f64, f64)>> = (0..3)
            .map(|k| {
                (0..=20)
                    .map(|t| {
                        let s = f64::from(t) / 20.0;
                        (-0.8 + 2.3 * s, -0.3 + 0.2 * f64::from(k) + (1.1 - 0.2 * f64::from(k)) * s * s)
                    })
                    .collect()
            })
            .collect();
        let samples: Vec<Vec<(f64, f64)>> = (0..4)
            .map(|k| {
                (0..=20)
                    .map(|t| {
                        let s = f64::from(t) / 20.0;
                        (-0.8 + 2.0 * s + 0.05 * f64::from(k), -0.3 + 1.0 * s + 0.1 * (9.0 * s + f64::from(k)).sin())
                    })
                    .collect()
            })
            .collect();
        let overlays = [
            Overlay { label: "demos", color: [255, 255, 255], width: 2, lines: demo.clone(), end_marker: true },
            Overlay {
                label: "latest samples",
                color: [230, 60, 40],
                width: 1,
                lines: samples.clone(),
                end_marker: true,
            },
        ];
        heat_map(
            "learned cost (v = 0), iteration 7",
            &field,
            nx as usize,
            ny as usize,
            (-1.0, 2.0),
            (-0.5, 1.5),
            &overlays,
        )
        .save(&dir.join("heat_map.png"))
        .unwrap();
        let curve = |f: f64| vec![(0.0, 1.0 * f), (40.0, 0.6 * f), (80.0, 0.35 * f), (120.0, 0.3 * f)];
        let series = [
            Series { label: "GCL, random init", color: PALETTE[0], lines: vec![curve(1.0)], dots: true },
            Series { label: "GCL, demo init", color: PALETTE[1], lines: vec![curve(0.8)], dots: true },
            Series { label: "RelEnt IRL (re-optimized)", color: PALETTE[3], lines: vec![curve(1.3)], dots: true },
            Series { label: "demos", color: PALETTE[5], lines: vec![vec![(0.0, 0.1), (120.0, 0.1)]], dots: false },
        ];
        let xy = xy_chart("nav2d: distance at the last step", "samples used", "distance", &series, false);
        xy.save(&dir.join("xy_chart.png")).unwrap();
        let sketch = [
            Series { label: "demos", color: PALETTE[5], lines: demo, dots: false },
            Series { label: "GCL, random init", color: PALETTE[0], lines: samples, dots: false },
        ];
        xy_chart("nav2d: final samples, state[0] vs state[1] (seed 0)", "state[0]", "state[1]", &sketch, true)
            .save(&dir.join("trajectories.png"))
            .unwrap();
        Canvas::stack(&[&xy, &lines]).save(&dir.join("stack.png")).unwrap();
        let frame =
            Canvas::from_rgb(160, 120, (0..160 * 120).flat_map(|i| [(i % 160) as u8, 90, 140]).collect()).unwrap();
        frame_strip(
            "nav2d: last frame, condition 0 (seed 0)",
            &[("expert (demos)".into(), frame.clone()), ("GCL, random init".into(), frame)],
        )
        .save(&dir.join("frames.png"))
        .unwrap();
        for name in ["line_charts", "heat_map", "xy_chart", "trajectories", "stack", "frames"] {
            let bytes = std::fs::read(dir.join(format!("{name}.png"))).unwrap();
            let c = Canvas::from_png(&bytes).unwrap_or_else(|| panic!("{name}.png does not decode"));
            assert!(c.width() >= 200 && c.height() >= 150, "{name}.png is {}×{}", c.width(), c.height());
            let background = c.pixel(0, 0);
            let ink = (0..c.height())
                .step_by(3)
                .flat_map(|y| (0..c.width()).step_by(3).map(move |x| (x, y)))
                .filter(|&(x, y)| c.pixel(x, y) != background)
                .count();
            assert!(ink > 200, "{name}.png is nearly blank ({ink} sampled pixels off the background)");
        }
        if keep.is_none() {
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }
}
