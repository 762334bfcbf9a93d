//! Grey images in 0..1 and the few operations alignment needs: halving, blurring, resizing,
//! Sobel gradients and bilinear lookup. Pixel x is centred at x (as in `Intrinsics`).

use image::RgbImage;

#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    /// Row-major.
    pub data: Vec<f32>,
}

impl GrayImage {
    /// Luma (Rec. 601 weights) of an sRGB image, in 0..1.
    pub fn from_rgb(rgb: &RgbImage) -> GrayImage {
        let data = rgb
            .pixels()
            .map(|p| (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) / 255.0)
            .collect();
        GrayImage { width: rgb.width() as usize, height: rgb.height() as usize, data }
    }

    fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// The next level of a pyramid: blurred (sigma 1), then halved. The alignment's pyramid
    /// and the map's brightness per level are both made by it, so that they agree.
    pub fn pyramid_down(&self) -> GrayImage {
        self.blurred(1.0).half()
    }

    /// Each pixel the mean of a 2x2 block: pixel x of the result is centred at 2x + 0.5 here.
    pub fn half(&self) -> GrayImage {
        let (width, height) = (self.width / 2, self.height / 2);
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                let (a, b) = (self.at(2 * x, 2 * y), self.at(2 * x + 1, 2 * y));
                let (c, d) = (self.at(2 * x, 2 * y + 1), self.at(2 * x + 1, 2 * y + 1));
                data.push(0.25 * (a + b + c + d));
            }
        }
        GrayImage { width, height, data }
    }

    /// Resized by `scale` (< 1) with a box prefilter as wide as the step between samples:
    /// result pixel x is centred at (x + 0.5) / scale - 0.5 here.
    pub fn shrunk(&self, scale: f64) -> GrayImage {
        let width = ((self.width as f64 * scale).round() as usize).max(1);
        let height = ((self.height as f64 * scale).round() as usize).max(1);
        let step = 1.0 / scale;
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            let (y0, y1) = span(y, step, self.height);
            for x in 0..width {
                let (x0, x1) = span(x, step, self.width);
                let mut sum = 0.0;
                for yy in y0..y1 {
                    for xx in x0..x1 {
                        sum += self.at(xx, yy);
                    }
                }
                data.push(sum / ((y1 - y0) * (x1 - x0)) as f32);
            }
        }
        GrayImage { width, height, data }
    }

    /// Separable Gaussian blur (kernel radius 2 sigma, edges clamped).
    pub fn blurred(&self, sigma: f32) -> GrayImage {
        let radius = (2.0 * sigma).ceil() as isize;
        let kernel: Vec<f32> =
            (-radius..=radius).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
        let total: f32 = kernel.iter().sum();
        let kernel: Vec<f32> = kernel.iter().map(|k| k / total).collect();
        let pass = |src: &[f32], horizontal: bool| -> Vec<f32> {
            let (w, h) = (self.width as isize, self.height as isize);
            let mut out = vec![0.0; src.len()];
            for y in 0..h {
                for x in 0..w {
                    let mut sum = 0.0;
                    for (k, weight) in kernel.iter().enumerate() {
                        let o = k as isize - radius;
                        let (sx, sy) = if horizontal {
                            ((x + o).clamp(0, w - 1), y)
                        } else {
                            (x, (y + o).clamp(0, h - 1))
                        };
                        sum += weight * src[(sy * w + sx) as usize];
                    }
                    out[(y * w + x) as usize] = sum;
                }
            }
            out
        };
        let data = pass(&pass(&self.data, true), false);
        GrayImage { width: self.width, height: self.height, data }
    }

    /// Sobel gradients in x and y, scaled to brightness per pixel (edges clamped).
    pub fn sobel(&self) -> (GrayImage, GrayImage) {
        let (w, h) = (self.width as isize, self.height as isize);
        let p =
            |x: isize, y: isize| self.data[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize];
        let mut gx = Vec::with_capacity(self.data.len());
        let mut gy = Vec::with_capacity(self.data.len());
        for y in 0..h {
            for x in 0..w {
                let dx = (p(x + 1, y - 1) + 2.0 * p(x + 1, y) + p(x + 1, y + 1))
                    - (p(x - 1, y - 1) + 2.0 * p(x - 1, y) + p(x - 1, y + 1));
                let dy = (p(x - 1, y + 1) + 2.0 * p(x, y + 1) + p(x + 1, y + 1))
                    - (p(x - 1, y - 1) + 2.0 * p(x, y - 1) + p(x + 1, y - 1));
                gx.push(dx / 8.0);
                gy.push(dy / 8.0);
            }
        }
        let image = |data| GrayImage { width: self.width, height: self.height, data };
        (image(gx), image(gy))
    }

    /// Bilinear value at (u, v); the caller keeps (u, v) within [0, width - 1) x [0, height - 1).
    pub fn bilinear(&self, u: f32, v: f32) -> f32 {
        let (x0, y0) = (u.floor(), v.floor());
        let (ax, ay) = (u - x0, v - y0);
        let (x0, y0) = (x0 as usize, y0 as usize);
        let i = y0 * self.width + x0;
        let (a, b) = (self.data[i], self.data[i + 1]);
        let (c, d) = (self.data[i + self.width], self.data[i + self.width + 1]);
        (a * (1.0 - ax) + b * ax) * (1.0 - ay) + (c * (1.0 - ax) + d * ax) * ay
    }
}

/// Source pixels [start, end) that output pixel `i` averages when shrinking by `step`.
fn span(i: usize, step: f64, len: usize) -> (usize, usize) {
    let start = ((i as f64 * step).floor() as usize).min(len - 1);
    let end = (((i + 1) as f64 * step).ceil() as usize).clamp(start + 1, len);
    (start, end)
}
