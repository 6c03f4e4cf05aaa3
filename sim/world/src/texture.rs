//! Procedural textures of the backdrop (a wall and a table), made once per
//! world so that rendering a frame is a lookup per pixel.

/// A texture mapped onto a rectangle of a plane, sampled bilinearly.
pub struct PlaneTexture {
    width: usize,
    height: usize,
    /// Metres per texel.
    texel_m: f64,
    /// Plane coordinates of texel (0, 0).
    origin: [f64; 2],
    rgb: Vec<[f32; 3]>,
}

/// Deterministic lattice hash to [0, 1).
fn hash(seed: u64, x: i64, y: i64) -> f32 {
    let mut h = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth value noise with lattice spacing 1.
fn value_noise(seed: u64, x: f64, y: f64) -> f32 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (x0 as i64, y0 as i64);
    let top = hash(seed, ix, iy) * (1.0 - sx) + hash(seed, ix + 1, iy) * sx;
    let bottom = hash(seed, ix, iy + 1) * (1.0 - sx) + hash(seed, ix + 1, iy + 1) * sx;
    top * (1.0 - sy) + bottom * sy
}

impl PlaneTexture {
    /// `colour(u, v)` gives the colour at plane coordinates (m).
    fn build(extent: [f64; 4], texel_m: f64, colour: impl Fn(f64, f64) -> [f32; 3]) -> Self {
        let [u0, v0, u1, v1] = extent;
        let width = ((u1 - u0) / texel_m).ceil() as usize + 1;
        let height = ((v1 - v0) / texel_m).ceil() as usize + 1;
        let mut rgb = Vec::with_capacity(width * height);
        for j in 0..height {
            for i in 0..width {
                rgb.push(colour(u0 + i as f64 * texel_m, v0 + j as f64 * texel_m));
            }
        }
        Self {
            width,
            height,
            texel_m,
            origin: [u0, v0],
            rgb,
        }
    }

    /// The wall: mottled grey-blue plaster with a faint tile grid. Red never
    /// exceeds green, so no part of it passes a red colour filter.
    pub fn wall(seed: u64) -> Self {
        Self::build([-2.0, -1.5, 2.0, 0.6], 0.004, |u, v| {
            let n = 0.6 * value_noise(seed, u / 0.12, v / 0.12)
                + 0.4 * value_noise(seed ^ 1, u / 0.03, v / 0.03);
            let grid = if (u / 0.25).rem_euclid(1.0) < 0.02 || (v / 0.25).rem_euclid(1.0) < 0.02 {
                -18.0
            } else {
                0.0
            };
            let g = 55.0 + 50.0 * n + grid;
            [g - 6.0, g, g + 8.0]
        })
    }

    /// The table: grey-green boards with grain.
    pub fn table(seed: u64) -> Self {
        Self::build([-1.5, 0.0, 1.5, 2.0], 0.003, |u, v| {
            let board = (v / 0.09).floor();
            let grain = value_noise(seed ^ 7, u / 0.08, (v / 0.004) + board * 13.0);
            let shade = value_noise(seed ^ 9, board, 0.5);
            let g = 52.0 + 22.0 * grain + 25.0 * shade;
            [g - 4.0, g + 4.0, g - 2.0]
        })
    }

    /// Bilinear sample at plane coordinates (u, v); clamps at the edges.
    pub fn sample(&self, u: f64, v: f64) -> [f32; 3] {
        let x = ((u - self.origin[0]) / self.texel_m).clamp(0.0, (self.width - 2) as f64);
        let y = ((v - self.origin[1]) / self.texel_m).clamp(0.0, (self.height - 2) as f64);
        let (i, j) = (x as usize, y as usize);
        let (fx, fy) = ((x - i as f64) as f32, (y - j as f64) as f32);
        let at = |i: usize, j: usize| self.rgb[j * self.width + i];
        let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1));
        std::array::from_fn(|k| {
            (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
        })
    }
}
