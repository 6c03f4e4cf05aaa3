//! Object tracking: markers A (green) and B (blue) found in both images,
//! triangulated with the calibrated cameras, and smoothed into ᵂH_O.

use std::collections::VecDeque;

use image::RgbImage;
use nalgebra::{Isometry3, Point2, Point3};
use vservo_sim::target::object_frame;
use vservo_sim::{Camera, Intrinsics};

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
/// of views where both images saw it whole, by the largest blob seen so far
/// (a view taken before a larger one leaves): the gripper reaching for the
/// target shades part of a marker, whose centre then shifts by a pixel or
/// so (millimetres of depth), so a cut blob says nothing about where the
/// marker is.
pub struct ObjectTracker {
    detectors: [Detector; 2],
    found: Vec<Candidate>,
    /// Each marker's last whole views.
    views: [VecDeque<View>; 2],
    /// Where each marker was last seen in each image, to search around.
    last_px: [[Option<[f64; 2]>; 2]; 2],
    /// The largest blob of each marker in each image so far.
    largest: [[OnAxis; 2]; 2],
}

/// One whole view of a marker: its blobs in both images and the head's pose.
#[derive(Debug, Clone, Copy)]
struct View {
    blobs: [Candidate; 2],
    on_axis: [OnAxis; 2],
    w_h_c: Isometry3<f64>,
}

/// Views of a marker averaged into its position: the pixel noise of one
/// view's centres is a millimetre or more of depth.
const REMEMBERED_VIEWS: usize = 50;
/// A blob is the whole marker when it has this share of its largest area,
/// and its box is square and as large as the largest box, within
/// `WHOLE_SLACK_PX`: a marker is a disc in the image, and a disc cut by the
/// gripper or the frame's edge loses a pixel or two of one side while its
/// area barely changes. The pixel noise moves an edge by a pixel, so a cut
/// of one pixel still passes: a third of a pixel of bias at most.
const WHOLE_SHARE: f64 = 0.9;
const WHOLE_SLACK_PX: f64 = 1.0;
/// The smaller of a whole marker's two areas, left and right, is at least
/// this share of the larger.
const BOTH_SHARE: f64 = 0.8;

/// A marker's blob as it would look on the optical axis. A ball's image
/// grows as 1/cos θ away from the axis (its depth shrinks at the same
/// range), its area as 1/cos² θ, so a marker looks largest near the edge
/// of the image, and its size there must not make it look shaded at the
/// centre.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct OnAxis {
    area_px: f64,
    size_px: [f64; 2],
}

impl OnAxis {
    fn of(c: &Candidate, intrinsics: &Intrinsics) -> Self {
        let cos = 1.0 / intrinsics.ray(c.x, c.y).norm();
        Self {
            area_px: c.area_px as f64 * cos * cos,
            size_px: c.size_px.map(|v| v as f64 * cos),
        }
    }

    fn max(self, other: Self) -> Self {
        Self {
            area_px: self.area_px.max(other.area_px),
            size_px: [0, 1].map(|i| self.size_px[i].max(other.size_px[i])),
        }
    }

    /// Whether this blob is the whole marker, by the largest seen.
    fn whole(&self, largest: &Self) -> bool {
        let [w, h] = self.size_px;
        let slack = WHOLE_SLACK_PX;
        self.area_px >= WHOLE_SHARE * largest.area_px
            && (w - h).abs() <= slack
            && w + slack >= largest.size_px[0]
            && h + slack >= largest.size_px[1]
    }
}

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
            largest: Default::default(),
        }
    }
}

impl ObjectTracker {
    fn largest(&mut self, m: usize, image: &RgbImage, roi: Option<Roi>) -> Option<Candidate> {
        self.found.clear();
        self.detectors[m].detect(image, roi, &mut self.found);
        self.found.iter().max_by_key(|c| c.area_px).copied()
    }

    /// The largest blob of marker `m` (0: A, 1: B) in camera `k`'s image,
    /// searched near where it was last, else anywhere; None unless it is
    /// seen whole.
    fn marker(
        &mut self,
        m: usize,
        k: usize,
        image: &RgbImage,
        intrinsics: &Intrinsics,
    ) -> Option<(Candidate, OnAxis)> {
        let (w, h) = image.dimensions();
        let near = self.last_px[k][m].and_then(|p| Roi::around([p], MARKER_MARGIN_PX, w, h));
        let best = near
            .and_then(|roi| self.largest(m, image, Some(roi)))
            .or_else(|| self.largest(m, image, None));
        self.last_px[k][m] = best.map(|c| [c.x, c.y]);
        let c = best?;
        let blob = OnAxis::of(&c, intrinsics);
        let largest = &mut self.largest[k][m];
        *largest = largest.max(blob);
        blob.whole(largest).then_some((c, blob))
    }

    pub fn observe(
        &mut self,
        images: [&RgbImage; 2],
        cameras: &[Camera; 2],
        w_h_c: &Isometry3<f64>,
    ) -> ObjectView {
        let mut seen = [None; 2];
        for (m, slot) in seen.iter_mut().enumerate() {
            let l = self.marker(m, 0, images[0], &cameras[0].intrinsics);
            let r = self.marker(m, 1, images[1], &cameras[1].intrinsics);
            // Both cameras see a marker from nearly the same distance (a
            // tenth apart at most), so a whole marker has nearly the same
            // area in both.
            let (Some((l, l_axis)), Some((r, r_axis))) = (l, r) else {
                continue;
            };
            let (lo, hi) = (
                l_axis.area_px.min(r_axis.area_px),
                l_axis.area_px.max(r_axis.area_px),
            );
            if lo < BOTH_SHARE * hi {
                continue;
            }
            let px = [l, r].map(|c| Point2::new(c.x, c.y));
            *slot = triangulate(&cameras[0], &cameras[1], w_h_c, &px[0], &px[1]);
            if slot.is_none() {
                continue;
            }
            // A view that looked whole before a larger blob showed what
            // whole is was shaded after all.
            let largest = [self.largest[0][m], self.largest[1][m]];
            let memory = &mut self.views[m];
            memory.retain(|v| (0..2).all(|k| v.on_axis[k].whole(&largest[k])));
            if memory.len() == REMEMBERED_VIEWS {
                memory.pop_front();
            }
            memory.push_back(View {
                blobs: [l, r],
                on_axis: [l_axis, r_axis],
                w_h_c: *w_h_c,
            });
        }
        // The remembered views triangulated through today's cameras, so a
        // verge correction moves the target with the gripper's LEDs.
        let mut smoothed = [None; 2];
        for (m, slot) in smoothed.iter_mut().enumerate() {
            let (mut sum, mut n) = (nalgebra::Vector3::zeros(), 0);
            for v in &self.views[m] {
                let [l, r] = v.blobs.map(|c| Point2::new(c.x, c.y));
                if let Some(p) = triangulate(&cameras[0], &cameras[1], &v.w_h_c, &l, &r) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    /// A blue marker disc of radius 8 px centred at (60.3, 40.6) on grey,
    /// with the columns from `cut_x` on painted grey, as by an occluder.
    fn disc(cut_x: f64) -> RgbImage {
        RgbImage::from_fn(120, 80, |x, y| {
            let (dx, dy) = (x as f64 - 60.3, y as f64 - 40.6);
            if dx * dx + dy * dy <= 8.0 * 8.0 && (x as f64) < cut_x {
                Rgb([50, 90, 215])
            } else {
                Rgb([120, 120, 120])
            }
        })
    }

    #[test]
    fn a_marker_cut_on_one_side_is_not_whole_though_its_area_barely_changes() {
        let mut tracker = ObjectTracker::default();
        let intrinsics = Intrinsics::centred(450.0);
        let (whole, _) = tracker
            .marker(1, 0, &disc(f64::INFINITY), &intrinsics)
            .expect("a whole marker");
        // A hard-edged disc of whole pixels: its centre to a fifth of a pixel.
        assert!(
            (whole.x - 60.3).abs() < 0.2 && (whole.y - 40.6).abs() < 0.2,
            "{whole:?}"
        );
        // Two columns off: the box loses 2 px, beyond the noise's 1 px.
        let cut = disc(67.0);
        let mut probe = Detector::new(ColourFilter::marker(2));
        let mut found = Vec::new();
        probe.detect(&cut, None, &mut found);
        let shaded = found[0];
        // The cut keeps over 90 % of the area but moves the centre by a
        // quarter of a pixel: a millimetre or more of depth at the target.
        assert!(
            shaded.area_px as f64 >= WHOLE_SHARE * whole.area_px as f64,
            "{shaded:?}"
        );
        assert!(whole.x - shaded.x > 0.25, "{shaded:?}");
        assert!(tracker.marker(1, 0, &cut, &intrinsics).is_none());
        // The whole marker again is whole again.
        assert!(
            tracker
                .marker(1, 0, &disc(f64::INFINITY), &intrinsics)
                .is_some()
        );
    }
}
