//! LED candidates: colour filter, 8-connected blobs, intensity-weighted centres.

use image::RgbImage;
use serde::{Deserialize, Serialize};

/// A blob of the filter's colour: an LED (or something that looks like one), or a marker.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// Intensity-weighted centre of mass (px).
    pub x: f64,
    pub y: f64,
    /// Pixels that passed the colour filter.
    pub area_px: u32,
    /// Width and height of their bounding box (px).
    pub size_px: [u32; 2],
    /// The box touches the image's border: the frame may cut the blob,
    /// whose centre then lies inwards of the light's.
    pub at_edge: bool,
}

/// A region of interest [x0, x1) x [y0, y1) in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Roi {
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

impl Roi {
    /// The bounding box of `points` grown by `margin`, clipped to the image;
    /// None when there are no points.
    pub fn around(
        points: impl IntoIterator<Item = [f64; 2]>,
        margin: f64,
        width: u32,
        height: u32,
    ) -> Option<Roi> {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        if !lo[0].is_finite() || !hi[0].is_finite() {
            return None;
        }
        let clip = |v: f64, max: u32| v.clamp(0.0, max as f64) as u32;
        let roi = Roi {
            x0: clip((lo[0] - margin).floor(), width),
            y0: clip((lo[1] - margin).floor(), height),
            x1: clip((hi[0] + margin).ceil() + 1.0, width),
            y1: clip((hi[1] + margin).ceil() + 1.0, height),
        };
        (roi.x0 < roi.x1 && roi.y0 < roi.y1).then_some(roi)
    }

    pub fn full(width: u32, height: u32) -> Roi {
        Roi {
            x0: 0,
            y0: 0,
            x1: width,
            y1: height,
        }
    }
}

/// The colour filter. A pixel has the filter's colour when that channel
/// exceeds its rivals by `seed_margin` (red over green and blue for the
/// LEDs; green over blue and blue over green for the target markers); the
/// centre of mass weighs every pixel of the blob's neighbourhood by how far
/// its dominance exceeds `floor`, so that the faint rim counts and the
/// centre stays unbiased.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColourFilter {
    /// 0 red, 1 green, 2 blue.
    pub channel: usize,
    /// The channels it must exceed (one twice for a single rival).
    pub rivals: [usize; 2],
    pub seed_margin: i16,
    pub floor: i16,
    /// Blobs smaller than this are noise.
    pub min_area_px: u32,
    /// Pixels around a blob's box that count towards its centre.
    pub rim_px: u32,
}

impl Default for ColourFilter {
    fn default() -> Self {
        Self {
            channel: 0,
            rivals: [1, 2],
            seed_margin: 45,
            floor: 8,
            min_area_px: 2,
            rim_px: 2,
        }
    }
}

impl ColourFilter {
    /// A target marker's filter: green (A) or blue (B) discs of a few dozen
    /// pixels. Red is no rival: an LED's or a distractor's glow adds red to
    /// a marker's rim on one side, which against red as a rival would eat
    /// that side and move the centre, on a different side in each image (a
    /// campaign scene: a distractor's core 1.6 px into A's disc moved A's
    /// centre by 0.7 px, its depth by 4 mm, and turned A–B by 0.12 rad).
    /// Their glow carries a sixth as much green and blue as red, which
    /// barely moves green over blue.
    pub fn marker(channel: usize) -> Self {
        let other = 3 - channel;
        Self {
            channel,
            rivals: [other, other],
            seed_margin: 60,
            floor: 20,
            min_area_px: 6,
            rim_px: 1,
        }
    }

    /// How far a pixel's channel exceeds the larger of its rivals.
    #[inline]
    fn dominance(&self, p: &[u8]) -> i16 {
        p[self.channel] as i16 - (p[self.rivals[0]].max(p[self.rivals[1]]) as i16)
    }
}

/// LED detection with its buffers kept between frames: after the first frame
/// of a size, detecting allocates nothing.
#[derive(Default)]
pub struct Detector {
    pub filter: ColourFilter,
    /// 1 where a pixel is red and not yet taken by a blob; all 0 between calls.
    mask: Vec<u8>,
    stack: Vec<u32>,
    /// The rows of the region holding a pixel of the colour.
    rows: Vec<u32>,
}

impl Detector {
    pub fn new(filter: ColourFilter) -> Self {
        Self {
            filter,
            ..Default::default()
        }
    }

    /// Appends the LED candidates of `roi` (the whole image when None) to `out`.
    pub fn detect(&mut self, image: &RgbImage, roi: Option<Roi>, out: &mut Vec<Candidate>) {
        let (w, h) = (image.width(), image.height());
        let roi = roi.unwrap_or(Roi::full(w, h));
        let roi = Roi {
            x0: roi.x0.min(w),
            y0: roi.y0.min(h),
            x1: roi.x1.min(w),
            y1: roi.y1.min(h),
        };
        let raw = image.as_raw();
        let f = self.filter;
        // Every call floods away all the red pixels it marks, so the mask is
        // all zero between calls and only needs making when the size changes.
        if self.mask.len() != (w * h) as usize {
            self.mask = vec![0; (w * h) as usize];
        }
        // Rows without a pixel of the colour are most of a frame: a pass the
        // compiler vectorises finds them, and only the others are marked.
        self.rows.clear();
        let (c, [a, b]) = (f.channel, f.rivals);
        let (positive, margin) = (f.seed_margin > 0, f.seed_margin.clamp(0, 255) as u8);
        let (xa, xb) = (roi.x0 as usize, roi.x1 as usize);
        for y in roi.y0..roi.y1 {
            let row = (y * w) as usize;
            let px = &raw[3 * (row + xa)..3 * (row + xb)];
            // A positive margin in saturating u8 (0 where the channel is not
            // the largest), which vectorises; any other in i16.
            let seed = |p: &[u8]| {
                if positive {
                    p[c].saturating_sub(p[a].max(p[b])) >= margin
                } else {
                    f.dominance(p) >= f.seed_margin
                }
            };
            // Bytes side by side bound the dominance from above (red and green
            // over their next channel, blue over its previous one), so rows
            // failing it have no seed; the test runs on bytes, 16 or 32 at once.
            let hit = if !positive {
                true
            } else if c == 2 {
                px[1..]
                    .iter()
                    .zip(px)
                    .fold(false, |any, (x, y)| any | (x.saturating_sub(*y) >= margin))
            } else {
                px.iter()
                    .zip(&px[1..])
                    .fold(false, |any, (x, y)| any | (x.saturating_sub(*y) >= margin))
            };
            if !hit || !px.chunks_exact(3).any(seed) {
                continue;
            }
            self.rows.push(y);
            for (k, p) in px.chunks_exact(3).enumerate() {
                if seed(p) {
                    self.mask[row + xa + k] = 1;
                }
            }
        }
        for k in 0..self.rows.len() {
            let y = self.rows[k];
            for x in roi.x0..roi.x1 {
                let start = y * w + x;
                if self.mask[start as usize] == 0 {
                    continue;
                }
                let (area, bx0, by0, bx1, by1) = self.flood(start, w, &roi);
                if area < f.min_area_px {
                    continue;
                }
                let (x0, y0) = (
                    bx0.saturating_sub(f.rim_px).max(roi.x0),
                    by0.saturating_sub(f.rim_px).max(roi.y0),
                );
                let (x1, y1) = (
                    (bx1 + f.rim_px + 1).min(roi.x1),
                    (by1 + f.rim_px + 1).min(roi.y1),
                );
                let (mut sw, mut sx, mut sy) = (0i64, 0i64, 0i64);
                for yy in y0..y1 {
                    for xx in x0..x1 {
                        let i = (yy * w + xx) as usize;
                        let wgt = (f.dominance(&raw[3 * i..3 * i + 3]) - f.floor).max(0) as i64;
                        sw += wgt;
                        sx += wgt * xx as i64;
                        sy += wgt * yy as i64;
                    }
                }
                if sw > 0 {
                    out.push(Candidate {
                        x: sx as f64 / sw as f64,
                        y: sy as f64 / sw as f64,
                        area_px: area,
                        size_px: [bx1 - bx0 + 1, by1 - by0 + 1],
                        at_edge: bx0 == 0 || by0 == 0 || bx1 + 1 >= w || by1 + 1 >= h,
                    });
                }
            }
        }
    }

    /// Takes the 8-connected blob at `start` out of the mask; returns its area
    /// and bounding box (inclusive).
    fn flood(&mut self, start: u32, w: u32, roi: &Roi) -> (u32, u32, u32, u32, u32) {
        self.stack.clear();
        self.stack.push(start);
        self.mask[start as usize] = 0;
        let (mut area, mut bx0, mut by0, mut bx1, mut by1) = (0, u32::MAX, u32::MAX, 0, 0);
        while let Some(i) = self.stack.pop() {
            let (x, y) = (i % w, i / w);
            area += 1;
            bx0 = bx0.min(x);
            by0 = by0.min(y);
            bx1 = bx1.max(x);
            by1 = by1.max(y);
            for ny in y.saturating_sub(1).max(roi.y0)..(y + 2).min(roi.y1) {
                for nx in x.saturating_sub(1).max(roi.x0)..(x + 2).min(roi.x1) {
                    let j = (ny * w + nx) as usize;
                    if self.mask[j] != 0 {
                        self.mask[j] = 0;
                        self.stack.push(j as u32);
                    }
                }
            }
        }
        (area, bx0, by0, bx1, by1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The row test skips a row only where no pixel can seed: over every
    /// pixel there is, a seed passes the byte-pair bound the row test uses,
    /// for each colour against both others, and for the markers' filters.
    #[test]
    fn the_row_test_never_skips_a_seed() {
        let filters = (0..3)
            .map(|channel| ColourFilter {
                channel,
                rivals: [(channel + 1) % 3, (channel + 2) % 3],
                ..ColourFilter::default()
            })
            .chain([1, 2].map(ColourFilter::marker));
        for f in filters {
            let c = f.channel;
            for margin in [1u8, 45, 60, 200] {
                for v in 0..1u32 << 24 {
                    let p = [(v >> 16) as u8, (v >> 8) as u8, v as u8];
                    if f.dominance(&p) < margin as i16 {
                        continue;
                    }
                    let bound = if c == 2 {
                        p[2].saturating_sub(p[1])
                    } else {
                        p[c].saturating_sub(p[c + 1])
                    };
                    assert!(bound >= margin, "{p:?} seeds channel {c} at {margin}");
                }
            }
        }
    }

    /// A whole frame gives each blob once, at its centre, in raster order.
    #[test]
    fn a_frame_of_scattered_blobs_gives_each_blob_once() {
        let mut img = RgbImage::from_pixel(64, 48, image::Rgb([60, 62, 66]));
        let blobs = [(5u32, 5u32), (30, 20), (50, 40), (10, 44)];
        for &(x, y) in &blobs {
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                img.put_pixel(x + dx, y + dy, image::Rgb([200, 40, 40]));
            }
        }
        let mut d = Detector::default();
        let mut out = Vec::new();
        d.detect(&img, None, &mut out);
        assert_eq!(out.len(), blobs.len());
        for (c, &(x, y)) in out.iter().zip(&blobs) {
            assert!((c.x - (x as f64 + 0.5)).abs() < 1e-9 && (c.y - (y as f64 + 0.5)).abs() < 1e-9);
            assert_eq!(c.area_px, 4);
        }
        // The mask is clean again: a second call finds the same.
        let mut again = Vec::new();
        d.detect(&img, None, &mut again);
        assert_eq!(out, again);
    }

    #[test]
    fn a_blob_the_frame_cuts_is_at_the_edge_and_one_a_pixel_inside_is_not() {
        let mut img = RgbImage::from_pixel(64, 48, image::Rgb([60, 62, 66]));
        // 3x3 blobs: cut by the top, the left and the right-hand edge
        // (their boxes reach row 0, column 0, column 63), and whole a pixel
        // in from the bottom and the top.
        let corners = [(30u32, 0u32), (0, 20), (61, 30), (20, 44), (45, 1)];
        for &(x, y) in &corners {
            for dx in 0..3 {
                for dy in 0..3 {
                    img.put_pixel(x + dx, y + dy, image::Rgb([200, 40, 40]));
                }
            }
        }
        let mut out = Vec::new();
        Detector::default().detect(&img, None, &mut out);
        let edge = |x: u32, y: u32| {
            let c = out
                .iter()
                .find(|c| {
                    (c.x - (x as f64 + 1.5)).abs() < 1.0 && (c.y - (y as f64 + 1.5)).abs() < 1.0
                })
                .expect("found");
            c.at_edge
        };
        assert!(edge(30, 0) && edge(0, 20) && edge(61, 30), "{out:?}");
        assert!(!edge(20, 44) && !edge(45, 1), "{out:?}");
    }
}
