//! A robot frame put together from its messages, matched by their stamp:
//! the two images, the joints, the LEDs and the ground truth. A message
//! that does not check out is refused and said why; a frame already whole
//! (a lockstep robot repeats its frame while it waits) is not taken again.

use std::collections::BTreeMap;

use vservo_schemas::codec;
use vservo_schemas::messages::GroundTruth;
use vservo_schemas::ros2::msg::{Image, JointState, Text, Time};
use vservo_schemas::ros2::robot::{self, ARM_JOINTS, HEAD_JOINTS};

/// At most this many frames wait for their last messages.
const OPEN: usize = 8;
/// A frame stamped further than this after the last whole one is refused,
/// so that one forged stamp cannot make the robot's frames look old.
const AHEAD_NS: i64 = 2_000_000_000;
/// How near a truth's time must be to its frame's stamp.
const NEAR_NS: i64 = 1_000;

fn nanos(key: (i32, u32)) -> i64 {
    i64::from(key.0) * 1_000_000_000 + i64::from(key.1)
}

/// What became of a message.
pub enum Added {
    /// It completed this frame.
    Frame(Box<RobotFrame>),
    /// It belongs to a frame still missing a part.
    Part,
    /// It repeats the last whole frame: the robot is there, waiting.
    Again,
    /// It belongs to a frame older than the last whole one.
    Stale,
    /// It did not check out (`refused` says why).
    Refused,
}

/// What the robot publishes.
pub enum Heard {
    /// 0 the left camera, 1 the right.
    Image(usize, Image),
    Joints(JointState),
    Leds(JointState),
    Truth(Text),
}

/// One whole frame.
pub struct RobotFrame {
    pub stamp: Time,
    /// The robot's time (s).
    pub t: f64,
    pub images: [Image; 2],
    pub arm: [f64; 6],
    pub gaze: [f64; 2],
    pub lit: [bool; 6],
    pub truth: GroundTruth,
}

/// A checked message: its part of a frame.
enum Part {
    Image(usize, Image),
    Joints([f64; 6], [f64; 2]),
    Leds([bool; 6]),
    Truth(Box<GroundTruth>),
}

#[derive(Default)]
struct Partial {
    images: [Option<Image>; 2],
    joints: Option<([f64; 6], [f64; 2])>,
    lit: Option<[bool; 6]>,
    truth: Option<GroundTruth>,
}

pub struct Assembler {
    /// The cameras' size the task's calibration gives.
    size: [u32; 2],
    open: BTreeMap<(i32, u32), Partial>,
    done: Option<(i32, u32)>,
    refused: Option<String>,
    /// Which of the five topics were heard at all.
    heard: [bool; 5],
}

/// The five topics of a frame, as `heard` counts them.
const PARTS: [&str; 5] = [
    "camera/left/image_raw",
    "camera/right/image_raw",
    "joint_states",
    "gripper/led_states",
    "sim/ground_truth",
];

impl Assembler {
    pub fn new(size: [u32; 2]) -> Assembler {
        Assembler {
            size,
            open: BTreeMap::new(),
            done: None,
            refused: None,
            heard: [false; 5],
        }
    }

    /// Why the last message was refused, if one was.
    pub fn refused(&self) -> Option<&str> {
        self.refused.as_deref()
    }

    /// The frame's topics never heard, when some were and others not.
    pub fn never_heard(&self) -> Option<String> {
        let never: Vec<&str> = PARTS
            .iter()
            .zip(self.heard)
            .filter(|(_, h)| !h)
            .map(|(p, _)| *p)
            .collect();
        (!never.is_empty() && never.len() < PARTS.len()).then(|| never.join(", "))
    }

    /// Takes a message: the frame it completes, or what became of it.
    pub fn add(&mut self, m: Heard) -> Added {
        let (stamp, part) = match self.check(m) {
            Ok(x) => x,
            Err(why) => {
                vservo_bus::dropped("the robot's topics", &why);
                self.refused = Some(why);
                return Added::Refused;
            }
        };
        // The truth's stamp comes back from its time in seconds: it names
        // the frame stamped within a microsecond of it.
        let key = match part {
            Part::Truth(_) => self.near(stamp),
            _ => (stamp.sec, stamp.nanosec),
        };
        if let Some(done) = self.done {
            if key <= done {
                // A lockstep robot says its frame again while it waits.
                return if key == done {
                    Added::Again
                } else {
                    Added::Stale
                };
            }
            if nanos(key) - nanos(done) > AHEAD_NS {
                self.refused = Some(format!(
                    "a message stamped {:.3} s after the last whole frame",
                    (nanos(key) - nanos(done)) as f64 * 1e-9
                ));
                vservo_bus::dropped("the robot's topics", &"a stamp too far ahead");
                return Added::Refused;
            }
        }
        let p = self.open.entry(key).or_default();
        let n = match part {
            Part::Image(k, image) => {
                p.images[k] = Some(image);
                k
            }
            Part::Joints(arm, head) => {
                p.joints = Some((arm, head));
                2
            }
            Part::Leds(lit) => {
                p.lit = Some(lit);
                3
            }
            Part::Truth(truth) => {
                p.truth = Some(*truth);
                4
            }
        };
        self.heard[n] = true;
        let p = &self.open[&key];
        let whole = p.images.iter().all(Option::is_some)
            && p.joints.is_some()
            && p.lit.is_some()
            && p.truth.is_some();
        if !whole {
            while self.open.len() > OPEN {
                self.open.pop_first();
            }
            return Added::Part;
        }
        let mut p = self.open.remove(&key).expect("the frame");
        self.done = Some(key);
        self.open.retain(|k, _| *k > key);
        let (arm, gaze) = p.joints.expect("whole");
        Added::Frame(Box::new(RobotFrame {
            stamp,
            t: robot::seconds(stamp),
            images: [
                p.images[0].take().expect("whole"),
                p.images[1].take().expect("whole"),
            ],
            arm,
            gaze,
            lit: p.lit.expect("whole"),
            truth: p.truth.expect("whole"),
        }))
    }

    /// The key of the open or last whole frame within `NEAR_NS` of `stamp`,
    /// else its own.
    fn near(&self, stamp: Time) -> (i32, u32) {
        let key = (stamp.sec, stamp.nanosec);
        let close = |k: &(i32, u32)| (nanos(*k) - nanos(key)).abs() <= NEAR_NS;
        self.open
            .keys()
            .chain(self.done.as_ref())
            .find(|k| close(k))
            .copied()
            .unwrap_or(key)
    }

    /// A message's stamp and what it adds to its frame, or why it is refused.
    fn check(&self, m: Heard) -> Result<(Time, Part), String> {
        Ok(match m {
            Heard::Image(k, image) => {
                let [w, h] = self.size;
                if image.encoding != "rgb8" || image.is_bigendian != 0 {
                    return Err(format!(
                        "an image in {} where rgb8 is wanted",
                        image.encoding
                    ));
                }
                if (image.width, image.height) != (w, h) {
                    return Err(format!(
                        "an image of {}x{} where the calibration's cameras are {w}x{h}",
                        image.width, image.height
                    ));
                }
                let row = 3 * w as usize;
                if image.step as usize != row || image.data.0.len() != row * h as usize {
                    return Err(format!(
                        "an image whose step {} and {} bytes do not fit {w}x{h} rgb8",
                        image.step,
                        image.data.0.len()
                    ));
                }
                (image.header.stamp, Part::Image(k, image))
            }
            Heard::Joints(j) => {
                let arm = robot::positions_of(&j, &ARM_JOINTS);
                let head = robot::positions_of(&j, &HEAD_JOINTS);
                let (Some(arm), Some(head)) = (arm, head) else {
                    return Err(
                        "joint_states without finite joint1..joint6, head_pan and head_tilt".into(),
                    );
                };
                (j.header.stamp, Part::Joints(arm, head))
            }
            Heard::Leds(j) => {
                let lit = robot::lit_of(&j).ok_or("led_states without led_1..led_6")?;
                (j.header.stamp, Part::Leds(lit))
            }
            Heard::Truth(text) => {
                let truth = codec::decode::<GroundTruth>(text.data.as_bytes())
                    .map_err(|e| format!("a ground truth that does not decode: {e}"))?;
                (Time::from_seconds(truth.t), Part::Truth(Box::new(truth)))
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vservo_schemas::messages::{Pose, Vec3};
    use vservo_schemas::ros2::msg::{Bytes, Header};

    const SIZE: [u32; 2] = [4, 2];

    fn whole(added: Added) -> Option<RobotFrame> {
        match added {
            Added::Frame(f) => Some(*f),
            _ => None,
        }
    }

    fn stamp(t: f64) -> Time {
        Time::from_seconds(t)
    }

    fn image(t: f64, width: u32) -> Image {
        Image {
            header: Header {
                stamp: stamp(t),
                frame_id: "left".into(),
            },
            height: SIZE[1],
            width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 3 * width,
            data: Bytes(vec![7; (3 * width * SIZE[1]) as usize]),
        }
    }

    fn joints(t: f64) -> JointState {
        let names: Vec<&str> = ARM_JOINTS.iter().chain(&HEAD_JOINTS).copied().collect();
        let mut j = JointState::positions(0.0, &names, &[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, -0.1, 0.2]);
        j.header.stamp = stamp(t);
        j
    }

    fn truth(t: f64) -> Text {
        let pose = Pose::from(&nalgebra::Isometry3::identity());
        let v = Vec3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        };
        let truth = GroundTruth {
            frame: (t / 0.04).round() as u64,
            t,
            w_h_e: pose,
            w_h_g: pose,
            w_h_o: pose,
            b_h_w: pose,
            g3: v,
            g5: v,
            a: v,
            b: v,
            visible: [[true; 6]; 2],
            joints_rad: [0.0; 6],
            arm_stopped: false,
            max_joint_speed: 0.0,
            saturation: None,
        };
        Text {
            data: String::from_utf8(codec::encode(&truth)).unwrap(),
        }
    }

    fn parts(t: f64) -> Vec<Heard> {
        vec![
            Heard::Truth(truth(t)),
            Heard::Image(1, image(t, SIZE[0])),
            Heard::Leds(robot::leds(
                stamp(t),
                &[true, false, true, true, true, true],
            )),
            Heard::Joints(joints(t)),
            Heard::Image(0, image(t, SIZE[0])),
        ]
    }

    #[test]
    fn a_frame_is_whole_once_its_five_messages_are_in_whatever_their_order() {
        let mut a = Assembler::new(SIZE);
        // Two frames' messages interleaved.
        let (mut first, mut second) = (parts(0.04), parts(0.08));
        second.reverse();
        let mut whole = Vec::new();
        while let Some(m) = first.pop() {
            whole.extend(self::whole(a.add(m)));
            whole.extend(second.pop().and_then(|m| self::whole(a.add(m))));
        }
        assert_eq!(whole.len(), 2);
        assert_eq!(whole[0].truth.frame, 1);
        assert_eq!(whole[1].truth.frame, 2);
        let f = &whole[1];
        assert_eq!(f.arm, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        assert_eq!(f.gaze, [-0.1, 0.2]);
        assert_eq!(f.lit, [true, false, true, true, true, true]);
        assert!((f.t - 0.08).abs() < 1e-9);
        // A lockstep robot repeats its frame while it waits: not taken again
        // but heard as there, and an older one as stale.
        for m in parts(0.08) {
            assert!(matches!(a.add(m), Added::Again));
        }
        for m in parts(0.04) {
            assert!(matches!(a.add(m), Added::Stale));
        }
        assert!(a.refused().is_none());
        assert_eq!(a.never_heard(), None);
    }

    #[test]
    fn a_robot_without_ground_truth_is_told_what_it_never_sent() {
        let mut a = Assembler::new(SIZE);
        assert_eq!(a.never_heard(), None, "nothing heard: the robot is away");
        for m in parts(0.04) {
            if !matches!(m, Heard::Truth(_)) {
                assert!(matches!(a.add(m), Added::Part));
            }
        }
        assert_eq!(a.never_heard().as_deref(), Some("sim/ground_truth"));
    }

    #[test]
    fn a_message_that_does_not_check_out_is_refused_and_said_why() {
        let mut a = Assembler::new(SIZE);
        for m in parts(0.04) {
            let m = match m {
                Heard::Image(0, _) => Heard::Image(0, image(0.04, 5)),
                m => m,
            };
            assert!(whole(a.add(m)).is_none());
        }
        assert_eq!(
            a.refused(),
            Some("an image of 5x2 where the calibration's cameras are 4x2")
        );
        let mut bad = joints(0.04);
        bad.position[7] = f64::NAN;
        assert!(matches!(a.add(Heard::Joints(bad)), Added::Refused));
        assert!(a.refused().unwrap().contains("head_tilt"));
        assert!(matches!(
            a.add(Heard::Truth(Text { data: "{".into() })),
            Added::Refused
        ));
        assert!(
            a.refused()
                .unwrap()
                .starts_with("a ground truth that does not decode")
        );
        // The frame completes once a good left image comes.
        assert!(whole(a.add(Heard::Image(0, image(0.04, SIZE[0])))).is_some());
    }

    #[test]
    fn a_wall_clock_truth_finds_its_frame_and_a_far_future_stamp_is_refused() {
        // A robot's clock long past its start, where a time in seconds keeps
        // a stamp to within a hundred nanoseconds or so only.
        let t = 987_654_321.123_456_7;
        let mut a = Assembler::new(SIZE);
        let frames: Vec<RobotFrame> = parts(t)
            .into_iter()
            .filter_map(|m| whole(a.add(m)))
            .collect();
        assert_eq!(frames.len(), 1, "{:?}", a.refused());
        // One forged frame 10 s on cannot push the robot's own aside.
        for m in parts(t + 10.0) {
            assert!(matches!(a.add(m), Added::Refused));
        }
        assert!(a.refused().unwrap().contains("after the last whole frame"));
        let next: Vec<RobotFrame> = parts(t + 0.04)
            .into_iter()
            .filter_map(|m| whole(a.add(m)))
            .collect();
        assert_eq!(next.len(), 1);
    }
}
