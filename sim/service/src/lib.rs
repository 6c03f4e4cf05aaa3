//! The sim service: the world behind the Zenoh keys. Each frame it renders the
//! stereo pair, reports the kinematic pose from the encoders through the
//! nominal model and the ground truth on its own key, then moves the arm by
//! the frame's control screw (lockstep) or by the freshest one (realtime,
//! with a watchdog). Before the loop it answers the initialisation's captures.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use image::RgbImage;
use vservo_bus::zenoh::{self, Session};
use vservo_bus::{Inbox, image_encoding, put, put_bytes};
use vservo_geometry::Screw;
use vservo_schemas::CameraSide;
use vservo_schemas::codec::{self, encode_image, encode_pair};
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::*;
use vservo_sim::{FRAME_DT_S, Gaze, LED_COUNT, Renderer, RobotModel, World};

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Sim;
/// The arm stops when no fresh screw arrived within this time (realtime).
pub const WATCHDOG: Duration = Duration::from_millis(100);
/// Head joint limits (rad).
const PAN_LIMIT: f64 = 1.2;
const TILT_LIMIT: f64 = 1.0;

pub async fn serve(session: Session, placement: vservo_bus::Placement) -> Result<()> {
    vservo_bus::serve(session, NAME, placement, run_task).await
}

struct Sim {
    world: World,
    renderer: Renderer,
    images: [RgbImage; 2],
    bufs: [Vec<u8>; 2],
}

impl Sim {
    /// Renders both cameras into the image buffers and their messages.
    fn render(&mut self) -> [[bool; LED_COUNT]; 2] {
        let _t = vservo_bus::stage::Timer::start(vservo_bus::stage::Stage::Render);
        let mut visible = [[false; LED_COUNT]; 2];
        for (k, side) in [CameraSide::Left, CameraSide::Right]
            .into_iter()
            .enumerate()
        {
            let truth = self
                .world
                .render(&mut self.renderer, side, &mut self.images[k]);
            visible[k] = truth.visible;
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
    // Queryables first: a service may ask as soon as all are ready.
    let captures = session
        .declare_queryable(keys.capture().as_str())
        .await
        .map_err(|e| anyhow::anyhow!("declaring {}: {e}", keys.capture()))?;
    let mut inbox = Inbox::listen(
        &session,
        &keys,
        NAME,
        &[
            &keys.init(),
            &keys.head(),
            &keys.screw(),
            &keys.status(),
            &keys.cancel(),
        ],
    )
    .await?;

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

type Captures = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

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

fn replayed(key: &str, of: u64, now: u64) {
    static IGNORED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = IGNORED.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
    if n == 1 || n.is_multiple_of(1000) {
        tracing::warn!(%key, "ignored a command for frame {of} at frame {now} ({n} so far): a replay, or from the future");
    }
}

/// What came back for the frames.
#[derive(Default)]
struct Commands {
    screw: Option<(ControlScrew, Instant)>,
    head: Option<HeadCommand>,
    status: Option<Status>,
    cancelled: bool,
}

impl Commands {
    /// Takes a command that answers a frame up to `frame` and no older than
    /// the one held: a replayed command is ignored, so it can neither move
    /// the arm nor push aside the frame's own.
    fn take(&mut self, msg: vservo_bus::Incoming, keys: &TaskKeys, frame: u64) {
        let bad = |e: &dyn std::fmt::Display| vservo_bus::dropped(&msg.key, e);
        let fits = |f: u64, held: Option<u64>| f <= frame && held.is_none_or(|h| f >= h);
        if msg.key == keys.screw() {
            match msg.decode::<ControlScrew>() {
                // The codec's check has refused non-finite and absurd screws.
                Ok(s) if fits(s.frame, self.screw.as_ref().map(|(h, _)| h.frame)) => {
                    self.screw = Some((s, Instant::now()))
                }
                Ok(s) => replayed(&msg.key, s.frame, frame),
                Err(e) => bad(&e),
            }
        } else if msg.key == keys.head() {
            match msg.decode::<HeadCommand>() {
                Ok(h) if fits(h.frame, self.head.as_ref().map(|h| h.frame)) => self.head = Some(h),
                Ok(h) => replayed(&msg.key, h.frame, frame),
                Err(e) => bad(&e),
            }
        } else if msg.key == keys.status() {
            match msg.decode::<Status>() {
                Ok(s) if fits(s.frame, self.status.as_ref().map(|s| s.frame)) => {
                    self.status = Some(s)
                }
                Ok(s) => replayed(&msg.key, s.frame, frame),
                Err(e) => bad(&e),
            }
        } else if msg.ends_task(keys) {
            self.cancelled = true;
        }
    }

    fn finished(&self) -> bool {
        self.cancelled || self.status.as_ref().is_some_and(|s| s.state.is_final())
    }

    /// Lockstep: the screw, head and status of `frame` are all in.
    fn complete(&self, frame: u64) -> bool {
        self.screw.as_ref().is_some_and(|(s, _)| s.frame == frame)
            && self.head.as_ref().is_some_and(|h| h.frame == frame)
            && self.status.as_ref().is_some_and(|s| s.frame == frame)
    }
}

/// Freshness by content (realtime): a screw answers a frame of the last
/// `WATCHDOG` of sim time, and none later, so a replayed screw stops the arm
/// as surely as a missing one.
fn answers_recent_frame(screw_t: f64, now: f64) -> bool {
    const EPS: f64 = 1e-9;
    screw_t <= now + EPS && now - screw_t <= WATCHDOG.as_secs_f64() + EPS
}

/// What held the arm back over a frame, in words; None when nothing did.
fn held_back(report: &vservo_sim::MotionReport) -> Option<String> {
    if !report.saturated() {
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
        let before = sim.world.q;
        let report = sim
            .world
            .step(if arm_stopped { &Screw::ZERO } else { &screw });
        saturation = held_back(&report);
        speed = before
            .iter()
            .zip(&sim.world.q)
            .map(|(a, b)| (b - a).abs() / FRAME_DT_S)
            .fold(0.0, f64::max);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_replayed_or_future_command_is_ignored_and_the_frame_s_own_stands() {
        let keys = TaskKeys::new("t1");
        let screw = |frame: u64, v: f64| vservo_bus::Incoming {
            key: keys.screw().into(),
            payload: codec::encode(&ControlScrew {
                frame,
                t: frame as f64 * FRAME_DT_S,
                e_screw: Twist {
                    omega: [0.0; 3],
                    v: [v, 0.0, 0.0],
                },
                error_m: None,
                error_rad: None,
                converged: false,
                stale: false,
            })
            .into(),
        };
        let mut c = Commands::default();
        c.take(screw(5, 0.01), &keys, 5);
        c.take(screw(3, 0.9), &keys, 5);
        c.take(screw(6, 0.9), &keys, 5);
        let (held, _) = c.screw.as_ref().unwrap();
        assert_eq!((held.frame, held.e_screw.v[0]), (5, 0.01));
        // Realtime: the previous frame's answer, arriving late, still counts.
        c.take(screw(6, 0.02), &keys, 7);
        assert_eq!(c.screw.as_ref().unwrap().0.frame, 6);
    }

    #[test]
    fn a_replayed_or_future_screw_is_not_fresh() {
        let now = 2.0;
        assert!(answers_recent_frame(now, now));
        assert!(answers_recent_frame(now - 2.0 * FRAME_DT_S, now));
        assert!(
            !answers_recent_frame(now - 3.0 * FRAME_DT_S, now),
            "a replay"
        );
        assert!(
            !answers_recent_frame(now + FRAME_DT_S, now),
            "from the future"
        );
    }
}
