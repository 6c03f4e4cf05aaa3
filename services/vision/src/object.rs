//! Object tracking: markers A (green) and B (blue) found in both images,
//! triangulated with the calibrated cameras, and smoothed into ᵂH_O.

use std::collections::VecDeque;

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

/// Finds the markers and keeps their positions. The target is static, so
/// each marker is the mean of its last `REMEMBERED_VIEWS` views; but only
/// of views where both images saw it whole: the gripper reaching for the
/// target shades part of a marker, whose centre then shifts by a pixel or so
/// (millimetres of depth), so a blob smaller than the marker's largest in
/// that image says nothing about where the marker is.
pub struct ObjectTracker {
    detectors: [Detector; 2],
    found: Vec<Candidate>,
    /// Each marker's last whole views: its image centres and the head's pose.
    views: [VecDeque<(Point2<f64>, Point2<f64>, Isometry3<f64>)>; 2],
    /// Where each marker was last seen in each image, to search around.
    last_px: [[Option<[f64; 2]>; 2]; 2],
    /// The largest blob of each marker in each image so far (px).
    whole_px: [[u32; 2]; 2],
}

/// Views of a marker averaged into its position.
const REMEMBERED_VIEWS: usize = 10;
/// A blob is the whole marker when it has this share of its largest area.
const WHOLE_SHARE: f64 = 0.8;

/// Search margin around a marker's last image position (px): the head turns
/// by about 11 px a frame at most.
const MARKER_MARGIN_PX: f64 = 40.0;

impl Default for ObjectTracker {
    fn default() -> Self {
        Self {
            detectors: [1, 2].map(|c| Detector::new(ColourFilter::marker(c))),
            found: Vec::with_capacity(16),
            views: [0, 1].map(|_| VecDeque::with_capacity(REMEMBERED_VIEWS)),
            last_px: [[None; 2]; 2],
            whole_px: [[0; 2]; 2],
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
    /// The centre and area of marker `m` in camera `k`'s image when it is
    /// seen whole.
    fn marker(&mut self, m: usize, k: usize, image: &RgbImage) -> Option<(Point2<f64>, u32)> {
        let (w, h) = image.dimensions();
        let near = self.last_px[k][m].and_then(|p| Roi::around([p], MARKER_MARGIN_PX, w, h));
        let best = near
            .and_then(|roi| self.largest(m, image, Some(roi)))
            .or_else(|| self.largest(m, image, None));
        self.last_px[k][m] = best.map(|c| [c.x, c.y]);
        let whole = &mut self.whole_px[k][m];
        best.filter(|c| {
            *whole = (*whole).max(c.area_px);
            c.area_px as f64 >= WHOLE_SHARE * *whole as f64
        })
        .map(|c| (Point2::new(c.x, c.y), c.area_px))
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
            // Both cameras see a marker from nearly the same distance, so a
            // whole marker has nearly the same area in both.
            if let (Some((l, al)), Some((r, ar))) = (l, r)
                && al.min(ar) as f64 >= WHOLE_SHARE * al.max(ar) as f64
            {
                *slot = triangulate(&cameras[0], &cameras[1], w_h_c, &l, &r);
                if slot.is_some() {
                    let memory = &mut self.views[m];
                    if memory.len() == REMEMBERED_VIEWS {
                        memory.pop_front();
                    }
                    memory.push_back((l, r, *w_h_c));
                }
            }
        }
        // The remembered views triangulated through today's cameras, so a
        // verge correction moves the target with the gripper's LEDs.
        let mut smoothed = [None; 2];
        for (m, slot) in smoothed.iter_mut().enumerate() {
            let (mut sum, mut n) = (nalgebra::Vector3::zeros(), 0);
            for (l, r, w_h_c) in &self.views[m] {
                if let Some(p) = triangulate(&cameras[0], &cameras[1], w_h_c, l, r) {
                    sum += p.coords;
                    n += 1;
                }
            }
            *slot = (n > 0).then(|| Point3::from(sum / n as f64));
        }
        let w_h_o = match smoothed {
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
