//! The stereo renderer: 384x288 RGB images from the *true* models.
//!
//! A frame is composed back to front: the backdrop (a textured wall and table,
//! with parallax), the target markers as shaded discs, then emitters (LEDs and
//! red distractors) as additive Gaussian spots at sub-pixel positions, then the
//! virtual obstacles, then per-pixel sensor noise. Buffers live in the renderer,
//! so a frame allocates nothing. The backdrop depends only on where a camera
//! is, so each camera's is kept until that camera moves.

use image::RgbImage;
use nalgebra::{Isometry3, Point2, Point3, Vector3};
use rand::rngs::SmallRng;
use rand::{RngCore, SeedableRng};
use serde::Serialize;
use vservo_schemas::{CameraSide, Occlusion};

use crate::gripper::{Gripper, LED_COUNT, LED_RADIUS_M};
use crate::head::{Camera, Intrinsics};
use crate::noise::NoiseTable;
use crate::target::{MARKER_RADIUS_M, Target};
use crate::texture::PlaneTexture;

/// The table top, as W's y of its plane (W's y points down).
pub const TABLE_Y_M: f64 = 0.40;
/// The wall behind the workspace, as W's z of its plane.
pub const WALL_Z_M: f64 = 1.8;

/// Colours (8-bit RGB) of the things in view.
pub const MARKER_A_RGB: [f32; 3] = [40.0, 190.0, 70.0];
pub const MARKER_B_RGB: [f32; 3] = [50.0, 90.0, 215.0];
/// Peak added by a lit LED facing the camera. The backdrop stays below 105 in
/// red, so the sum never clips and the blob keeps its true centroid.
pub const LED_PEAK_RGB: [f32; 3] = [150.0, 24.0, 18.0];
const OBSTACLE_RGB: [f32; 3] = [62.0, 64.0, 74.0];

/// A red object in the scene that is not an LED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Distractor {
    pub w_x: Point3<f64>,
    pub radius_m: f64,
    /// Brightness relative to an LED.
    pub gain: f64,
}

/// Where things truly are in one camera's image, for metrics and tests.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CameraTruth {
    /// True projection of each LED (None: behind the camera).
    pub leds: [Option<[f64; 2]>; LED_COUNT],
    /// LED drawn and not covered: lit, facing the camera, not hidden by the
    /// gripper's body, inside the image and outside every active obstacle.
    pub visible: [bool; LED_COUNT],
    pub marker_a: Option<[f64; 2]>,
    pub marker_b: Option<[f64; 2]>,
}

/// Everything one camera sees at one instant.
pub struct View<'a> {
    pub camera: Camera,
    pub w_h_c: Isometry3<f64>,
    pub w_h_e: Isometry3<f64>,
    pub gripper: &'a Gripper,
    pub target: &'a Target,
    pub distractors: &'a [Distractor],
    /// The scenario's obstacles; those of this camera active at `t` are drawn.
    pub occlusions: &'a [Occlusion],
    pub side: CameraSide,
    pub t: f64,
    pub pixel_sigma: f64,
    pub noise_seed: u64,
}

impl View<'_> {
    fn active_occlusions(&self) -> impl Iterator<Item = &Occlusion> {
        self.occlusions
            .iter()
            .filter(|o| o.camera == self.side && o.active_at(self.t))
    }
}

pub struct Renderer {
    wall: PlaneTexture,
    table: PlaneTexture,
    accum: Vec<[f32; 3]>,
    /// Each camera's backdrop, and where that camera was when it was drawn.
    backdrops: [Backdrop; 2],
    rows: RowScratch,
    noise: NoiseTable,
}

#[derive(Default)]
struct Backdrop {
    drawn_from: Option<(Isometry3<f64>, Intrinsics)>,
    rgb: Vec<[f32; 3]>,
}

impl Renderer {
    /// The backdrop's texture follows the seed.
    pub fn new(seed: u64) -> Self {
        Self {
            wall: PlaneTexture::wall(seed),
            table: PlaneTexture::table(seed),
            accum: Vec::new(),
            backdrops: Default::default(),
            rows: RowScratch::default(),
            noise: NoiseTable::default(),
        }
    }

    /// Renders `view` into `out` (resized if needed) and returns the truth of the frame.
    pub fn render(&mut self, view: &View, out: &mut RgbImage) -> CameraTruth {
        let intr = view.camera.intrinsics;
        let (w, h) = (intr.width as usize, intr.height as usize);
        if out.width() != intr.width || out.height() != intr.height {
            *out = RgbImage::new(intr.width, intr.height);
        }
        let w_h_cam = view.w_h_c * view.camera.c_h_cam;
        let cam_h_w = w_h_cam.inverse();
        let backdrop = &mut self.backdrops[view.side as usize];
        if backdrop.drawn_from != Some((w_h_cam, intr)) {
            backdrop.rgb.resize(w * h, [0.0; 3]);
            draw_backdrop(
                &self.wall,
                &self.table,
                &intr,
                &w_h_cam,
                &mut self.rows,
                &mut backdrop.rgb,
            );
            backdrop.drawn_from = Some((w_h_cam, intr));
        }
        self.accum.clear();
        self.accum.extend_from_slice(&backdrop.rgb);

        // Opaque things, far first: the markers and the boxes of the gripper's body.
        let cam_h_e = cam_h_w * view.w_h_e;
        let body = view.gripper.body();
        let mut solids: [(f64, Solid); 6] = std::array::from_fn(|k| match k {
            0 => (
                (cam_h_w * view.target.a).z,
                Solid::Marker(view.target.a, MARKER_A_RGB),
            ),
            1 => (
                (cam_h_w * view.target.b).z,
                Solid::Marker(view.target.b, MARKER_B_RGB),
            ),
            _ => (
                (cam_h_e * body[k - 2].e_h_box.translation.vector).z,
                Solid::Box(k - 2),
            ),
        });
        solids.sort_by(|x, y| y.0.total_cmp(&x.0));
        for (_, solid) in solids {
            match solid {
                Solid::Marker(w_x, rgb) => {
                    let c = cam_h_w * w_x;
                    if let Some(uv) = intr.project(&c) {
                        self.disc(w, h, uv, intr.fx * MARKER_RADIUS_M / c.z, rgb);
                    }
                }
                Solid::Box(k) => self.body_box(
                    w,
                    h,
                    &intr,
                    &(cam_h_e * body[k].e_h_box),
                    &body[k].half_extents,
                    k,
                ),
            }
        }

        for d in view.distractors {
            let c = cam_h_w * d.w_x;
            if let Some(uv) = intr.project(&c) {
                let sigma = (intr.fx * d.radius_m / c.z).clamp(0.8, 5.0);
                self.spot(w, h, uv, sigma, d.gain as f32);
            }
        }

        let (truth, spots) = led_spots(view);
        for spot in spots.iter().flatten() {
            self.spot(w, h, spot.uv, spot.sigma, spot.gain);
        }

        for o in view.active_occlusions() {
            self.obstacle(w, h, &o.rect_px);
        }
        self.quantise(view, out);
        truth
    }

    /// A box of the gripper's body: the convex hull of its projected corners,
    /// filled dark grey (every corner must be in front of the camera).
    fn body_box(
        &mut self,
        w: usize,
        h: usize,
        intr: &Intrinsics,
        cam_h_box: &Isometry3<f64>,
        half: &Vector3<f64>,
        k: usize,
    ) {
        let mut corners = [Point2::origin(); 8];
        for (n, c) in corners.iter_mut().enumerate() {
            let s = Vector3::new(
                if n & 1 == 0 { -1.0 } else { 1.0 },
                if n & 2 == 0 { -1.0 } else { 1.0 },
                if n & 4 == 0 { -1.0 } else { 1.0 },
            );
            match intr.project(&(cam_h_box * Point3::from(half.component_mul(&s)))) {
                Some(p) => *c = p,
                None => return,
            }
        }
        let mut hull = [Point2::origin(); 8];
        let n = convex_hull(&mut corners, &mut hull);
        let (mut lo, mut hi) = (hull[0], hull[0]);
        for p in &hull[..n] {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let rgb = [
            38.0 + 6.0 * k as f32,
            40.0 + 6.0 * k as f32,
            46.0 + 6.0 * k as f32,
        ];
        let x0 = lo.x.ceil().max(0.0) as usize;
        let y0 = lo.y.ceil().max(0.0) as usize;
        let x1 = ((hi.x.floor() + 1.0).max(0.0) as usize).min(w);
        let y1 = ((hi.y.floor() + 1.0).max(0.0) as usize).min(h);
        for y in y0..y1 {
            for x in x0..x1 {
                let p = Point2::new(x as f64, y as f64);
                let inside = (0..n).all(|i| {
                    let (a, b) = (hull[i], hull[(i + 1) % n]);
                    (b - a).perp(&(p - a)) >= 0.0
                });
                if inside {
                    self.accum[y * w + x] = rgb;
                }
            }
        }
    }

    /// An opaque shaded disc with an anti-aliased rim.
    fn disc(&mut self, w: usize, h: usize, uv: Point2<f64>, radius: f64, rgb: [f32; 3]) {
        let Some((x0, y0, x1, y1)) = window(w, h, uv, radius + 1.0) else {
            return;
        };
        for y in y0..y1 {
            for x in x0..x1 {
                let dist = ((x as f64 - uv.x).powi(2) + (y as f64 - uv.y).powi(2)).sqrt();
                let cover = (radius + 0.5 - dist).clamp(0.0, 1.0) as f32;
                if cover > 0.0 {
                    let shade = 1.0 - 0.35 * (dist / radius.max(1e-9)).min(1.0) as f32;
                    let px = &mut self.accum[y * w + x];
                    for k in 0..3 {
                        px[k] = px[k] * (1.0 - cover) + rgb[k] * shade * cover;
                    }
                }
            }
        }
    }

    /// An emitter: a Gaussian spot added to the image, sampled at pixel centres.
    fn spot(&mut self, w: usize, h: usize, uv: Point2<f64>, sigma: f64, gain: f32) {
        let Some((x0, y0, x1, y1)) = window(w, h, uv, 4.0 * sigma) else {
            return;
        };
        let k = -0.5 / (sigma * sigma);
        for y in y0..y1 {
            let dy2 = (y as f64 - uv.y).powi(2);
            for x in x0..x1 {
                let g = gain * (k * ((x as f64 - uv.x).powi(2) + dy2)).exp() as f32;
                let px = &mut self.accum[y * w + x];
                for c in 0..3 {
                    px[c] += LED_PEAK_RGB[c] * g;
                }
            }
        }
    }

    fn obstacle(&mut self, w: usize, h: usize, rect: &[f64; 4]) {
        let x0 = rect[0].ceil().max(0.0) as usize;
        let y0 = rect[1].ceil().max(0.0) as usize;
        let x1 = (rect[2].ceil() as usize).min(w);
        let y1 = (rect[3].ceil() as usize).min(h);
        for y in y0..y1 {
            for x in x0..x1 {
                let check = if ((x / 16) + (y / 16)) % 2 == 0 {
                    0.0
                } else {
                    6.0
                };
                self.accum[y * w + x] = OBSTACLE_RGB.map(|c| c + check);
            }
        }
    }

    /// Sensor noise, then rounding to 8 bits. Each pixel draws 64 fresh bits,
    /// 16 per channel, each turned into a normal deviate by the noise table.
    fn quantise(&mut self, view: &View, out: &mut RgbImage) {
        let dst = out.as_mut();
        let q = |v: f32| (v + 0.5).clamp(0.0, 255.0) as u8;
        if view.pixel_sigma > 0.0 {
            let table = self.noise.scaled(view.pixel_sigma as f32);
            let mut rng = SmallRng::seed_from_u64(view.noise_seed);
            for (px, dst) in self.accum.iter().zip(dst.chunks_exact_mut(3)) {
                let r = rng.next_u64();
                dst[0] = q(px[0] + table[r as u16 as usize]);
                dst[1] = q(px[1] + table[(r >> 16) as u16 as usize]);
                dst[2] = q(px[2] + table[(r >> 32) as u16 as usize]);
            }
        } else {
            for (px, dst) in self.accum.iter().zip(dst.chunks_exact_mut(3)) {
                dst[0] = q(px[0]);
                dst[1] = q(px[1]);
                dst[2] = q(px[2]);
            }
        }
    }
}

/// Wall and table, seen through each pixel's ray from the camera centre. A
/// row's rays step linearly, so its texture coordinates come from one pass
/// the compiler vectorises (in f32: a thousandth of a texel), and its texels
/// from a second.
fn draw_backdrop(
    wall: &PlaneTexture,
    table: &PlaneTexture,
    intr: &Intrinsics,
    w_h_cam: &Isometry3<f64>,
    rows: &mut RowScratch,
    out: &mut [[f32; 3]],
) {
    let w = intr.width as usize;
    let o = w_h_cam.translation.vector;
    let r = w_h_cam.rotation.to_rotation_matrix().into_inner();
    let step = (r * Vector3::new(1.0 / intr.fx, 0.0, 0.0)).cast::<f32>();
    // Table: plane y = TABLE_Y_M, texture axes (x, z); wall: z = WALL_Z_M, axes (x, y).
    let (table_h, wall_h) = ((TABLE_Y_M - o.y) as f32, (WALL_Z_M - o.z) as f32);
    let (ts, ws) = (table.texels_per_m(), wall.texels_per_m());
    let ([tx, tz], [wx, wy]) = (table.texel_origin(), wall.texel_origin());
    let (tx, tz) = ((tx + o.x * ts) as f32, (tz + o.z * ts) as f32);
    let (wx, wy) = ((wx + o.x * ws) as f32, (wy + o.y * ws) as f32);
    let (tk, wk) = (table_h * ts as f32, wall_h * ws as f32);
    rows.resize(w);
    for (v, row) in out.chunks_exact_mut(w).enumerate() {
        let d0 = (r * intr.ray(0.0, v as f64)).cast::<f32>();
        for (u, ((x, y), plane)) in rows
            .x
            .iter_mut()
            .zip(rows.y.iter_mut())
            .zip(rows.plane.iter_mut())
            .enumerate()
        {
            let d = d0 + step * u as f32;
            let table_hit = d.y > 1e-9;
            let wall_hit = d.z > 1e-9;
            // t_table < t_wall, multiplied through by d.y * d.z > 0.
            let on_table = table_hit & (!wall_hit | (table_h * d.z < wall_h * d.y));
            let (kt, kw) = (tk / d.y, wk / d.z);
            *x = if on_table {
                tx + kt * d.x
            } else {
                wx + kw * d.x
            };
            *y = if on_table {
                tz + kt * d.z
            } else {
                wy + kw * d.y
            };
            *plane = if on_table {
                Plane::Table
            } else if wall_hit {
                Plane::Wall
            } else {
                Plane::Sky
            };
        }
        for (px, ((x, y), plane)) in row
            .iter_mut()
            .zip(rows.x.iter().zip(&rows.y).zip(&rows.plane))
        {
            *px = match plane {
                Plane::Table => table.lookup(*x, *y),
                Plane::Wall => wall.lookup(*x, *y),
                Plane::Sky => [90.0, 95.0, 100.0],
            };
        }
    }
}

#[derive(Clone, Copy, Default)]
enum Plane {
    Table,
    Wall,
    #[default]
    Sky,
}

/// One image row's texture coordinates, between the two passes.
#[derive(Default)]
struct RowScratch {
    x: Vec<f32>,
    y: Vec<f32>,
    plane: Vec<Plane>,
}

impl RowScratch {
    fn resize(&mut self, w: usize) {
        self.x.resize(w, 0.0);
        self.y.resize(w, 0.0);
        self.plane.resize(w, Plane::Sky);
    }
}

/// A lit LED as drawn: position, blob size and brightness.
struct LedSpot {
    uv: Point2<f64>,
    sigma: f64,
    gain: f32,
}

/// The truth of one camera's image: where each LED and marker projects and
/// which LEDs can be seen.
pub fn truth(view: &View) -> CameraTruth {
    led_spots(view).0
}

fn led_spots(view: &View) -> (CameraTruth, [Option<LedSpot>; LED_COUNT]) {
    let intr = view.camera.intrinsics;
    let cam_h_w = (view.w_h_c * view.camera.c_h_cam).inverse();
    let cam_h_e = cam_h_w * view.w_h_e;
    let e_cam = cam_h_e.inverse() * Point3::origin();
    let seen = view.gripper.visible_from(&e_cam);
    let (e_g, normals) = (view.gripper.e_g(), view.gripper.e_normals());
    let mut truth = CameraTruth {
        leds: [None; LED_COUNT],
        visible: [false; LED_COUNT],
        marker_a: intr.project(&(cam_h_w * view.target.a)).map(|p| [p.x, p.y]),
        marker_b: intr.project(&(cam_h_w * view.target.b)).map(|p| [p.x, p.y]),
    };
    let mut spots: [Option<LedSpot>; LED_COUNT] = Default::default();
    for i in 0..LED_COUNT {
        let c = cam_h_e * e_g[i];
        let Some(uv) = intr.project(&c) else { continue };
        truth.leds[i] = Some([uv.x, uv.y]);
        if !seen[i] {
            continue;
        }
        // Brightness falls off with the angle between the LED's axis and the line of sight.
        let cos = (cam_h_e.rotation * normals[i])
            .dot(&(-c.coords.normalize()))
            .max(0.0);
        let sigma = (intr.fx * LED_RADIUS_M / c.z).clamp(0.8, 4.0);
        spots[i] = Some(LedSpot {
            uv,
            sigma,
            gain: (0.6 + 0.4 * cos) as f32,
        });
        let covered = view.active_occlusions().any(|o| in_rect(&o.rect_px, &uv));
        truth.visible[i] = intr.contains(&uv) && !covered;
    }
    (truth, spots)
}

enum Solid {
    Marker(Point3<f64>, [f32; 3]),
    Box(usize),
}

/// Convex hull (monotone chain, counter-clockwise in image axes) of `pts`
/// into `hull`; returns its length.
fn convex_hull(pts: &mut [Point2<f64>; 8], hull: &mut [Point2<f64>; 8]) -> usize {
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    let mut chain = [Point2::origin(); 16];
    let mut n = 0;
    let cross = |o: Point2<f64>, a: Point2<f64>, b: Point2<f64>| (a - o).perp(&(b - o));
    for pass in 0..2 {
        let start = n;
        for k in 0..8 {
            let p = if pass == 0 { pts[k] } else { pts[7 - k] };
            while n >= start + 2 && cross(chain[n - 2], chain[n - 1], p) <= 0.0 {
                n -= 1;
            }
            chain[n] = p;
            n += 1;
        }
        n -= 1;
    }
    let n = n.min(8);
    hull[..n].copy_from_slice(&chain[..n]);
    n
}

/// Pixel window [x0, x1) x [y0, y1) within `radius` of `uv`, clipped to the image.
fn window(
    w: usize,
    h: usize,
    uv: Point2<f64>,
    radius: f64,
) -> Option<(usize, usize, usize, usize)> {
    let x0 = (uv.x - radius).floor().max(0.0);
    let y0 = (uv.y - radius).floor().max(0.0);
    let x1 = ((uv.x + radius).ceil() + 1.0).min(w as f64);
    let y1 = ((uv.y + radius).ceil() + 1.0).min(h as f64);
    (x0 < x1 && y0 < y1).then_some((x0 as usize, y0 as usize, x1 as usize, y1 as usize))
}

/// Whether a pixel position lies in an obstacle rectangle (pixel centres).
pub fn in_rect(rect: &[f64; 4], uv: &Point2<f64>) -> bool {
    uv.x >= rect[0] - 0.5 && uv.x < rect[2] - 0.5 && uv.y >= rect[1] - 0.5 && uv.y < rect[3] - 0.5
}
