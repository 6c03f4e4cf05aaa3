//! Object tracking: markers A (green) and B (blue) found in both images,
//! triangulated with the calibrated cameras, and smoothed into ᵂH_O.

use image::RgbImage;
use nalgebra::{Isometry3, Point2, Point3};
use vservo_sim::Camera;
use vservo_sim::target::object_frame;

use crate::detect::{Candidate, ColourFilter, Detector};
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
    pub gain: f64,
}

impl Default for ObjectTracker {
    fn default() -> Self {
        Self {
            detectors: [1, 2].map(|c| Detector::new(ColourFilter::marker(c))),
            found: Vec::with_capacity(16),
            smoothed: [None; 2],
            gain: 0.3,
        }
    }
}

impl ObjectTracker {
    /// The centre of the largest blob of marker `m` (0: A, 1: B).
    fn marker(&mut self, m: usize, image: &RgbImage) -> Option<Point2<f64>> {
        self.found.clear();
        self.detectors[m].detect(image, None, &mut self.found);
        self.found
            .iter()
            .max_by_key(|c| c.area_px)
            .map(|c| Point2::new(c.x, c.y))
    }

    pub fn observe(
        &mut self,
        images: [&RgbImage; 2],
        cameras: &[Camera; 2],
        w_h_c: &Isometry3<f64>,
    ) -> ObjectView {
        let mut seen = [None; 2];
        for (m, slot) in seen.iter_mut().enumerate() {
            let (l, r) = (self.marker(m, images[0]), self.marker(m, images[1]));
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
