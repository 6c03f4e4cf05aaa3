//! The control service: per frame, the estimate and the object into the tool
//! screw for the arm and the gaze for the head. With no fresh estimate it
//! sends a zero screw marked stale.

use anyhow::{Context, Result};
use nalgebra::Point3;
use vservo_bus::zenoh::Session;
use vservo_bus::{Inbox, dropped, put};
use vservo_model::{FRAME_DT_S, Gaze, RobotModel};
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::*;

use crate::{Clearing, Dodging, Searching, Settling, gaze_point, gaze_step, scaled_grasp, servo};

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Control;
/// An estimate this many frames behind the images, or this many frames
/// without any measurement behind it, is stale.
const STALE_FRAMES: u64 = 3;

pub async fn serve(session: Session, placement: vservo_bus::Placement) -> Result<()> {
    vservo_bus::serve(session, NAME, placement, run_task).await
}

async fn run_task(session: Session, spec: TaskSpec) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    let config = spec.control;
    let e_h_g = RobotModel::of_task(&spec)
        .context("the task's calibration")?
        .e_h_g;
    let mut inbox = Inbox::listen(
        &session,
        &keys,
        NAME,
        &[
            &keys.estimate(),
            &keys.object(),
            &keys.status(),
            &keys.cancel(),
        ],
    )
    .await?;

    let mut settling = Settling::default();
    let mut clearing = Clearing::default();
    let mut searching = Searching::default();
    let mut dodging = Dodging::default();
    // EOL never looks for the gripper.
    let sees_gripper = spec.controller != Controller::Eol;
    let (mut estimate, mut object): (Option<Estimate>, Option<ObjectObservation>) = (None, None);
    let mut done_through = None;
    let mut unmeasured = 0;
    loop {
        let Some(msg) = inbox.next_of_task(&keys).await else {
            return Ok(());
        };
        if msg.key == keys.estimate() {
            match msg.decode::<Estimate>() {
                // The codec's check has refused a K1 at or below 0.
                Ok(e) if e.w_h_e.isometry().is_some() => estimate = Some(e),
                Ok(_) => dropped(&msg.key, &"an estimate with a degenerate pose"),
                Err(e) => dropped(&msg.key, &e),
            }
        } else if msg.key == keys.object() {
            match msg.decode::<ObjectObservation>() {
                Ok(o) => object = Some(o),
                Err(e) => dropped(&msg.key, &e),
            }
        }
        let Some(obs) = &object else { continue };
        let frame = obs.frame;
        if done_through.is_some_and(|d| d >= frame) {
            continue;
        }
        let current = estimate.as_ref().filter(|e| e.frame == frame);
        let stale = estimate
            .as_ref()
            .is_none_or(|e| e.frame.saturating_add(STALE_FRAMES) < frame);
        // Lockstep: wait for this frame's estimate; realtime: go on without it.
        if current.is_none() && !(spec.clock == Clock::Realtime && stale) {
            continue;
        }
        if let Some(e) = current {
            unmeasured = if e.gating == Gating::None {
                unmeasured + 1
            } else {
                0
            };
        }
        // A filter running on its motion model alone drifts: stop the arm.
        let current = current.filter(|_| unmeasured <= STALE_FRAMES);
        let gaze_now = obs.gaze;
        let timer = vservo_bus::stage::Timer::start(vservo_bus::stage::Stage::Control);
        let (screw, head) = match (current, obs.w_h_o.and_then(|p| p.isometry())) {
            (Some(e), Some(w_h_o)) => {
                let w_h_e = e.w_h_e.isometry().expect("checked");
                let k1 = e.k1.unwrap_or(1.0);
                let c = servo(&config, &w_h_e, &e_h_g, k1, &w_h_o);
                let converged = settling.update(&config, &c);
                let grasp = w_h_e * scaled_grasp(&e_h_g, k1) * Point3::origin();
                let look = gaze_point(
                    &config,
                    &(w_h_o * Point3::origin()),
                    Some(&grasp),
                    c.error_m,
                );
                let blind =
                    sees_gripper && c.error_m < config.gaze_switch_m && e.gating != Gating::Stereo;
                let offset = dodging.step(&config, blind);
                let target = Gaze::looking_at(&look);
                let target = [target.pan + offset[0], target.tilt + offset[1]];
                let s = c.e_screw;
                (
                    ControlScrew {
                        frame,
                        t: obs.t,
                        e_screw: Twist {
                            omega: s.omega,
                            v: s.v,
                        },
                        error_m: Some(c.error_m),
                        error_rad: Some(c.error_rad),
                        converged,
                        stale: false,
                    },
                    gaze_step(&config, gaze_now, target, FRAME_DT_S),
                )
            }
            // No target yet: the gripper may be hiding a marker, so it
            // rises clear of the target on its estimate, for a while, and
            // the head turns back to the workspace (the initialisation may
            // have turned it to a gripper far from the target).
            (Some(e), None) => {
                let w_h_e = e.w_h_e.isometry().expect("checked");
                let lift = clearing.step(&config);
                (
                    ControlScrew {
                        frame,
                        t: obs.t,
                        e_screw: Twist {
                            omega: [0.0; 3],
                            v: (w_h_e.rotation.inverse() * lift).into(),
                        },
                        error_m: None,
                        error_rad: None,
                        converged: false,
                        stale: false,
                    },
                    {
                        let home = Gaze::looking_at(&Point3::from(config.home_w_m));
                        let look = searching.step(&config);
                        let target = [home.pan + look[0], home.tilt + look[1]];
                        gaze_step(&config, gaze_now, target, FRAME_DT_S)
                    },
                )
            }
            (None, _) => (
                ControlScrew {
                    frame,
                    t: obs.t,
                    e_screw: Twist::default(),
                    error_m: None,
                    error_rad: None,
                    converged: false,
                    stale: true,
                },
                gaze_now,
            ),
        };
        drop(timer);
        put(&session, &keys.head(), &HeadCommand { frame, gaze: head }).await?;
        put(&session, &keys.screw(), &screw).await?;
        done_through = Some(frame);
    }
}
