//! PNG plots for run folders, with no dependency beyond `png`: stacked line charts of training
//! curves and heat maps of 2D cost fields with trajectories drawn over them. Text comes from a
//! built-in 5×7 bitmap font so that no font files or system libraries are needed. Nothing here
//! panics on odd data: non-finite values are skipped and degenerate ranges draw something sensible.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

const WHITE: [u8; 3] = [255, 255, 255];
const TEXT: [u8; 3] = [30, 30, 30];
const FRAME: [u8; 3] = [150, 150, 150];
const LINE: [u8; 3] = [31, 95, 191];
const MISSING: [u8; 3] = [200, 200, 200];

/// A clip rectangle in pixels, inclusive: `(x0, y0, x1, y1)`.
type Rect = (i64, i64, i64, i64);

/// An RGB raster image.
pub struct Canvas {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

impl Canvas {
    /// A `width`×`height` canvas with a white background.
    pub fn new(width: u32, height: u32) -> Canvas {
        Canvas { width, height, rgb: vec![255; width as usize * height as usize * 3] }
    }

    /// The width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// The height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The color at `(x, y)`, `y` counted from the top; outside the canvas it reads as the white
    /// background, so that probing near edges never panics.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        if x >= self.width || y >= self.height {
            return WHITE;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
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

    /// A canvas holding `rgb` (row-major `[height, width, 3]`), e.g. a rendered frame; `None`
    /// when the sizes disagree.
    pub fn from_rgb(width: u32, height: u32, rgb: Vec<u8>) -> Option<Canvas> {
        (rgb.len() == width as usize * height as usize * 3).then_some(Canvas { width, height, rgb })
    }

    /// Decodes an 8-bit RGB or RGBA PNG (what [`Canvas::to_png`] and renderers write).
    pub fn from_png(bytes: &[u8]) -> Option<Canvas> {
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().ok()?;
        let mut buf = vec![0; reader.output_buffer_size()?];
        let info = reader.next_frame(&mut buf).ok()?;
        let (w, h) = (info.width, info.height);
        let px = &buf[..info.buffer_size()];
        let rgb = match (info.color_type, info.bit_depth) {
            (png::ColorType::Rgb, png::BitDepth::Eight) => px.to_vec(),
            (png::ColorType::Rgba, png::BitDepth::Eight) => px.chunks(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
            _ => return None,
        };
        Canvas::from_rgb(w, h, rgb)
    }

    /// Copies `src` with its top-left corner at `(x, y)`, clipped to this canvas.
    pub fn blit(&mut self, src: &Canvas, x: u32, y: u32) {
        for sy in 0..src.height {
            for sx in 0..src.width {
                self.put(i64::from(x + sx), i64::from(y + sy), src.pixel(sx, sy));
            }
        }
    }

    /// Draws `text` with its top-left corner at `(x, y)` in the built-in 5×7 font, each font pixel
    /// a `scale`×`scale` square (clamped to 1..=16). Characters outside the font draw as a box.
    pub fn draw_text(&mut self, x: i32, y: i32, text: &str, color: [u8; 3], scale: u32) {
        let s = i64::from(scale.clamp(1, 16));
        let mut cx = i64::from(x);
        for c in text.chars() {
            for (row, bits) in glyph(c).iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.fill_rect(cx + col * s, i64::from(y) + row as i64 * s, s, s, color);
                    }
                }
            }
            cx += 6 * s;
        }
    }

    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && x < i64::from(self.width) && y < i64::from(self.height) {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    fn fill_rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: [u8; 3]) {
        // Clamp first so that a huge rectangle costs only the visible pixels.
        let (x0, y0) = (x.max(0), y.max(0));
        let (x1, y1) =
            (x.saturating_add(w).min(i64::from(self.width)), y.saturating_add(h).min(i64::from(self.height)));
        for yy in y0..y1 {
            for xx in x0..x1 {
                self.put(xx, yy, c);
            }
        }
    }

    fn frame(&mut self, r: Rect, c: [u8; 3]) {
        self.fill_rect(r.0, r.1, r.2 - r.0 + 1, 1, c);
        self.fill_rect(r.0, r.3, r.2 - r.0 + 1, 1, c);
        self.fill_rect(r.0, r.1, 1, r.3 - r.1 + 1, c);
        self.fill_rect(r.2, r.1, 1, r.3 - r.1 + 1, c);
    }

    /// A square brush of side `width` centred on `(x, y)`, kept inside `clip`.
    fn brush(&mut self, x: i64, y: i64, width: i64, c: [u8; 3], clip: Rect) {
        let lo = -(width - 1) / 2;
        for dy in lo..lo + width {
            for dx in lo..lo + width {
                let (px, py) = (x + dx, y + dy);
                if px >= clip.0 && px <= clip.2 && py >= clip.1 && py <= clip.3 {
                    self.put(px, py, c);
                }
            }
        }
    }

    fn disc(&mut self, x: i64, y: i64, r: i64, c: [u8; 3], clip: Rect) {
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= r * r + r {
                    self.brush(x + dx, y + dy, 1, c, clip);
                }
            }
        }
    }

    /// A segment in pixel coordinates (any finite or non-finite values), clipped to `clip` before
    /// rasterizing so that far-away endpoints cost nothing and never wrap around.
    fn line(&mut self, a: (f64, f64), b: (f64, f64), width: u32, c: [u8; 3], clip: Rect) {
        let r = (clip.0 as f64, clip.1 as f64, clip.2 as f64, clip.3 as f64);
        let Some((a, b)) = clip_segment(a, b, r) else { return };
        let (mut x, mut y) = (a.0.round() as i64, a.1.round() as i64);
        let (x1, y1) = (b.0.round() as i64, b.1.round() as i64);
        let (dx, dy) = ((x1 - x).abs(), -(y1 - y).abs());
        let (sx, sy) = (if x < x1 { 1 } else { -1 }, if y < y1 { 1 } else { -1 });
        let mut err = dx + dy;
        let w = i64::from(width.clamp(1, 4));
        loop {
            self.brush(x, y, w, c, clip);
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
}

/// Liang–Barsky clipping of the segment `a`–`b` to the rectangle `(x0, y0, x1, y1)`.
fn clip_segment(a: (f64, f64), b: (f64, f64), r: (f64, f64, f64, f64)) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    if ![a.0, a.1, dx, dy].iter().all(|v| v.is_finite()) {
        return None;
    }
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [(-dx, a.0 - r.0), (dx, r.2 - a.0), (-dy, a.1 - r.1), (dy, r.3 - a.1)] {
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
    Some(((a.0 + t0 * dx, a.1 + t0 * dy), (a.0 + t1 * dx, a.1 + t1 * dy)))
}

/// Where `v` lies in `[lo, hi]`, clamped to `[0, 1]`; the middle when the range is empty. Halving
/// first keeps `hi - lo` finite even for ranges spanning most of `f64`.
fn unit(v: f64, lo: f64, hi: f64) -> f64 {
    let t = (v * 0.5 - lo * 0.5) / (hi * 0.5 - lo * 0.5);
    if hi > lo && t.is_finite() { t.clamp(0.0, 1.0) } else { 0.5 }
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
        let s = format!("{v:.2e}");
        return match s.split_once('e') {
            Some((m, e)) => format!("{}e{e}", trim_zeros(m)),
            None => s,
        };
    }
    let decimals = (2 - a.log10().floor() as i64).max(0) as usize;
    trim_zeros(&format!("{v:.decimals$}")).to_string()
}

fn trim_zeros(s: &str) -> &str {
    if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.') } else { s }
}

fn text_width(text: &str, scale: i64) -> i64 {
    (text.chars().count() as i64 * 6 - 1).max(0) * scale
}

/// The 5×7 font: each glyph's seven rows as the bytes of a `u64`, top row first, bit 4 of a row
/// the leftmost column.
#[rustfmt::skip]
const FONT: [(char, u64); 83] = [
    ('0', 0x0E11131519110E), ('1', 0x040C040404040E), ('2', 0x0E11010204081F), ('3', 0x1F02040201110E),
    ('4', 0x02060A121F0202), ('5', 0x1F101E0101110E), ('6', 0x0608101E11110E), ('7', 0x1F010204080808),
    ('8', 0x0E11110E11110E), ('9', 0x0E11110F01020C), ('A', 0x0E11111F111111), ('B', 0x1E11111E11111E),
    ('C', 0x0E11101010110E), ('D', 0x1C12111111121C), ('E', 0x1F10101E10101F), ('F', 0x1F10101E101010),
    ('G', 0x0E11101711110F), ('H', 0x1111111F111111), ('I', 0x0E04040404040E), ('J', 0x0702020202120C),
    ('K', 0x11121418141211), ('L', 0x1010101010101F), ('M', 0x111B1515111111), ('N', 0x11111915131111),
    ('O', 0x0E11111111110E), ('P', 0x1E11111E101010), ('Q', 0x0E11111115120D), ('R', 0x1E11111E141211),
    ('S', 0x0F10100E01011E), ('T', 0x1F040404040404), ('U', 0x1111111111110E), ('V', 0x11111111110A04),
    ('W', 0x1111111515150A), ('X', 0x11110A040A1111), ('Y', 0x1111110A040404), ('Z', 0x1F01020408101F),
    ('a', 0x00000E010F110F), ('b', 0x1010161911111E), ('c', 0x00000E1010110E), ('d', 0x01010D1311110F),
    ('e', 0x00000E111F100E), ('f', 0x0609081C080808), ('g', 0x00000F110F010E), ('h', 0x10101619111111),
    ('i', 0x04000C0404040E), ('j', 0x0200060202120C), ('k', 0x10101214181412), ('l', 0x0C04040404040E),
    ('m', 0x00001A15151111), ('n', 0x00001619111111), ('o', 0x00000E1111110E), ('p', 0x00001E111E1010),
    ('q', 0x00000D130F0101), ('r', 0x00001619101010), ('s', 0x00000E100E011E), ('t', 0x08081C08080906),
    ('u', 0x0000111111130D), ('v', 0x00001111110A04), ('w', 0x0000111115150A), ('x', 0x0000110A040A11),
    ('y', 0x000011110F010E), ('z', 0x00001F0204081F), (' ', 0x00000000000000), ('.', 0x00000000000C0C),
    (',', 0x000000000C0408), ('-', 0x0000001F000000), ('+', 0x0004041F040400), (':', 0x000C0C000C0C00),
    ('=', 0x00001F001F0000), ('(', 0x02040808080402), (')', 0x08040202020408), ('/', 0x00010204081000),
    ('_', 0x0000000000001F), ('[', 0x0E08080808080E), (']', 0x0E02020202020E), ('%', 0x18190204081303),
    ('\'', 0x0C040800000000), ('<', 0x02040810080402), ('>', 0x08040201020408), ('!', 0x04040404040004),
    ('?', 0x0E110102040004), ('*', 0x0004150E150400), ('#', 0x0A0A1F0A1F0A0A),
];

/// Drawn for characters the font lacks, so that they still take their space visibly.
const NO_GLYPH: u64 = 0x1F11111111111F;

fn glyph(c: char) -> [u8; 7] {
    let bits = FONT.iter().find(|g| g.0 == c).map_or(NO_GLYPH, |g| g.1);
    std::array::from_fn(|row| (bits >> (8 * (6 - row))) as u8 & 0x1F)
}

const CHART_W: u32 = 640;
const CHART_TOP: i64 = 28;
const PANEL_H: i64 = 160;
const CHART_LEFT: i64 = 72;
const CHART_RIGHT: i64 = 16;

/// Stacked line-chart panels, one per `(name, values)` series against the index (iteration
/// number). Each panel has a frame, the series as a polyline with dots (broken at non-finite
/// values, which are skipped), the name as a title, the min and max values at the left axis and
/// the first and last iteration index under the x axis.
pub fn line_charts(title: &str, series: &[(&str, &[f64])]) -> Canvas {
    let height = CHART_TOP + PANEL_H * series.len() as i64 + 10;
    let mut c = Canvas::new(CHART_W, u32::try_from(height).unwrap_or(u32::MAX));
    c.draw_text(CHART_LEFT as i32, 8, title, TEXT, 2);
    for (i, (name, values)) in series.iter().enumerate() {
        let y0 = CHART_TOP + PANEL_H * i as i64;
        let r: Rect = (CHART_LEFT, y0 + 16, i64::from(CHART_W) - CHART_RIGHT, y0 + PANEL_H - 24);
        c.draw_text(r.0 as i32, y0 as i32 + 5, name, TEXT, 1);
        c.frame(r, FRAME);
        let (lo, hi) = values
            .iter()
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
        if values.is_empty() {
            continue;
        }
        let last = values.len() - 1;
        let last_label = last.to_string();
        c.draw_text(r.0 as i32, r.3 as i32 + 5, "0", TEXT, 1);
        c.draw_text((r.2 - text_width(&last_label, 1)) as i32, r.3 as i32 + 5, &last_label, TEXT, 1);
        if lo > hi {
            continue;
        }
        // A constant series gets its one value once, level with its line.
        let labels = if hi > lo {
            vec![(fmt_num(hi), r.1), (fmt_num(lo), r.3 - 6)]
        } else {
            vec![(fmt_num(lo), (r.1 + r.3) / 2 - 3)]
        };
        for (label, y) in labels {
            c.draw_text((r.0 - 5 - text_width(&label, 1)) as i32, y as i32, &label, TEXT, 1);
        }
        // An inset keeps the dots at the extremes off the frame.
        let inner = (r.0 + 4, r.1 + 4, r.2 - 4, r.3 - 4);
        let to_px = |k: usize, v: f64| {
            let x = if last == 0 { 0.5 } else { k as f64 / last as f64 };
            (
                inner.0 as f64 + x * (inner.2 - inner.0) as f64,
                inner.3 as f64 - unit(v, lo, hi) * (inner.3 - inner.1) as f64,
            )
        };
        let mut prev: Option<(f64, f64)> = None;
        for (k, &v) in values.iter().enumerate() {
            if !v.is_finite() {
                prev = None;
                continue;
            }
            let p = to_px(k, v);
            if let Some(q) = prev {
                c.line(q, p, 2, LINE, r);
            }
            c.disc(p.0.round() as i64, p.1.round() as i64, 2, LINE, r);
            prev = Some(p);
        }
    }
    c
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

const MAP_LEFT: i64 = 64;
const MAP_TOP: i64 = 34;
const MAP_W: i64 = 560;
const MAP_H: i64 = 480;
const BAR_GAP: i64 = 16;
const BAR_W: i64 = 18;
const MAP_RIGHT: i64 = 64;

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

/// Legend entries laid out in rows from `left` within `width`: each entry's `(x, row)` and the
/// number of rows.
fn legend_layout<'a>(labels: impl Iterator<Item = &'a str>, left: i64, width: i64) -> (Vec<(i64, i64)>, i64) {
    let mut items = Vec::new();
    let (mut lx, mut rows) = (left, 1i64);
    for label in labels {
        let w = 34 + text_width(label, 1) + 18;
        if lx + w > width - 8 && lx > left {
            (lx, rows) = (left, rows + 1);
        }
        items.push((lx, rows - 1));
        lx += w;
    }
    (items, rows)
}

/// A 2D scalar field as a heat map with trajectories drawn over it.
///
/// `field` is row-major `[ny, nx]`, sampled on a regular grid whose first and last columns lie at
/// `x_range.0` and `x_range.1` and whose first and last rows lie at `y_range.0` and `y_range.1`;
/// y points up, so row 0 is at the bottom. Values are bilinearly interpolated and colored with
/// viridis between the finite min and max (the top clipped at the 95th percentile when a few
/// outliers dominate); missing or non-finite cells are gray. A colorbar at the right shows the
/// scale. Each overlay's polylines are clipped to the plot area; a legend lists the labels.
pub fn heat_map(
    title: &str,
    field: &[f64],
    nx: usize,
    ny: usize,
    x_range: (f64, f64),
    y_range: (f64, f64),
    overlays: &[Overlay],
) -> Canvas {
    // Lay the legend out first: its rows set the image height.
    let width = MAP_LEFT + MAP_W + BAR_GAP + BAR_W + MAP_RIGHT;
    let (items, rows) = legend_layout(overlays.iter().map(|o| o.label), MAP_LEFT, width);
    let legend_top = MAP_TOP + MAP_H + 24;
    let height = legend_top + if overlays.is_empty() { 0 } else { rows * 16 } + 8;
    let mut c = Canvas::new(width as u32, height as u32);
    c.draw_text(MAP_LEFT as i32, 10, title, TEXT, 2);

    let cell =
        |i: usize, j: usize| i.checked_mul(nx).and_then(|k| k.checked_add(j)).and_then(|k| field.get(k)).copied();
    let n = nx.saturating_mul(ny).min(field.len());
    let range = color_range(field[..n].iter().copied());
    let plot: Rect = (MAP_LEFT, MAP_TOP, MAP_LEFT + MAP_W - 1, MAP_TOP + MAP_H - 1);
    for py in 0..MAP_H {
        // Pixel centres map onto the grid nodes: node 0 at the first pixel's edge, n-1 at the last.
        let gy = (1.0 - (py as f64 + 0.5) / MAP_H as f64) * ny.saturating_sub(1) as f64;
        for px in 0..MAP_W {
            let gx = (px as f64 + 0.5) / MAP_W as f64 * nx.saturating_sub(1) as f64;
            let v = sample(&cell, gx, gy, nx, ny);
            let color = match (v, range) {
                (Some(v), Some((lo, hi, _))) => colormap(unit(v, lo, hi)),
                _ => MISSING,
            };
            c.put(MAP_LEFT + px, MAP_TOP + py, color);
        }
    }
    c.frame((plot.0 - 1, plot.1 - 1, plot.2 + 1, plot.3 + 1), FRAME);
    let (xl, xh) = (fmt_num(x_range.0), fmt_num(x_range.1));
    c.draw_text(plot.0 as i32, plot.3 as i32 + 6, &xl, TEXT, 1);
    c.draw_text((plot.2 - text_width(&xh, 1)) as i32, plot.3 as i32 + 6, &xh, TEXT, 1);
    for (label, y) in [(fmt_num(y_range.1), plot.1), (fmt_num(y_range.0), plot.3 - 6)] {
        c.draw_text((plot.0 - 6 - text_width(&label, 1)) as i32, y as i32, &label, TEXT, 1);
    }

    let bx = plot.2 + 1 + BAR_GAP;
    for py in 0..MAP_H {
        c.fill_rect(bx, MAP_TOP + py, BAR_W, 1, colormap(1.0 - (py as f64 + 0.5) / MAP_H as f64));
    }
    c.frame((bx - 1, plot.1 - 1, bx + BAR_W, plot.3 + 1), FRAME);
    if let Some((lo, hi, clipped)) = range {
        let top = if clipped { format!(">{}", fmt_num(hi)) } else { fmt_num(hi) };
        c.draw_text((bx + BAR_W + 5) as i32, plot.1 as i32, &top, TEXT, 1);
        c.draw_text((bx + BAR_W + 5) as i32, plot.3 as i32 - 6, &fmt_num(lo), TEXT, 1);
    }

    let to_px = |(x, y): (f64, f64)| {
        let u = (x - x_range.0) / (x_range.1 - x_range.0);
        let v = (y - y_range.0) / (y_range.1 - y_range.0);
        (MAP_LEFT as f64 + u * MAP_W as f64, MAP_TOP as f64 + (1.0 - v) * MAP_H as f64)
    };
    for o in overlays {
        for line in &o.lines {
            let pts: Vec<(f64, f64)> = line.iter().map(|&p| to_px(p)).collect();
            for w in pts.windows(2) {
                c.line(w[0], w[1], o.width, o.color, plot);
            }
            if let [p] = pts.as_slice() {
                c.line(*p, *p, o.width, o.color, plot);
            }
            if let (true, Some(&p)) = (o.end_marker, pts.last()) {
                marker(&mut c, p, o.color, plot);
            }
        }
    }
    for (o, &(x, row)) in overlays.iter().zip(&items) {
        let y = legend_top + row * 16;
        c.line((x as f64, (y + 3) as f64), ((x + 24) as f64, (y + 3) as f64), o.width, o.color, (0, 0, width, height));
        if o.end_marker {
            marker(&mut c, ((x + 24) as f64, (y + 3) as f64), o.color, (0, 0, width, height));
        }
        c.draw_text((x + 34) as i32, y as i32, o.label, TEXT, 1);
    }
    c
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

/// Distinguishable line colors for series, in order.
pub const PALETTE: [[u8; 3]; 6] =
    [[31, 119, 180], [214, 39, 40], [44, 160, 44], [255, 127, 14], [148, 103, 189], [90, 90, 90]];

/// Series of points on shared axes with a legend: curves (distance against samples, cost
/// against time) or 2D trajectory sketches (`equal_aspect`: one unit is as long on both axes).
/// Axis labels show the data range; non-finite points break a line.
pub fn xy_chart(title: &str, x_label: &str, y_label: &str, series: &[Series], equal_aspect: bool) -> Canvas {
    const LEFT: i64 = 72;
    const TOP: i64 = 46;
    const W: i64 = 560;
    const H: i64 = 400;
    let width = LEFT + W + 24;
    let (mut lo, mut hi) = ((f64::INFINITY, f64::INFINITY), (f64::NEG_INFINITY, f64::NEG_INFINITY));
    for &(x, y) in series.iter().flat_map(|s| s.lines.iter().flatten()) {
        if x.is_finite() && y.is_finite() {
            lo = (lo.0.min(x), lo.1.min(y));
            hi = (hi.0.max(x), hi.1.max(y));
        }
    }
    // No finite point at all: a unit frame.
    if lo.0 > hi.0 {
        (lo, hi) = ((0.0, 0.0), (1.0, 1.0));
    }
    let pad = |a: f64, b: f64| if b > a { 0.04 * (b - a) } else { 0.5 * a.abs().max(1.0) };
    let (mut xr, mut yr) =
        ((lo.0 - pad(lo.0, hi.0), hi.0 + pad(lo.0, hi.0)), (lo.1 - pad(lo.1, hi.1), hi.1 + pad(lo.1, hi.1)));
    if equal_aspect {
        // Widen the narrower range so that data units per pixel agree.
        let per_px = ((xr.1 - xr.0) / W as f64).max((yr.1 - yr.0) / H as f64);
        let (cx, cy) = (0.5 * (xr.0 + xr.1), 0.5 * (yr.0 + yr.1));
        xr = (cx - 0.5 * per_px * W as f64, cx + 0.5 * per_px * W as f64);
        yr = (cy - 0.5 * per_px * H as f64, cy + 0.5 * per_px * H as f64);
    }
    let (items, rows) = legend_layout(series.iter().map(|s| s.label), LEFT, width);
    let legend_top = TOP + H + 34;
    let height = legend_top + rows * 16 + 8;
    let mut c = Canvas::new(width as u32, height as u32);
    let scale = if text_width(title, 2) <= width - LEFT { 2 } else { 1 };
    c.draw_text(LEFT as i32, 8, title, TEXT, scale as u32);
    let plot: Rect = (LEFT, TOP, LEFT + W - 1, TOP + H - 1);
    c.frame(plot, FRAME);
    let (xl, xh) = (fmt_num(xr.0), fmt_num(xr.1));
    c.draw_text(plot.0 as i32, plot.3 as i32 + 6, &xl, TEXT, 1);
    c.draw_text((plot.2 - text_width(&xh, 1)) as i32, plot.3 as i32 + 6, &xh, TEXT, 1);
    c.draw_text(((plot.0 + plot.2) / 2 - text_width(x_label, 1) / 2) as i32, plot.3 as i32 + 18, x_label, TEXT, 1);
    for (label, y) in [(fmt_num(yr.1), plot.1), (fmt_num(yr.0), plot.3 - 6)] {
        c.draw_text((plot.0 - 6 - text_width(&label, 1)) as i32, y as i32, &label, TEXT, 1);
    }
    c.draw_text(LEFT as i32, (TOP - 12) as i32, y_label, TEXT, 1);
    let to_px = |(x, y): (f64, f64)| {
        let u = (x - xr.0) / (xr.1 - xr.0);
        let v = (y - yr.0) / (yr.1 - yr.0);
        (LEFT as f64 + u * (W - 1) as f64, TOP as f64 + (1.0 - v) * (H - 1) as f64)
    };
    for s in series {
        for line in &s.lines {
            let mut prev: Option<(f64, f64)> = None;
            for &p in line {
                if !(p.0.is_finite() && p.1.is_finite()) {
                    prev = None;
                    continue;
                }
                let q = to_px(p);
                if let Some(r) = prev {
                    c.line(r, q, 2, s.color, plot);
                }
                if s.dots {
                    c.disc(q.0.round() as i64, q.1.round() as i64, 3, s.color, plot);
                }
                prev = Some(q);
            }
        }
    }
    for (s, &(x, row)) in series.iter().zip(&items) {
        let y = legend_top + row * 16;
        c.line((x as f64, (y + 3) as f64), ((x + 24) as f64, (y + 3) as f64), 2, s.color, (0, 0, width, height));
        c.draw_text((x + 34) as i32, y as i32, s.label, TEXT, 1);
    }
    c
}

/// A dot with a dark rim, so that it stands out on both ends of the colormap.
fn marker(c: &mut Canvas, p: (f64, f64), color: [u8; 3], clip: Rect) {
    if !(p.0.is_finite() && p.1.is_finite()) {
        return;
    }
    let (x, y) = (p.0.round().clamp(-1e9, 1e9) as i64, p.1.round().clamp(-1e9, 1e9) as i64);
    c.disc(x, y, 5, TEXT, clip);
    c.disc(x, y, 4, color, clip);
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

/// Writes `canvas` as PNG to `path` atomically: to a temporary file next to it, then renamed over
/// it, so that a reader never sees a half-written plot.
pub fn save_png(canvas: &Canvas, path: &Path) -> std::io::Result<()> {
    static SEQ: AtomicU64 = AtomicU64::new(0);
    let bytes = canvas.to_png()?;
    let name = path.file_name().ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "no file name"))?;
    let seq = SEQ.fetch_add(1, Ordering::Relaxed);
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".{}.{seq}.tmp", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let result = std::fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(&bytes).and_then(|()| f.sync_all()))
        .and_then(|()| std::fs::rename(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    fn is_color(a: [u8; 3], b: [u8; 3], tol: i32) -> bool {
        (0..3).all(|k| (i32::from(a[k]) - i32::from(b[k])).abs() <= tol)
    }

    #[test]
    fn png_round_trips() {
        let mut c = Canvas::new(37, 21);
        c.draw_text(1, 1, "Ab1.e-θ", [200, 10, 30], 1);
        c.line((0.0, 20.0), (36.0, 0.0), 2, [0, 120, 0], (0, 0, 36, 20));
        let bytes = c.to_png().unwrap();
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (37, 21));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(&buf[..info.buffer_size()], &c.rgb[..]);
        assert!(c.rgb.iter().any(|&b| b != 255));
    }

    #[test]
    fn text_draws_glyphs_and_a_box_for_unknown_characters() {
        let mut c = Canvas::new(20, 10);
        c.draw_text(0, 0, "θ", TEXT, 1);
        // The fallback box: corners set, centre empty.
        assert_eq!((c.pixel(0, 0), c.pixel(4, 6), c.pixel(2, 3)), (TEXT, TEXT, WHITE));
        c.draw_text(-100, -100, "far away", TEXT, 50);
        assert_eq!(fmt_num(0.00123), "1.23e-3");
        assert_eq!(fmt_num(123456.0), "1.23e5");
        assert_eq!(
            (fmt_num(1.5), fmt_num(-2.0), fmt_num(0.0123), fmt_num(999.6)),
            ("1.5".into(), "-2".into(), "0.0123".into(), "1000".into())
        );
    }

    #[test]
    fn the_font_covers_what_labels_need() {
        let needed = ('0'..='9').chain('A'..='Z').chain('a'..='z').chain(" .,-+:=()/_[]%'".chars());
        for c in needed {
            assert!(FONT.iter().any(|g| g.0 == c), "{c:?} missing");
            assert!(c == ' ' || glyph(c) != [0; 7], "{c:?} blank");
        }
        assert_eq!(glyph('‖'), glyph('θ'));
    }

    #[test]
    fn heat_map_is_drawn_with_y_up() {
        // The field grows with the row index, i.e. with y.
        let (nx, ny) = (5, 4);
        let field: Vec<f64> = (0..ny).flat_map(|i| (0..nx).map(move |_| i as f64)).collect();
        let c = heat_map("y up", &field, nx, ny, (0.0, 1.0), (-1.0, 1.0), &[]);
        let (x, bottom, top) = ((MAP_LEFT + 1) as u32, (MAP_TOP + MAP_H - 2) as u32, (MAP_TOP + 1) as u32);
        assert!(is_color(c.pixel(x, bottom), VIRIDIS[0], 6), "{:?}", c.pixel(x, bottom));
        assert!(is_color(c.pixel(x, top), VIRIDIS[8], 6), "{:?}", c.pixel(x, top));
        // And the colorbar agrees: high at the top.
        let bx = (MAP_LEFT + MAP_W + BAR_GAP + BAR_W / 2) as u32;
        assert!(is_color(c.pixel(bx, top), VIRIDIS[8], 6) && is_color(c.pixel(bx, bottom), VIRIDIS[0], 6));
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
    fn overlays_color_their_mapped_pixels_and_clip_the_rest() {
        let red = [255, 0, 0];
        let overlay = Overlay {
            label: "demo ‖θ‖",
            color: red,
            width: 3,
            lines: vec![
                vec![(0.25, 0.25), (0.75, 0.75)],
                vec![(-5.0, 0.9), (0.5, 0.9), (1e300, f64::NAN), (f64::INFINITY, 0.0), (-1e308, 1e308)],
                vec![(2.0, 2.0)],
                vec![],
            ],
            end_marker: true,
        };
        let field = [0.0, 1.0, f64::NAN, f64::INFINITY];
        let c = heat_map("overlay", &field, 2, 2, (0.0, 1.0), (0.0, 1.0), &[overlay]);
        let at = |x: f64, y: f64| {
            c.pixel((MAP_LEFT as f64 + x * MAP_W as f64) as u32, (MAP_TOP as f64 + (1.0 - y) * MAP_H as f64) as u32)
        };
        assert_eq!(at(0.5, 0.5), red);
        assert_eq!(at(0.3, 0.3), red);
        assert_eq!(at(0.02, 0.9), red);
        assert_ne!(at(0.5, 0.3), red);
        assert_ne!(at(0.8, 0.2), red);
        // Left of the plot area the clipped part of the second line is not drawn.
        let y = (MAP_TOP as f64 + 0.1 * MAP_H as f64) as u32;
        assert!((0..MAP_LEFT as u32 - 2).all(|x| c.pixel(x, y) != red));
    }

    #[test]
    fn heat_map_survives_degenerate_input() {
        let f = [f64::NAN; 4];
        for (nx, ny, range) in
            [(0, 0, (0.0, 1.0)), (2, 2, (1.0, 1.0)), (9, 9, (f64::NAN, 1.0)), (usize::MAX, 2, (0.0, 1.0))]
        {
            let o = Overlay {
                label: "",
                color: [0; 3],
                width: 0,
                lines: vec![vec![(0.5, 0.5), (0.6, 0.6)]],
                end_marker: true,
            };
            let c = heat_map("", &f, nx, ny, range, range, &[o]);
            assert!(c.to_png().is_ok());
        }
        let constant = heat_map("", &[3.0; 6], 3, 2, (0.0, 1.0), (0.0, 1.0), &[]);
        assert!(is_color(constant.pixel(MAP_LEFT as u32 + 5, MAP_TOP as u32 + 5), colormap(0.5), 0));
    }

    #[test]
    fn line_charts_handle_empty_nan_and_constant_series() {
        let empty: &[f64] = &[];
        let nan = [f64::NAN, f64::NAN];
        let constant = [2.0; 5];
        let mixed = [1.0, f64::INFINITY, 3.0, -1e308, 1e308];
        let c = line_charts("run", &[("empty", empty), ("nan", &nan), ("constant", &constant), ("mixed", &mixed)]);
        assert_eq!((c.width(), c.height()), (640, (CHART_TOP + 4 * PANEL_H + 10) as u32));
        let line_pixels = |panel: i64| {
            let ys = (CHART_TOP + panel * PANEL_H) as u32..(CHART_TOP + (panel + 1) * PANEL_H) as u32;
            ys.flat_map(|y| (0..640).map(move |x| (x, y))).filter(|&(x, y)| c.pixel(x, y) == LINE).count()
        };
        assert_eq!((line_pixels(0), line_pixels(1)), (0, 0));
        assert!(line_pixels(2) > 100 && line_pixels(3) > 100);
        let none = line_charts("", &[]);
        assert_eq!((none.width(), none.height()), (640, (CHART_TOP + 10) as u32));
        assert!(line_charts("one", &[("single", &[4.0])]).to_png().is_ok());
    }

    #[test]
    fn save_png_is_atomic_and_leaves_no_temporary_file() {
        let dir = std::env::temp_dir().join(format!("plot_png_test_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("plot.png");
        save_png(&line_charts("a", &[("x", &[1.0, 2.0])]), &path).unwrap();
        save_png(&Canvas::new(3, 2), &path).unwrap();
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("plot.png")]);
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(&[137, 80, 78, 71, 13, 10, 26, 10]));
        assert!(save_png(&Canvas::new(0, 0), &path).is_err());
        assert!(save_png(&Canvas::new(1, 1), Path::new("/")).is_err());
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
