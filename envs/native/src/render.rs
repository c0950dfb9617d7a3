//! A tiny software rasterizer for `rgb_array` frames of the 2D envs: no GPU, no dependencies.

use gymwire_proto::Tensor;

/// An RGB image over a square world window.
pub struct Canvas {
    w: usize,
    h: usize,
    range: [f64; 2],
    px: Vec<u8>,
}

impl Canvas {
    /// A white `w × h` canvas showing world coordinates `range × range`.
    pub fn new(w: usize, h: usize, range: [f64; 2]) -> Canvas {
        Canvas { w, h, range, px: vec![255; w * h * 3] }
    }

    fn to_px(&self, p: [f64; 2]) -> (f64, f64) {
        let s = (self.range[1] - self.range[0]).max(f64::EPSILON);
        ((p[0] - self.range[0]) / s * self.w as f64, (self.range[1] - p[1]) / s * self.h as f64)
    }

    fn put(&mut self, x: usize, y: usize, rgb: [u8; 3]) {
        let i = (y * self.w + x) * 3;
        self.px[i..i + 3].copy_from_slice(&rgb);
    }

    /// Fills the disk of world radius `r` around `c`.
    pub fn disk(&mut self, c: [f64; 2], r: f64, rgb: [u8; 3]) {
        let (cx, cy) = self.to_px(c);
        let rp = r / (self.range[1] - self.range[0]) * self.w as f64;
        for y in 0..self.h {
            for x in 0..self.w {
                let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
                if dx * dx + dy * dy <= rp * rp {
                    self.put(x, y, rgb);
                }
            }
        }
    }

    /// Fills the axis-aligned world rectangle `[[x0, x1], [y0, y1]]`.
    pub fn rect(&mut self, r: [[f64; 2]; 2], rgb: [u8; 3]) {
        let (x0, y1) = self.to_px([r[0][0], r[1][0]]);
        let (x1, y0) = self.to_px([r[0][1], r[1][1]]);
        for y in (y0.max(0.0) as usize)..(y1.min(self.h as f64) as usize) {
            for x in (x0.max(0.0) as usize)..(x1.min(self.w as f64) as usize) {
                self.put(x, y, rgb);
            }
        }
    }

    /// The frame, uint8 `[h, w, 3]`.
    pub fn into_tensor(self) -> Tensor {
        Tensor::from_slice(vec![self.h, self.w, 3], &self.px).expect("frame shape")
    }
}
