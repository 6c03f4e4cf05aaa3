//! The robot service: a task's robot role, played by a robot on ROS 2. It
//! hears the robot's stereo pair, joints, LEDs and ground truth on the
//! robot's topics (`vservo_schemas::ros2::robot`) and publishes them as the
//! task's frames on the keys the sim would; it hands the task's screws,
//! head commands and captures back to the robot as ROS 2 commands. It knows
//! the robot by what it publishes and the task's believed model alone: the
//! sim behind `vservo robot` is one such robot, a real one another.
//!
//! One task at a time drives the robot; others wait their turn.

mod frames;

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use tokio::sync::{Semaphore, mpsc};
use vservo_bus::commands::Commands;
use vservo_bus::ros2::{Node, Publisher};
use vservo_bus::zenoh::{self, Session};
use vservo_bus::{image_encoding, put, put_bytes};
use vservo_model::RobotModel;
use vservo_schemas::CameraSide;
use vservo_schemas::codec::{self, encode_image, encode_pair};
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::*;
use vservo_schemas::ros2::msg::{JointState, Time, TwistStamped};
use vservo_schemas::ros2::robot::{self, HEAD_JOINTS, RobotTopics};

use frames::{Added, Assembler, Heard, RobotFrame};

/// The role it plays: the sim's, so the pipeline cannot tell them apart.
pub const NAME: Service = Service::Sim;
/// A task fails when the robot says nothing whole for this long.
pub const SILENCE: Duration = Duration::from_secs(5);
const ALL_LIT: [bool; 6] = [true; 6];
/// At most this many captures wait for the one under way.
const WAITING_CAPTURES: usize = 4;
/// A capture the robot has not shown within this many frames fails.
const CAPTURE_FRAMES: u64 = 50;
const SIDES: [CameraSide; 2] = [CameraSide::Left, CameraSide::Right];

/// Where the robot is: its ROS 2 domain and namespace.
#[derive(Debug, Clone)]
pub struct Robot {
    pub domain: u32,
    pub topics: RobotTopics,
}

pub async fn serve(session: Session, placement: vservo_bus::Placement, robot: Robot) -> Result<()> {
    let turn = Arc::new(Semaphore::new(1));
    vservo_bus::serve(session, NAME, placement, move |session, spec| {
        let (robot, turn) = (robot.clone(), turn.clone());
        async move {
            let _turn = turn.acquire_owned().await.context("the robot's turn")?;
            run_task(session, spec, robot).await
        }
    })
    .await
}

/// The commands the robot takes.
struct Out {
    twist: Publisher<TwistStamped>,
    head: Publisher<JointState>,
    leds: Publisher<JointState>,
}

impl Out {
    async fn look(&mut self, stamp: Time, gaze: [f64; 2]) -> Result<()> {
        let mut m = JointState::positions(0.0, &HEAD_JOINTS, &gaze);
        m.header.stamp = stamp;
        self.head.put(&m).await
    }

    async fn light(&mut self, stamp: Time, lit: &[bool; 6]) -> Result<()> {
        self.leds.put(&robot::leds(stamp, lit)).await
    }

    async fn drive(&mut self, stamp: Time, screw: &Twist) -> Result<()> {
        self.twist.put(&robot::twist_stamped(stamp, screw)).await
    }
}

/// A capture under way: the frames seen when its commands went out, and
/// the LEDs it asked for.
struct Capture {
    query: zenoh::query::Query,
    since: u64,
    lit: [bool; 6],
}

/// One task's run of the robot.
struct Bridge {
    keys: TaskKeys,
    clock: Clock,
    model: RobotModel,
    out: Out,
    /// The newest whole frame, and how many came this task.
    latest: Option<RobotFrame>,
    seen: u64,
    /// The robot time of the task's first frame.
    origin: Option<f64>,
    captures: VecDeque<zenoh::query::Query>,
    capture: Option<Capture>,
    /// Set once the initialisation's result is in.
    running: bool,
    /// The task frame last published, and (realtime) the robot stamps of
    /// the latest ones, for the screws that answer them.
    frame: u64,
    stamps: VecDeque<(u64, Time)>,
    /// Lockstep: the twist has gone; the next frame is the task's.
    awaiting: bool,
    gaze: [f64; 2],
    /// The last twist sent, for a lockstep robot that says it waits still.
    last_twist: Option<(Time, Twist)>,
    commands: Commands,
    bufs: [Vec<u8>; 2],
}

async fn run_task(session: Session, spec: TaskSpec, robot: Robot) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    let model = RobotModel::of_task(&spec).context("the task's calibration")?;
    let topics = &robot.topics;
    let mut node = Node::new(&session, robot.domain, topics.namespace(), "vservo")?;
    let out = Out {
        twist: node.publisher(&topics.cmd_twist())?,
        head: node.publisher(&topics.head_command())?,
        leds: node.publisher(&topics.led_command())?,
    };
    let (tx, mut heard) = mpsc::channel(64);
    let _subscriptions = [
        node.subscribe(&topics.image(CameraSide::Left), tx.clone(), |m| {
            Heard::Image(0, m)
        })
        .await?,
        node.subscribe(&topics.image(CameraSide::Right), tx.clone(), |m| {
            Heard::Image(1, m)
        })
        .await?,
        node.subscribe(&topics.joint_states(), tx.clone(), Heard::Joints)
            .await?,
        node.subscribe(&topics.led_states(), tx.clone(), Heard::Leds)
            .await?,
        node.subscribe(&topics.ground_truth(), tx, Heard::Truth)
            .await?,
    ];
    let (captures, mut inbox) = vservo_bus::commands::open(&session, &keys, NAME).await?;
    let intrinsics = &model.rig.intrinsics;
    let mut assembler = Assembler::new([intrinsics.width, intrinsics.height]);
    let mut bridge = Bridge {
        keys,
        clock: spec.clock,
        model,
        out,
        latest: None,
        seen: 0,
        origin: None,
        captures: VecDeque::new(),
        capture: None,
        running: false,
        frame: 0,
        stamps: VecDeque::new(),
        awaiting: false,
        gaze: [0.0; 2],
        last_twist: None,
        commands: Commands::default(),
        bufs: [Vec::new(), Vec::new()],
    };
    let mut silent_since = tokio::time::Instant::now();
    loop {
        tokio::select! {
            m = heard.recv() => {
                let Some(m) = m else { return Ok(()) };
                match assembler.add(m) {
                    Added::Frame(f) => {
                        silent_since = tokio::time::Instant::now();
                        bridge.on_frame(&session, *f).await?;
                    }
                    Added::Again => {
                        silent_since = tokio::time::Instant::now();
                        bridge.on_again().await?;
                    }
                    Added::Part | Added::Stale | Added::Refused => {}
                }
            }
            msg = inbox.recv() => {
                let Some(msg) = msg else { return Ok(()) };
                if bridge.on_message(msg).await? {
                    return Ok(());
                }
            }
            query = captures.recv_async() => {
                let Ok(query) = query else { return Ok(()) };
                // Vision asks one capture at a time: a flood of queries is
                // answered, not kept.
                if bridge.captures.len() >= WAITING_CAPTURES {
                    let _ = query.reply_err("the robot has captures enough waiting; ask again").await;
                    continue;
                }
                bridge.captures.push_back(query);
                bridge.next_capture().await?;
            }
            _ = tokio::time::sleep_until(silent_since + SILENCE) => {
                let mut why = assembler.never_heard().map(|n| format!(" (nothing on {n})")).unwrap_or_default();
                if let Some(r) = assembler.refused() {
                    why += &format!(" (the last message refused: {r})");
                }
                let failure = format!(
                    "the robot on {} (ROS 2 domain {}) published no whole frame for {} s{why}: is it running, in this domain and namespace?",
                    robot.topics.namespace(),
                    robot.domain,
                    SILENCE.as_secs()
                );
                // A capture waiting on the robot fails with the reason too.
                let waiting = bridge.capture.take().map(|c| c.query);
                for query in waiting.into_iter().chain(bridge.captures.drain(..)) {
                    let _ = query.reply_err(failure.clone()).await;
                }
                anyhow::bail!(failure);
            }
        }
    }
}

impl Bridge {
    /// The task's time of a robot frame.
    fn task_time(&self, f: &RobotFrame) -> f64 {
        self.origin.map_or(0.0, |t0| f.t - t0)
    }

    async fn on_frame(&mut self, session: &Session, f: RobotFrame) -> Result<()> {
        self.origin.get_or_insert(f.t);
        self.seen += 1;
        let (stamp, lit, gaze) = (f.stamp, f.lit, f.gaze);
        // A head is still when two frames show it where it was.
        let still = self.latest.as_ref().is_some_and(|l| l.gaze == gaze);
        self.latest = Some(f);
        if let Some(c) = &self.capture {
            // The second frame after the commands shows them on a realtime
            // robot too, which may have taken the first before they came.
            let shown = self.seen >= c.since + 2 && lit == c.lit && still;
            if !shown {
                if self.seen >= c.since + CAPTURE_FRAMES {
                    let c = self.capture.take().expect("a capture");
                    let why = format!(
                        "the robot did not show the capture's LEDs {:?} with its head still within {CAPTURE_FRAMES} frames",
                        c.lit
                    );
                    let _ = c.query.reply_err(why).await;
                    return self.after_capture(stamp).await;
                }
                // The arm holds; a lockstep robot takes its next frame.
                return self.drive(stamp, Twist::default()).await;
            }
            let c = self.capture.take().expect("a capture");
            self.answer(c).await;
            return self.after_capture(stamp).await;
        }
        let forward = self.running
            && match self.clock {
                Clock::Lockstep => std::mem::take(&mut self.awaiting),
                Clock::Realtime => lit == ALL_LIT,
            };
        if forward {
            self.publish(session).await?;
        } else if self.running && self.clock == Clock::Realtime {
            // Dark LEDs outside a capture (a lost or stray command): light
            // them, and step a lockstep robot on to a frame that shows it.
            self.out.light(stamp, &ALL_LIT).await?;
            self.drive(stamp, Twist::default()).await?;
        }
        self.next_capture().await?;
        Ok(())
    }

    /// A capture answered or given up: during the task the head and LEDs go
    /// back and the task's frames go on.
    async fn after_capture(&mut self, stamp: Time) -> Result<()> {
        if self.running {
            self.out.look(stamp, self.gaze).await?;
            self.out.light(stamp, &ALL_LIT).await?;
        }
        if !self.next_capture().await? && self.running {
            match self.clock {
                Clock::Lockstep => self.drive_lockstep().await?,
                Clock::Realtime => self.drive(stamp, Twist::default()).await?,
            }
        }
        Ok(())
    }

    /// The robot says its last frame again: it waits for a twist. The one
    /// it waits for goes again (lost, or taken by another), or a zero one
    /// steps it on to the frame the task waits for.
    async fn on_again(&mut self) -> Result<()> {
        let Some(stamp) = self.latest.as_ref().map(|f| f.stamp) else {
            return Ok(());
        };
        match self.last_twist {
            Some((at, screw)) if at == stamp => self.out.drive(stamp, &screw).await,
            _ if self.capture.is_some() || (self.running && self.clock == Clock::Realtime) => {
                self.drive(stamp, Twist::default()).await
            }
            _ => Ok(()),
        }
    }

    /// Sends a twist, remembered for a robot that did not take it.
    async fn drive(&mut self, stamp: Time, screw: Twist) -> Result<()> {
        self.last_twist = Some((stamp, screw));
        self.out.drive(stamp, &screw).await
    }

    /// Publishes the latest robot frame as the task's next frame.
    async fn publish(&mut self, session: &Session) -> Result<()> {
        let f = self.latest.as_ref().expect("a frame");
        let t = self.task_time(f);
        // The robot's frames of this task, counted here: a robot's own
        // counter is not to be trusted to rise.
        self.frame = self.seen - 1;
        let frame = self.frame;
        self.stamps.push_back((frame, f.stamp));
        if self.stamps.len() > 16 {
            self.stamps.pop_front();
        }
        for (k, side) in SIDES.into_iter().enumerate() {
            self.encode(k, side, frame, t);
            put_bytes(
                session,
                &self.keys.image(side),
                self.bufs[k].clone(),
                image_encoding(),
            )
            .await?;
        }
        let f = self.latest.as_ref().expect("a frame");
        let kin = KinematicPose {
            frame,
            t,
            encoders_rad: f.arm,
            b_h_e: Pose::from(&self.model.arm.fk(&f.arm)),
        };
        put(session, &self.keys.kinematics(), &kin).await?;
        let truth = GroundTruth {
            frame,
            t,
            ..f.truth.clone()
        };
        put(session, &self.keys.truth(), &truth).await
    }

    /// The latest frame's image `k` in vservo's form, into `bufs[k]`.
    fn encode(&mut self, k: usize, side: CameraSide, frame: u64, t: f64) {
        let f = self.latest.as_ref().expect("a frame");
        let image = &f.images[k];
        let header = ImageHeader {
            frame,
            t,
            side,
            width: image.width,
            height: image.height,
            gaze: f.gaze,
            lit: f.lit,
        };
        encode_image(&header, &image.data.0, &mut self.bufs[k]);
    }

    /// Replies to a capture with the latest frame's pair.
    async fn answer(&mut self, c: Capture) {
        let f = self.latest.as_ref().expect("a frame");
        let t = self.task_time(f);
        for (k, side) in SIDES.into_iter().enumerate() {
            self.encode(k, side, self.frame, t);
        }
        let pair = encode_pair(&self.bufs[0], &self.bufs[1]);
        let _ = c
            .query
            .reply(c.query.key_expr().clone(), pair)
            .encoding(image_encoding())
            .await;
    }

    /// Starts the next capture when none is under way and the robot has
    /// a frame to go on; false when none started.
    async fn next_capture(&mut self) -> Result<bool> {
        if self.capture.is_some() || self.awaiting {
            return Ok(false);
        }
        let Some(stamp) = self.latest.as_ref().map(|f| f.stamp) else {
            return Ok(false);
        };
        while let Some(query) = self.captures.pop_front() {
            let request = query
                .payload()
                .map(|p| codec::decode::<CaptureRequest>(&p.to_bytes()));
            let req = match request {
                Some(Ok(req)) => req,
                Some(Err(e)) => {
                    vservo_bus::dropped(query.key_expr().as_str(), &e);
                    let _ = query.reply_err(e.to_string()).await;
                    continue;
                }
                None => {
                    let _ = query
                        .reply_err("a capture needs a CaptureRequest payload")
                        .await;
                    continue;
                }
            };
            if let Some(gaze) = req.gaze {
                self.out.look(stamp, gaze).await?;
            }
            self.out.light(stamp, &req.lit).await?;
            // The arm holds while the robot takes the frames.
            self.drive(stamp, Twist::default()).await?;
            self.capture = Some(Capture {
                query,
                since: self.seen,
                lit: req.lit,
            });
            return Ok(true);
        }
        Ok(false)
    }

    /// A message of the task; true when the task has ended.
    async fn on_message(&mut self, msg: vservo_bus::Incoming) -> Result<bool> {
        if !self.running && msg.key == self.keys.init() {
            match msg.decode::<InitResult>() {
                Ok(init) => {
                    self.running = true;
                    self.gaze = init.gaze;
                    let stamp = self.latest.as_ref().map_or_else(Time::default, |f| f.stamp);
                    self.out.look(stamp, init.gaze).await?;
                    self.out.light(stamp, &ALL_LIT).await?;
                    // A lockstep robot takes the task's first frame on it.
                    self.awaiting = self.clock == Clock::Lockstep;
                    self.drive(stamp, Twist::default()).await?;
                }
                Err(e) => vservo_bus::dropped(&msg.key, &e),
            }
            return Ok(false);
        }
        let (was_head, was_screw) = (
            self.commands.head.as_ref().map(|h| h.frame),
            self.commands.screw.as_ref().map(|(s, _)| s.frame),
        );
        self.commands.take(msg, &self.keys, self.frame);
        if self.commands.finished() {
            return Ok(true);
        }
        if !self.running {
            return Ok(false);
        }
        match self.clock {
            Clock::Lockstep => self.drive_lockstep().await?,
            Clock::Realtime => {
                if let Some(h) = &self.commands.head
                    && Some(h.frame) != was_head
                {
                    self.gaze = h.gaze;
                    // A capture's head stays until it is answered; the
                    // head goes back to this gaze after it.
                    if self.capture.is_none() {
                        let stamp = self.latest.as_ref().map_or_else(Time::default, |f| f.stamp);
                        self.out.look(stamp, self.gaze).await?;
                    }
                }
                let answer = self
                    .commands
                    .screw
                    .as_ref()
                    .filter(|(s, _)| Some(s.frame) != was_screw)
                    .and_then(|(s, _)| {
                        let (_, stamp) = self.stamps.iter().find(|(f, _)| *f == s.frame)?;
                        Some((*stamp, if s.stale { Twist::default() } else { s.e_screw }))
                    });
                if let Some((stamp, screw)) = answer
                    && self.capture.is_none()
                {
                    self.drive(stamp, screw).await?;
                }
            }
        }
        Ok(false)
    }

    /// Lockstep: once the frame's screw, head and status are in (and no
    /// capture holds the robot), the head turns and the arm takes its step.
    async fn drive_lockstep(&mut self) -> Result<()> {
        if self.clock != Clock::Lockstep
            || self.awaiting
            || self.capture.is_some()
            || !self.commands.complete(self.frame)
        {
            return Ok(());
        }
        let Some(stamp) = self.latest.as_ref().map(|f| f.stamp) else {
            return Ok(());
        };
        if let Some(h) = &self.commands.head {
            self.gaze = h.gaze;
            self.out.look(stamp, self.gaze).await?;
        }
        let screw = match &self.commands.screw {
            Some((s, _)) if !s.stale => s.e_screw,
            _ => Twist::default(),
        };
        self.awaiting = true;
        self.drive(stamp, screw).await
    }
}
