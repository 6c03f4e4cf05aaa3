//! The sim as a ROS 2 robot (`vservo robot`): one world, whose stereo pair,
//! joints, LEDs and ground truth go out on the robot's ROS 2 topics
//! (`vservo_schemas::ros2::robot`), moved by the twists, head and LED
//! commands it hears there. It knows nothing of vservo's keys or tasks.
//! Lockstep, it takes a step when the twist stamped with its current frame
//! comes (and says its frame again every half second until then);
//! realtime, it steps every 40 ms on the freshest twist, the watchdog's.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use image::RgbImage;
use tokio::sync::mpsc;
use vservo_bus::commands::{WATCHDOG, answers_recent_frame};
use vservo_bus::ros2::{Node, RawPublisher};
use vservo_bus::zenoh::Session;
use vservo_geometry::Screw;
use vservo_schemas::Scenario;
use vservo_schemas::messages::Clock;
use vservo_schemas::ros2::msg::{self, JointState, Time, TwistStamped};
use vservo_schemas::ros2::robot::{self, ARM_JOINTS, HEAD_JOINTS, RobotTopics};
use vservo_schemas::ros2::{self as ros, RosMessage};
use vservo_sim::{FRAME_DT_S, Renderer, RobotModel, World};

use crate::{SIDES, Sim};

/// How often a lockstep robot says its frame again while it waits.
const REPEAT: Duration = Duration::from_millis(500);

/// What the robot hears.
enum Command {
    Twist(TwistStamped),
    Head(JointState),
    Leds(JointState),
}

/// The robot's topics out, each with the encoded message of the frame.
struct Out {
    topics: [(RawPublisher, Vec<u8>); 5],
}

impl Out {
    fn encode<T: RosMessage>(&mut self, k: usize, m: &T) {
        ros::encode(m, &mut self.topics[k].1);
    }

    async fn publish(&mut self) -> Result<()> {
        for (publisher, payload) in &mut self.topics {
            publisher.put(payload.clone()).await?;
        }
        Ok(())
    }
}

const LEDS: usize = 0;
const JOINTS: usize = 1;
const TRUTH: usize = 2;
const IMAGES: [usize; 2] = [3, 4];

/// Runs the world of `scenario` and `seed` as a ROS 2 robot in `domain`
/// until the session closes.
pub async fn serve(
    session: Session,
    scenario: &Scenario,
    seed: u64,
    clock: Clock,
    domain: u32,
    topics: &RobotTopics,
) -> Result<()> {
    // The robot's own controller runs on the arm it believes it has.
    let model = RobotModel::believed(scenario);
    let world = World::believing(scenario, seed, model).context("building the world")?;
    let mut sim = Sim {
        world,
        renderer: Renderer::new(seed),
        images: [RgbImage::new(1, 1), RgbImage::new(1, 1)],
        bufs: [Vec::new(), Vec::new()],
    };
    let mut node = Node::new(&session, domain, topics.namespace(), "sim")?;
    let mut out = Out {
        topics: [
            (
                node.raw_publisher(&topics.led_states(), JointState::TYPE)?,
                Vec::new(),
            ),
            (
                node.raw_publisher(&topics.joint_states(), JointState::TYPE)?,
                Vec::new(),
            ),
            (
                node.raw_publisher(&topics.ground_truth(), msg::Text::TYPE)?,
                Vec::new(),
            ),
            (
                node.raw_publisher(&topics.image(SIDES[0]), msg::Image::TYPE)?,
                Vec::new(),
            ),
            (
                node.raw_publisher(&topics.image(SIDES[1]), msg::Image::TYPE)?,
                Vec::new(),
            ),
        ],
    };
    let (tx, mut rx) = mpsc::channel(256);
    let _subscriptions = [
        node.subscribe(&topics.cmd_twist(), tx.clone(), Command::Twist)
            .await?,
        node.subscribe(&topics.head_command(), tx.clone(), Command::Head)
            .await?,
        node.subscribe(&topics.led_command(), tx, Command::Leds)
            .await?,
    ];
    let mut motion = Motion::default();
    let mut next_tick = Instant::now();
    loop {
        let stamp = frame(&mut sim, &mut out, &motion);
        out.publish().await?;
        let screw = match clock {
            Clock::Lockstep => {
                // Said again on a clock of its own, however busy the
                // commands keep it.
                let first = tokio::time::Instant::now() + REPEAT;
                let mut repeat = tokio::time::interval_at(first, REPEAT);
                loop {
                    tokio::select! {
                        c = rx.recv() => match c {
                            Some(Command::Twist(t)) if t.header.stamp == stamp => {
                                match robot::screw_of(&t) {
                                    Ok(s) => break Some(s),
                                    Err(e) => vservo_bus::dropped(&topics.cmd_twist(), &e),
                                }
                            }
                            Some(Command::Twist(_)) => {
                                vservo_bus::dropped(&topics.cmd_twist(), &"not stamped with the frame");
                            }
                            Some(c) => sim.obey(c, topics),
                            None => return Ok(()),
                        },
                        _ = repeat.tick() => out.publish().await?,
                    }
                }
            }
            Clock::Realtime => {
                next_tick += Duration::from_secs_f64(FRAME_DT_S);
                while let Ok(c) = tokio::time::timeout_at(next_tick.into(), rx.recv()).await {
                    match c {
                        Some(Command::Twist(t)) => motion.hear(t, stamp, topics),
                        Some(c) => sim.obey(c, topics),
                        None => return Ok(()),
                    }
                }
                motion.fresh(sim.world.t)
            }
        };
        // A zero twist holds the arm as surely as none.
        motion.arm_stopped = screw.is_none_or(|s| s == vservo_schemas::messages::Twist::default());
        let screw = screw.map_or(Screw::ZERO, |t| Screw {
            omega: t.omega,
            v: t.v,
        });
        (motion.saturation, motion.speed) = sim.step(&screw);
    }
}

/// How the arm moved over the last frame, and the freshest twist heard.
#[derive(Default)]
struct Motion {
    arm_stopped: bool,
    speed: f64,
    saturation: Option<String>,
    twist: Option<(TwistStamped, Instant)>,
}

impl Motion {
    /// Realtime: keeps the newest twist by its stamp, so a replay cannot
    /// push aside a fresh one; one stamped after the current frame `now`
    /// answers no frame yet, and could only push the real ones aside.
    fn hear(&mut self, t: TwistStamped, now: Time, topics: &RobotTopics) {
        let at = robot::seconds(t.header.stamp);
        if at > robot::seconds(now) {
            vservo_bus::dropped(&topics.cmd_twist(), &"stamped after the robot's frame");
            return;
        }
        let newer = self
            .twist
            .as_ref()
            .is_none_or(|(held, _)| at >= robot::seconds(held.header.stamp));
        if newer {
            self.twist = Some((t, Instant::now()));
        } else {
            vservo_bus::dropped(&topics.cmd_twist(), &"older than the twist held");
        }
    }

    /// The twist to move by at sim time `now`: one that answers a frame of
    /// the watchdog's time and came within it, or none.
    fn fresh(&self, now: f64) -> Option<vservo_schemas::messages::Twist> {
        let (t, at) = self.twist.as_ref()?;
        let recent =
            at.elapsed() <= WATCHDOG && answers_recent_frame(robot::seconds(t.header.stamp), now);
        recent.then(|| robot::screw_of(t).ok()).flatten()
    }
}

/// Renders the frame and encodes its messages; returns its stamp.
fn frame(sim: &mut Sim, out: &mut Out, motion: &Motion) -> Time {
    let visible = sim.render_images();
    let w = &sim.world;
    let stamp = Time::from_seconds(w.t);
    out.encode(LEDS, &robot::leds(stamp, &w.gripper.lit));
    let gaze = [w.gaze.pan, w.gaze.tilt];
    let encoders = sim.world.encoders();
    let names: Vec<&str> = ARM_JOINTS.iter().chain(&HEAD_JOINTS).copied().collect();
    let mut joints = JointState::positions(0.0, &names, &[&encoders[..], &gaze[..]].concat());
    joints.header.stamp = stamp;
    out.encode(JOINTS, &joints);
    let truth = sim.truth(
        visible,
        motion.arm_stopped,
        motion.speed,
        motion.saturation.clone(),
    );
    let json = String::from_utf8(vservo_schemas::codec::encode(&truth)).expect("JSON is UTF-8");
    out.encode(TRUTH, &msg::Text { data: json });
    for (k, side) in SIDES.into_iter().enumerate() {
        let image = &sim.images[k];
        let m = msg::Image {
            header: msg::Header {
                stamp,
                frame_id: side.name().into(),
            },
            height: image.height(),
            width: image.width(),
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 3 * image.width(),
            data: msg::Bytes(image.as_raw().clone()),
        };
        out.encode(IMAGES[k], &m);
    }
    stamp
}

impl Sim {
    /// A head or LED command, applied at once: the next frame shows it.
    fn obey(&mut self, c: Command, topics: &RobotTopics) {
        match c {
            Command::Head(j) => match robot::positions_of(&j, &HEAD_JOINTS) {
                Some(gaze) => self.look(gaze),
                None => {
                    vservo_bus::dropped(&topics.head_command(), &"no finite head_pan and head_tilt")
                }
            },
            Command::Leds(j) => match robot::lit_of(&j) {
                Some(lit) => self.world.gripper.lit = lit,
                None => vservo_bus::dropped(&topics.led_command(), &"not all six LEDs, finite"),
            },
            Command::Twist(_) => {}
        }
    }
}
