//! Object tracking: markers A (green) and B (blue) found in both images,
//! triangulated with the calibrated cameras, and smoothed into ᵂH_O.

use std::collections::VecDeque;

use image::RgbImage;
use nalgebra::{Isometry3, Point2, Point3, Vector3};
use vservo_model::gripper::{BodyBox, LED_RADIUS_M};
use vservo_model::target::{MARKER_RADIUS_M, object_frame};
use vservo_model::{Camera, Gripper, Intrinsics, LED_COUNT};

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
    /// The mean angle between the head now and the views `w_h_o` rests on,
    /// for the marker whose views lie farther.
    pub view_gaze_rad: Option<f64>,
}

/// Where the estimate puts the gripper, in the cameras' scaled space: an
/// LED at e_x in E is seen at ᵂH_E · (K1 · e_x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperBelief {
    pub w_h_e: Isometry3<f64>,
    pub k1: f64,
}

/// Finds the markers and keeps their positions. The target is static, so
/// each marker is the mean of its last `REMEMBERED_VIEWS` views; but only
/// of views where both images saw it whole, by the largest blob seen so far
/// (a view taken before a larger one leaves): the gripper reaching for the
/// target shades part of a marker, whose centre then shifts by a pixel or
/// so (millimetres of depth), so a cut blob says nothing about where the
/// marker is. The largest blob is no proof when the gripper shades the
/// marker from its first view on, so a view also needs the gripper's body
/// and LEDs, where the estimate puts them, clear of the lines of sight to
/// the marker, and the marker's disc inside both images.
pub struct ObjectTracker {
    detectors: [Detector; 2],
    found: Vec<Candidate>,
    /// Each marker's last whole views.
    views: [VecDeque<View>; 2],
    /// The last frames that saw both markers whole: A's view and B's.
    pairs: VecDeque<[View; 2]>,
    /// Where each marker was last seen in each image, to search around.
    last_px: [[Option<[f64; 2]>; 2]; 2],
    /// The largest blob of each marker in each image so far.
    largest: [[OnAxis; 2]; 2],
    /// The gripper's body grown by a marker's radius and `SHADE_MARGIN_M`.
    shade: [BodyBox; 4],
    /// The gripper's LEDs in E, whose glow tints a marker it overlaps.
    leds: [Point3<f64>; LED_COUNT],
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
/// of one pixel still passes: a third of a pixel of bias at most. The half
/// pixel more is for the largest box itself, which that noise and the
/// scaling to the axis leave a fraction of a pixel large: a box once 10 px
/// by noise had every 9 px box after it refused.
const WHOLE_SHARE: f64 = 0.9;
const WHOLE_SLACK_PX: f64 = 1.5;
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

/// A marker counts as shaded when a line of sight to its centre passes
/// this close to the gripper's body, beyond the marker's radius: the
/// estimate's pose is good to a few millimetres.
const SHADE_MARGIN_M: f64 = 0.004;
/// An LED's glow, a spot whose σ is the LED's radius at its depth, tints
/// a marker it overlaps within this many σ, in front or behind: a glow is
/// light added to the image. Within 2 σ it outshines a marker's weaker
/// channels at its rim; one glow 1.8 σ from a marker's rim moved its
/// centre by 0.5 px, 2 mm of depth.
const GLOW_SIGMAS: f64 = 3.0;

/// Search margin around a marker's last image position (px): the head turns
/// by about 11 px a frame at most.
const MARKER_MARGIN_PX: f64 = 40.0;
/// Two markers' blobs closer than their radii and this in one image may
/// overlap there: the farther disc is then cut by the nearer, and its blob,
/// the smaller, is no view of it (a campaign scene: B behind A in the right
/// image of the first view, taken as whole since it was the largest so far,
/// turned the target 0.08 rad for the rest of the task). The margin covers
/// the anti-aliased rims and a pixel of noise.
const OVERLAP_MARGIN_PX: f64 = 3.0;
/// Frames that saw both markers give A-B's direction while they lie within
/// this of the head's gaze on average (rad). Seen from one gaze, the two
/// markers share that gaze's distortion, and the direction turns only by
/// its anisotropy times the angle: a focal length 3 % off, 0.009 rad at 0.3.
const PAIRED_GAZE_RAD: f64 = 0.3;

/// The two markers are discs of one size, so whole, their on-axis areas
/// times their depths² agree. A marker whose views all fall short of this
/// share of its twin's was never seen whole, though each view was the
/// largest of its own (a campaign scene: A, under the gripper from the
/// start, seen only cut, put the grasp 8 mm off while the cameras measured
/// 0.7 mm through the same views; the LEDs' glow cut it, with red then a
/// rival of the markers' colours, but a finger may as well).
const TWIN_SHARE: f64 = 0.85;

impl Default for ObjectTracker {
    fn default() -> Self {
        Self {
            detectors: [1, 2].map(|c| Detector::new(ColourFilter::marker(c))),
            found: Vec::with_capacity(16),
            views: [0, 1].map(|_| VecDeque::with_capacity(REMEMBERED_VIEWS)),
            pairs: VecDeque::with_capacity(REMEMBERED_VIEWS),
            last_px: [[None; 2]; 2],
            largest: Default::default(),
            shade: Gripper::default().body().map(|b| BodyBox {
                half_extents: b.half_extents + Vector3::repeat(MARKER_RADIUS_M + SHADE_MARGIN_M),
                ..b
            }),
            leds: Gripper::default().e_g(),
        }
    }
}

impl ObjectTracker {
    /// A tracker whose glow model has the LEDs at `e_g` (ᴱG_i, the calibration's).
    pub fn for_leds(e_g: [Point3<f64>; LED_COUNT]) -> Self {
        Self {
            leds: e_g,
            ..Self::default()
        }
    }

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

    /// Whether marker `w_x` may be cut or tinted in either image: by the
    /// gripper's body or an LED's glow, where `gripper` puts them, or by an
    /// image's edge.
    fn shaded(
        &self,
        w_x: &Point3<f64>,
        cameras: &[Camera; 2],
        w_h_c: &Isometry3<f64>,
        gripper: &GripperBelief,
    ) -> bool {
        let e_h_w = gripper.w_h_e.inverse();
        let in_e = |p: Point3<f64>| Point3::from((e_h_w * p).coords / gripper.k1);
        let e_x = in_e(*w_x);
        cameras.iter().any(|cam| {
            let w_h_cam = w_h_c * cam.c_h_cam;
            let e_cam = in_e(w_h_cam * Point3::origin());
            let c_x = w_h_cam.inverse() * w_x;
            let radius_px = cam.intrinsics.fx * MARKER_RADIUS_M * gripper.k1 / c_x.z;
            let inside = cam.intrinsics.project(&c_x).is_some_and(|uv| {
                let (w, h) = (cam.intrinsics.width as f64, cam.intrinsics.height as f64);
                let m = radius_px + 1.0;
                uv.x >= m && uv.y >= m && uv.x <= w - m && uv.y <= h - m
            });
            let sight = e_x - e_cam;
            let glows = self.leds.iter().any(|led| {
                let to_led = led - e_cam;
                let reach = (MARKER_RADIUS_M + SHADE_MARGIN_M) / sight.norm()
                    + GLOW_SIGMAS * LED_RADIUS_M / to_led.norm();
                sight.angle(&to_led) < reach
            });
            !inside || glows || self.shade.iter().any(|b| b.blocks(&e_cam, &e_x))
        })
    }

    /// One stereo frame. `gripper`: where the estimate puts the gripper,
    /// None before the gripper is found (its views are then taken on the
    /// largest blob alone).
    pub fn observe(
        &mut self,
        images: [&RgbImage; 2],
        cameras: &[Camera; 2],
        w_h_c: &Isometry3<f64>,
        gripper: Option<&GripperBelief>,
    ) -> ObjectView {
        let mut blobs: [[Option<(Candidate, OnAxis)>; 2]; 2] = [[None; 2]; 2];
        for (m, per_camera) in blobs.iter_mut().enumerate() {
            for (k, blob) in per_camera.iter_mut().enumerate() {
                *blob = self.marker(m, k, images[k], &cameras[k].intrinsics);
            }
        }
        for k in 0..2 {
            if let (Some((a, _)), Some((b, _))) = (blobs[0][k], blobs[1][k])
                && overlap(&a, &b)
            {
                let cut = usize::from(b.area_px < a.area_px);
                blobs[cut][k] = None;
            }
        }
        let mut seen = [None; 2];
        let mut taken: [Option<View>; 2] = [None; 2];
        for (m, slot) in seen.iter_mut().enumerate() {
            let [l, r] = blobs[m];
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
            *slot = triangulate(&cameras[0], &cameras[1], w_h_c, &px[0], &px[1])
                .filter(|p| !gripper.is_some_and(|g| self.shaded(p, cameras, w_h_c, g)));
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
            let view = View {
                blobs: [l, r],
                on_axis: [l_axis, r_axis],
                w_h_c: *w_h_c,
            };
            memory.push_back(view);
            taken[m] = Some(view);
        }
        let largest = self.largest;
        let whole = |v: &View, m: usize| (0..2).all(|k| v.on_axis[k].whole(&largest[k][m]));
        self.pairs.retain(|[a, b]| whole(a, 0) && whole(b, 1));
        if let [Some(a), Some(b)] = taken {
            if self.pairs.len() == REMEMBERED_VIEWS {
                self.pairs.pop_front();
            }
            self.pairs.push_back([a, b]);
        }
        // Views smaller than the largest of either marker, both sized
        // through today's cameras, were cut.
        let mut reference = [0.0f64; 2];
        for v in self.views.iter().flatten() {
            if let Some((_, n)) = sized(v, cameras) {
                reference = [0, 1].map(|k| reference[k].max(n[k]));
            }
        }
        // The views kept, triangulated through today's cameras, so a verge
        // correction moves the target with the gripper's LEDs.
        let mut smoothed = [None; 2];
        for (memory, slot) in self.views.iter_mut().zip(&mut smoothed) {
            let (mut sum, mut n) = (nalgebra::Vector3::zeros(), 0);
            memory.retain(|v| match sized(v, cameras) {
                Some((p, size)) if (0..2).all(|k| size[k] >= TWIN_SHARE * reference[k]) => {
                    sum += p.coords;
                    n += 1;
                    true
                }
                _ => false,
            });
            *slot = (n > 0).then(|| Point3::from(sum / n as f64));
        }
        // A-B's direction from frames that saw both: the cameras' error
        // moves a point by some 4 % of its range with a focal length 4 %
        // off, and turns with the head, so markers seen from gazes apart
        // carry the difference (seed 2026122502's s0176: B last seen whole
        // 0.12 rad from A's views, A-B turned 0.050 rad, the grasp with it
        // while the cameras measured 0.010).
        let (mut ab, mut paired) = (Vector3::zeros(), 0);
        self.pairs
            .retain(|[a, b]| match (sized(a, cameras), sized(b, cameras)) {
                (Some((pa, na)), Some((pb, nb)))
                    if (0..2).all(|k| na[k].min(nb[k]) >= TWIN_SHARE * reference[k]) =>
                {
                    ab += pb - pa;
                    paired += 1;
                    true
                }
                _ => false,
            });
        // Each view's bias is linear in its angle, so a marker's mean
        // carries the mean angle's.
        let away = |v: &View| v.w_h_c.rotation.angle_to(&w_h_c.rotation);
        let mean = |views: &mut dyn Iterator<Item = &View>| {
            let (sum, n) = views.fold((0.0, 0), |(s, n), v| (s + away(v), n + 1));
            sum / f64::from(n.max(1))
        };
        let paired = (paired > 0 && ab.norm() > 1e-3)
            .then(|| ab / paired as f64)
            .filter(|_| mean(&mut self.pairs.iter().map(|[a, _]| a)) <= PAIRED_GAZE_RAD);
        // The grasp is at A: the gaze rule binds A's views, and B's too when
        // A-B's direction cannot come from frames that saw both.
        let (w_h_o, view_gaze_rad) = match (smoothed, paired) {
            ([Some(a), Some(_)], Some(ab)) => (
                Some(object_frame(&a, &(a + ab))),
                mean(&mut self.views[0].iter()),
            ),
            ([Some(a), Some(b)], None) if (b - a).norm() > 1e-3 => (
                Some(object_frame(&a, &b)),
                mean(&mut self.views[0].iter()).max(mean(&mut self.views[1].iter())),
            ),
            _ => (None, 0.0),
        };
        let view_gaze_rad = w_h_o.map(|_| view_gaze_rad);
        ObjectView {
            a: seen[0],
            b: seen[1],
            w_h_o,
            view_gaze_rad,
        }
    }
}

/// A view triangulated through `cameras`, and its on-axis area in each image
/// times the marker's depth² there: the same for both markers, when whole.
fn sized(v: &View, cameras: &[Camera; 2]) -> Option<(Point3<f64>, [f64; 2])> {
    let [l, r] = v.blobs.map(|c| Point2::new(c.x, c.y));
    let p = triangulate(&cameras[0], &cameras[1], &v.w_h_c, &l, &r)?;
    let size = [0, 1].map(|k| {
        let z = ((v.w_h_c * cameras[k].c_h_cam).inverse() * p).z;
        v.on_axis[k].area_px * z * z
    });
    Some((p, size))
}

/// Whether two blobs' discs, as their boxes give their radii, may overlap.
fn overlap(a: &Candidate, b: &Candidate) -> bool {
    let radius = |c: &Candidate| c.size_px[0].max(c.size_px[1]) as f64 / 2.0;
    (a.x - b.x).hypot(a.y - b.y) < radius(a) + radius(b) + OVERLAP_MARGIN_PX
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

    #[test]
    fn red_glow_over_a_markers_rim_leaves_its_centre() {
        // Marker B as the renderer draws it at the target's range: radius
        // 4.5 px, its rim anti-aliased (4x4 samples a pixel), on the
        // backdrop's grey; and a spot like a distractor's, as bright as an
        // LED's peak (150, 24, 18 added), σ 4 px, its core 3 px into the
        // disc. In the campaign scene's images (σ 5 px of noise) such a spot
        // moved A's centre by 0.7 px against red as a rival, and by 0.02 px
        // without.
        let (cx, cy, r) = (30.3, 30.6, 4.5);
        let draw = |spot: bool| {
            RgbImage::from_fn(64, 64, |x, y| {
                let inside = (0..16)
                    .filter(|k| {
                        let (sx, sy) = ((k % 4) as f64 + 0.5, (k / 4) as f64 + 0.5);
                        let (dx, dy) = (
                            x as f64 + sx / 4.0 - 0.5 - cx,
                            y as f64 + sy / 4.0 - 0.5 - cy,
                        );
                        dx * dx + dy * dy <= r * r
                    })
                    .count() as f64
                    / 16.0;
                let g = if spot {
                    let d2 = (x as f64 - cx - 7.0).powi(2) + (y as f64 - cy).powi(2);
                    (-d2 / (2.0 * 4.0 * 4.0)).exp()
                } else {
                    0.0
                };
                let px = [[66.0, 49.0, 150.0], [72.0, 87.0, 24.0], [67.0, 212.0, 18.0]].map(
                    |[bg, marker, peak]: [f64; 3]| {
                        (bg + (marker - bg) * inside + peak * g).round().min(255.0) as u8
                    },
                );
                image::Rgb(px)
            })
        };
        let (clean, tinted) = (draw(false), draw(true));
        let centre = |filter: ColourFilter, img: &RgbImage| {
            let mut found = Vec::new();
            Detector::new(filter).detect(img, None, &mut found);
            found[0]
        };
        let marker = ColourFilter::marker(2);
        let moved = |f| centre(f, &tinted).x - centre(f, &clean).x;
        // Against red as a rival, as the LEDs' filter has it, it moves.
        let red_rival = ColourFilter {
            rivals: [0, 1],
            ..marker
        };
        eprintln!(
            "moved {:.3} px, {:.3} with red a rival",
            moved(marker),
            moved(red_rival)
        );
        assert!(moved(marker).abs() < 0.05, "moved {}", moved(marker));
        assert!(moved(red_rival) < -0.3, "moved {}", moved(red_rival));
    }

    #[test]
    fn markers_whose_discs_touch_in_an_image_overlap_and_apart_do_not() {
        let blob = |x: f64, y: f64, d: u32| Candidate {
            x,
            y,
            area_px: d * d * 3 / 4,
            size_px: [d, d],
            at_edge: false,
        };
        // The campaign scene's right image: B 7.3 px from A, both 9 px wide.
        assert!(overlap(&blob(191.6, 143.5, 9), &blob(188.1, 137.1, 9)));
        // Cut to a crescent, B's blob is smaller and further: still caught.
        assert!(overlap(&blob(191.6, 143.5, 9), &blob(187.0, 134.5, 6)));
        // Discs apart by more than their rims and a pixel of noise.
        assert!(!overlap(&blob(191.6, 143.5, 9), &blob(178.0, 143.5, 9)));
    }

    #[test]
    fn a_marker_behind_the_gripper_or_at_the_edge_is_shaded() {
        use vservo_model::{Gaze, StereoRig};
        use vservo_schemas::HeadSetup;
        let tracker = ObjectTracker::default();
        let cameras = StereoRig::from_setup(&HeadSetup::default()).cameras();
        let marker = Point3::new(0.05, 0.30, 0.60);
        let w_h_c = Gaze::looking_at(&marker).w_h_c();
        // The palm's centre halfway along the left camera's line of sight,
        // where an LED at e_x shows at ᵂH_E · (K1 · e_x).
        let eye = w_h_c * cameras[0].c_h_cam * Point3::origin();
        let palm = Gripper::default().body()[0].e_h_box.translation.vector;
        let between = nalgebra::center(&eye, &marker).coords;
        let at = |x: Vector3<f64>, k1: f64| {
            let origin = x - palm * k1;
            GripperBelief {
                w_h_e: Isometry3::translation(origin.x, origin.y, origin.z),
                k1,
            }
        };
        assert!(tracker.shaded(&marker, &cameras, &w_h_c, &at(between, 1.0)));
        assert!(tracker.shaded(&marker, &cameras, &w_h_c, &at(between, 1.3)));
        let aside = between + Vector3::new(0.0, -0.15, 0.0);
        assert!(!tracker.shaded(&marker, &cameras, &w_h_c, &at(aside, 1.0)));
        // An LED 6 cm behind the marker, out of its way but not its glow's.
        let led = Gripper::default().e_g()[0].coords;
        let behind = marker + (marker - eye).normalize() * 0.06;
        let glowing = GripperBelief {
            w_h_e: Isometry3::translation(behind.x - led.x, behind.y - led.y, behind.z - led.z),
            k1: 1.0,
        };
        assert!(!tracker.shade.iter().any(|b| {
            let e_h_w = glowing.w_h_e.inverse();
            b.blocks(&(e_h_w * eye), &(e_h_w * marker))
        }));
        assert!(tracker.shaded(&marker, &cameras, &w_h_c, &glowing));
        // A marker whose disc reaches the left image's edge may be cut.
        let w_h_left = w_h_c * cameras[0].c_h_cam;
        let edge = w_h_left * Point3::from(cameras[0].intrinsics.ray(3.0, 144.0) * 0.6);
        assert!(tracker.shaded(&edge, &cameras, &w_h_c, &at(aside, 1.0)));
        let inner = w_h_left * Point3::from(cameras[0].intrinsics.ray(30.0, 144.0) * 0.6);
        assert!(!tracker.shaded(&inner, &cameras, &w_h_c, &at(aside, 1.0)));
    }
}
