//! Object tracking: markers A (green) and B (blue) found in both images,
//! triangulated with the calibrated cameras, and smoothed into ᵂH_O.

use image::RgbImage;
use nalgebra::{Isometry3, Point2, Point3};
use vservo_sim::Camera;
use vservo_sim::target::object_frame;

use crate::detect::{Candidate, ColourFilter, Detector, Roi};
use crate::model::triangulate;

/// One frame's view of the target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectView {
    /// This frame's triangulations.
    pub a: Option<Point3<f64>>,
    pub b: Option<Point3<f64>>,
    /// The smoothed object frame; None until both markers were seen.
    pub w_h_o: Option<Isometry3<f64>>,
}

/// Finds the markers and keeps their smoothed positions. The target is
/// static, so each new triangulation moves the estimate by `gain` of the way.
pub struct ObjectTracker {
    detectors: [Detector; 2],
    found: Vec<Candidate>,
    smoothed: [Option<Point3<f64>>; 2],
    /// Where each marker was last seen in each image, to search around.
    last_px: [[Option<[f64; 2]>; 2]; 2],
    pub gain: f64,
}

/// Search margin around a marker's last image position (px): the head turns
/// by about 11 px a frame at most.
const MARKER_MARGIN_PX: f64 = 40.0;

impl Default for ObjectTracker {
    fn default() -> Self {
        Self {
            detectors: [1, 2].map(|c| Detector::new(ColourFilter::marker(c))),
            found: Vec::with_capacity(16),
            smoothed: [None; 2],
            last_px: [[None; 2]; 2],
            gain: 0.3,
        }
    }
}

impl ObjectTracker {
    fn largest(&mut self, m: usize, image: &RgbImage, roi: Option<Roi>) -> Option<Candidate> {
        self.found.clear();
        self.detectors[m].detect(image, roi, &mut self.found);
        self.found.iter().max_by_key(|c| c.area_px).copied()
    }

    /// The centre of the largest blob of marker `m` (0: A, 1: B) in camera
    /// `k`'s image: near where it was last, else anywhere.
    fn marker(&mut self, m: usize, k: usize, image: &RgbImage) -> Option<Point2<f64>> {
        let (w, h) = image.dimensions();
        let near = self.last_px[k][m].and_then(|p| Roi::around([p], MARKER_MARGIN_PX, w, h));
        let best = near
            .and_then(|roi| self.largest(m, image, Some(roi)))
            .or_else(|| self.largest(m, image, None));
        self.last_px[k][m] = best.map(|c| [c.x, c.y]);
        best.map(|c| Point2::new(c.x, c.y))
    }

    pub fn observe(
        &mut self,
        images: [&RgbImage; 2],
        cameras: &[Camera; 2],
        w_h_c: &Isometry3<f64>,
    ) -> ObjectView {
        let mut seen = [None; 2];
        for (m, slot) in seen.iter_mut().enumerate() {
            let (l, r) = (self.marker(m, 0, images[0]), self.marker(m, 1, images[1]));
            *slot = match (l, r) {
                (Some(l), Some(r)) => triangulate(&cameras[0], &cameras[1], w_h_c, &l, &r),
                _ => None,
            };
            if let Some(p) = *slot {
                let s = self.smoothed[m].get_or_insert(p);
                *s += (p - *s) * self.gain;
            }
        }
        let w_h_o = match self.smoothed {
            [Some(a), Some(b)] if (b - a).norm() > 1e-3 => Some(object_frame(&a, &b)),
            _ => None,
        };
        ObjectView {
            a: seen[0],
            b: seen[1],
            w_h_o,
        }
    }
}
