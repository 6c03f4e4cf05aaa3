//! Procedural textures of the backdrop (a wall and a table), made once per
//! world so that rendering a frame is a lookup per pixel. Each is a grey level
//! plus a fixed tint per channel, so one interpolated channel gives all three,
//! and the texture is a third of the memory an RGB one would take.

/// A texture mapped onto a rectangle of a plane, sampled bilinearly.
pub struct PlaneTexture {
    width: usize,
    height: usize,
    /// Metres per texel.
    texel_m: f64,
    /// Plane coordinates of texel (0, 0).
    origin: [f64; 2],
    grey: Vec<f32>,
    /// Added to the grey level for R, G and B.
    tint: [f32; 3],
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
    /// `grey(u, v)` gives the grey level at plane coordinates (m).
    fn build(
        extent: [f64; 4],
        texel_m: f64,
        tint: [f32; 3],
        grey: impl Fn(f64, f64) -> f32,
    ) -> Self {
        let [u0, v0, u1, v1] = extent;
        let width = ((u1 - u0) / texel_m).ceil() as usize + 1;
        let height = ((v1 - v0) / texel_m).ceil() as usize + 1;
        let mut texels = Vec::with_capacity(width * height);
        for j in 0..height {
            for i in 0..width {
                texels.push(grey(u0 + i as f64 * texel_m, v0 + j as f64 * texel_m));
            }
        }
        Self {
            width,
            height,
            texel_m,
            origin: [u0, v0],
            grey: texels,
            tint,
        }
    }

    /// The wall: mottled grey-blue plaster with a faint tile grid. Red never
    /// exceeds green, so no part of it passes a red colour filter.
    pub fn wall(seed: u64) -> Self {
        Self::build([-2.0, -1.5, 2.0, 0.6], 0.004, [-6.0, 0.0, 8.0], |u, v| {
            let n = 0.6 * value_noise(seed, u / 0.12, v / 0.12)
                + 0.4 * value_noise(seed ^ 1, u / 0.03, v / 0.03);
            let grid = if (u / 0.25).rem_euclid(1.0) < 0.02 || (v / 0.25).rem_euclid(1.0) < 0.02 {
                -18.0
            } else {
                0.0
            };
            55.0 + 50.0 * n + grid
        })
    }

    /// The table: grey-green boards with grain.
    pub fn table(seed: u64) -> Self {
        Self::build([-1.5, 0.0, 1.5, 2.0], 0.003, [-4.0, 4.0, -2.0], |u, v| {
            let board = (v / 0.09).floor();
            let grain = value_noise(seed ^ 7, u / 0.08, (v / 0.004) + board * 13.0);
            let shade = value_noise(seed ^ 9, board, 0.5);
            52.0 + 22.0 * grain + 25.0 * shade
        })
    }

    /// Texels per metre of the plane.
    pub fn texels_per_m(&self) -> f64 {
        1.0 / self.texel_m
    }

    /// Where the plane's origin falls, in texels: plane point (u, v) is texel
    /// `texel_origin() + (u, v) * texels_per_m()`.
    pub fn texel_origin(&self) -> [f64; 2] {
        [
            -self.origin[0] / self.texel_m,
            -self.origin[1] / self.texel_m,
        ]
    }

    /// Bilinear sample at texel coordinates (x, y); clamps at the edges.
    #[inline]
    pub fn lookup(&self, x: f32, y: f32) -> [f32; 3] {
        let x = x.clamp(0.0, (self.width - 2) as f32);
        let y = y.clamp(0.0, (self.height - 2) as f32);
        let (i, j) = (x as i32, y as i32);
        let (fx, fy) = (x - i as f32, y - j as f32);
        let row = j as usize * self.width + i as usize;
        let (top, bottom) = (
            &self.grey[row..row + 2],
            &self.grey[row + self.width..row + self.width + 2],
        );
        let t = top[0] + (top[1] - top[0]) * fx;
        let b = bottom[0] + (bottom[1] - bottom[0]) * fx;
        let g = t + (b - t) * fy;
        self.tint.map(|c| g + c)
    }
}
