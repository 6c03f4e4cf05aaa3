//! The sim service: the world behind the Zenoh keys. Each frame it renders the
//! stereo pair, reports the kinematic pose from the encoders through the
//! nominal model and the ground truth on its own key, then moves the arm by
//! the frame's control screw (lockstep) or by the freshest one (realtime,
//! with a watchdog). Before the loop it answers the initialisation's captures.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use image::RgbImage;
use vservo_bus::commands::{Captures, Commands, answers_recent_frame};
use vservo_bus::zenoh::{self, Session};
use vservo_bus::{Inbox, image_encoding, put, put_bytes};
use vservo_geometry::Screw;
use vservo_schemas::CameraSide;
use vservo_schemas::codec::{self, encode_image, encode_pair};
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::*;
use vservo_sim::{FRAME_DT_S, Gaze, LED_COUNT, Renderer, RobotModel, World};

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Sim;
pub use vservo_bus::commands::WATCHDOG;
/// Head joint limits (rad).
const PAN_LIMIT: f64 = 1.2;
const TILT_LIMIT: f64 = 1.0;
const SIDES: [CameraSide; 2] = [CameraSide::Left, CameraSide::Right];

pub async fn serve(session: Session, placement: vservo_bus::Placement) -> Result<()> {
    vservo_bus::serve(session, NAME, placement, run_task).await
}

pub mod ros2;

struct Sim {
    world: World,
    renderer: Renderer,
    images: [RgbImage; 2],
    bufs: [Vec<u8>; 2],
}

impl Sim {
    /// Renders both cameras into the images; which LEDs each sees.
    fn render_images(&mut self) -> [[bool; LED_COUNT]; 2] {
        let _t = vservo_bus::stage::Timer::start(vservo_bus::stage::Stage::Render);
        let mut visible = [[false; LED_COUNT]; 2];
        for (k, side) in SIDES.into_iter().enumerate() {
            visible[k] = self
                .world
                .render(&mut self.renderer, side, &mut self.images[k])
                .visible;
        }
        visible
    }

    /// Renders both cameras into the image buffers and their messages.
    fn render(&mut self) -> [[bool; LED_COUNT]; 2] {
        let visible = self.render_images();
        for (k, side) in SIDES.into_iter().enumerate() {
            let header = ImageHeader {
                frame: self.world.frame,
                t: self.world.t,
                side,
                width: self.images[k].width(),
                height: self.images[k].height(),
                gaze: [self.world.gaze.pan, self.world.gaze.tilt],
                lit: self.world.gripper.lit,
            };
            encode_image(&header, self.images[k].as_raw(), &mut self.bufs[k]);
        }
        visible
    }

    /// Moves the arm by `screw` for a frame: what held it back, and its
    /// fastest joint's speed (rad/s).
    fn step(&mut self, screw: &Screw) -> (Option<String>, f64) {
        let before = self.world.q;
        let report = self.world.step(screw);
        let speed = before
            .iter()
            .zip(&self.world.q)
            .map(|(a, b)| (b - a).abs() / FRAME_DT_S)
            .fold(0.0, f64::max);
        (held_back(&report), speed)
    }

    fn look(&mut self, gaze: [f64; 2]) {
        if gaze.iter().all(|g| g.is_finite()) {
            self.world.gaze = Gaze {
                pan: gaze[0].clamp(-PAN_LIMIT, PAN_LIMIT),
                tilt: gaze[1].clamp(-TILT_LIMIT, TILT_LIMIT),
            };
        }
    }

    fn truth(
        &self,
        visible: [[bool; LED_COUNT]; 2],
        arm_stopped: bool,
        speed: f64,
        saturation: Option<String>,
    ) -> GroundTruth {
        let w = &self.world;
        let w_h_e = w.w_h_e();
        let e_g = w.gripper.e_g();
        GroundTruth {
            frame: w.frame,
            t: w.t,
            w_h_e: Pose::from(&w_h_e),
            w_h_g: Pose::from(&w.w_h_g()),
            w_h_o: Pose::from(&w.target.w_h_o()),
            b_h_w: Pose::from(&w.b_h_w),
            g3: (w_h_e * e_g[2]).into(),
            g5: (w_h_e * e_g[4]).into(),
            a: w.target.a.into(),
            b: w.target.b.into(),
            visible,
            joints_rad: w.q,
            arm_stopped,
            max_joint_speed: speed,
            saturation,
        }
    }
}

async fn run_task(session: Session, spec: TaskSpec) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    // The robot's own controller runs on the arm the task's calibration gives.
    let model = RobotModel::of_task(&spec).context("the task's calibration")?;
    let world = World::believing(&spec.scenario, spec.seed, model).context("building the world")?;
    let mut sim = Sim {
        world,
        renderer: Renderer::new(spec.seed),
        images: [RgbImage::new(1, 1), RgbImage::new(1, 1)],
        bufs: [Vec::new(), Vec::new()],
    };
    let (captures, mut inbox) = vservo_bus::commands::open(&session, &keys, NAME).await?;

    // The initialisation: frames on request, until its result.
    loop {
        tokio::select! {
            query = captures.recv_async() => {
                let Ok(query) = query else { return Ok(()) };
                sim.capture(&query, true).await;
            }
            msg = inbox.recv() => {
                let Some(msg) = msg else { return Ok(()) };
                if msg.key == keys.init() {
                    match msg.decode::<InitResult>() {
                        Ok(init) => {
                            sim.look(init.gaze);
                            break;
                        }
                        Err(e) => vservo_bus::dropped(&msg.key, &e),
                    }
                } else if msg.ends_task(&keys) {
                    return Ok(());
                }
            }
        }
    }
    run_loop(&session, &keys, &spec, &mut sim, &mut inbox, &captures).await
}

impl Sim {
    /// Answers one capture: the head turned as asked, the LEDs lit as asked.
    /// Before the task a capture takes a frame of sim time; during it
    /// (re-initialisation) the world holds still and the capture is one more
    /// exposure of the current frame, with its own noise, after which the
    /// head and LEDs are as they were.
    async fn capture(&mut self, query: &zenoh::query::Query, advance: bool) {
        let request = query
            .payload()
            .map(|p| codec::decode::<CaptureRequest>(&p.to_bytes()));
        match request {
            Some(Ok(req)) => {
                let (gaze, lit) = (self.world.gaze, self.world.gripper.lit);
                if let Some(g) = req.gaze {
                    self.look(g);
                }
                self.world.gripper.lit = req.lit;
                if advance {
                    self.world.step(&Screw::ZERO);
                } else {
                    self.world.exposure += 1;
                }
                self.render();
                // During the task a capture is a look, not a command: the
                // head and the LEDs go back, so no peer's capture moves the
                // robot (the head follows control's commands alone).
                if !advance {
                    (self.world.gaze, self.world.gripper.lit) = (gaze, lit);
                }
                let pair = encode_pair(&self.bufs[0], &self.bufs[1]);
                let _ = query
                    .reply(query.key_expr().clone(), pair)
                    .encoding(image_encoding())
                    .await;
            }
            Some(Err(e)) => {
                vservo_bus::dropped(query.key_expr().as_str(), &e);
                let _ = query.reply_err(e.to_string()).await;
            }
            None => {
                let _ = query
                    .reply_err("a capture needs a CaptureRequest payload")
                    .await;
            }
        }
    }
}

/// What held the arm back over a frame, in words; None when nothing did.
fn held_back(report: &vservo_sim::MotionReport) -> Option<String> {
    if !report.saturated() && report.max_damping == 0.0 {
        return None;
    }
    let joints: Vec<String> = (1..=6)
        .filter(|j| report.at_position_limit[j - 1])
        .map(|j| j.to_string())
        .collect();
    let mut what = Vec::new();
    if !joints.is_empty() {
        what.push(format!("joint {} at its position limit", joints.join(", ")));
    }
    if report.speed_scale < 1.0 {
        what.push(format!(
            "joint rates scaled by {:.2} to the speed limits",
            report.speed_scale
        ));
    }
    // Near a singularity the damped rates barely move the arm: at the edge
    // of its reach, its elbow straight, or with its wrist lined up.
    if report.max_damping > 0.0 {
        what.push(format!(
            "rates damped near a singularity (manipulability {:.1e})",
            report.min_manipulability
        ));
    }
    Some(what.join(", "))
}

async fn run_loop(
    session: &Session,
    keys: &TaskKeys,
    spec: &TaskSpec,
    sim: &mut Sim,
    inbox: &mut Inbox,
    captures: &Captures,
) -> Result<()> {
    let image_keys = [keys.image(CameraSide::Left), keys.image(CameraSide::Right)];
    let mut commands = Commands::default();
    let (mut arm_stopped, mut speed, mut saturation) = (false, 0.0, None);
    let mut next_tick = Instant::now();
    loop {
        // Captures of a re-initialisation may have left some LEDs dark.
        sim.world.gripper.lit = [true; LED_COUNT];
        let visible = sim.render();
        for k in 0..2 {
            put_bytes(
                session,
                &image_keys[k],
                sim.bufs[k].clone(),
                image_encoding(),
            )
            .await?;
        }
        let encoders = sim.world.encoders();
        let kin = KinematicPose {
            frame: sim.world.frame,
            t: sim.world.t,
            encoders_rad: encoders,
            b_h_e: Pose::from(&sim.world.kinematic_pose(&encoders)),
        };
        put(session, &keys.kinematics(), &kin).await?;
        put(
            session,
            &keys.truth(),
            &sim.truth(visible, arm_stopped, speed, saturation.clone()),
        )
        .await?;

        let frame = sim.world.frame;
        let screw = match spec.clock {
            Clock::Lockstep => {
                while !commands.complete(frame) && !commands.finished() {
                    tokio::select! {
                        msg = inbox.recv() => match msg {
                            Some(msg) => commands.take(msg, keys, frame),
                            None => return Ok(()),
                        },
                        Ok(query) = captures.recv_async() => sim.capture(&query, false).await,
                    }
                }
                arm_stopped = commands.screw.as_ref().is_none_or(|(s, _)| s.stale);
                commands.screw.as_ref().map(|(s, _)| s.e_screw)
            }
            Clock::Realtime => {
                next_tick += Duration::from_secs_f64(FRAME_DT_S);
                loop {
                    tokio::select! {
                        msg = tokio::time::timeout_at(next_tick.into(), inbox.recv()) => match msg {
                            Ok(Some(msg)) => commands.take(msg, keys, frame),
                            _ => break,
                        },
                        Ok(query) = captures.recv_async() => sim.capture(&query, false).await,
                    }
                }
                let now = sim.world.t;
                let fresh = commands.screw.as_ref().filter(|(s, at)| {
                    at.elapsed() <= WATCHDOG && !s.stale && answers_recent_frame(s.t, now)
                });
                arm_stopped = fresh.is_none();
                fresh.map(|(s, _)| s.e_screw)
            }
        };
        if commands.finished() {
            return Ok(());
        }
        if let Some(h) = &commands.head {
            sim.look(h.gaze);
        }
        let screw = screw.map_or(Screw::ZERO, |t| Screw {
            omega: t.omega,
            v: t.v,
        });
        (saturation, speed) = sim.step(if arm_stopped { &Screw::ZERO } else { &screw });
    }
}
