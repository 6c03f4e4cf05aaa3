//! The task supervisor: starts a task (announces it until every service is
//! ready), measures it each frame with the paper's e_T and e_θ (eqs. 17 and
//! 18) from stereo reconstructions averaged over ten frames and from the
//! ground truth, and ends it: converged, timed out, failed or cancelled.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use nalgebra::Point3;
use vservo_bus::zenoh::Session;
use vservo_bus::{Inbox, dropped, put};
use vservo_model::RobotModel;
use vservo_schemas::CameraSide;
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::*;

pub mod checks;
mod task;
pub use checks::{Checks, Progress, Stall};
pub use task::{Step, Supervisor, statuses_of};

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Supervisor;
/// The services every task needs, in pipeline order.
pub const TASK_SERVICES: [Service; 5] = [
    Service::Sim,
    Service::Vision,
    Service::Fusion,
    Service::Control,
    Service::Supervisor,
];
/// Reconstructions averaged for e_T and e_θ, as in the paper.
pub const AVERAGED_FRAMES: usize = 10;
/// The LEDs both cameras triangulate must fit the scaled LED model within
/// this RMS (m); a wrong association or a merge with clutter does not.
pub const SHAPE_TOLERANCE_M: f64 = 0.008;
/// The LEDs both cameras triangulate must fix the grasp line's direction:
/// a millimetre of error at each turns it by about 1 mm / lever, and
/// below this lever (m) by more than `CONFIRM_RAD` allows. Every set of
/// three or four LEDs that lies nearly on a line (G2, G5, G6 at 4 mm; G1,
/// G3, G4 at 8 mm, up to G2, G3, G4 at 17 mm) is below it, every other
/// set above 27 mm. A campaign scene's ECL converged 7.2 mm and 0.17 rad
/// off on G1, G3 and G4 through a baseline 1.47 times too long, the
/// cameras measuring 0.8 mm and 0.02 rad.
pub const MIN_LEVER_M: f64 = 0.02;
/// A lockstep task that makes no progress for this long has failed.
pub const STALL: Duration = Duration::from_secs(5);
/// Incomplete frames the live supervisor holds: 10 s at 25 Hz.
pub(crate) const PENDING_FRAMES: usize = 250;
/// A task whose estimate has had no measurement for this many frames (2 s)
/// has lost the gripper.
pub const LOST_FRAMES: u64 = 50;
/// A converged claim that the task's own checks doubt for this many frames
/// (2 s) fails the task, naming the doubt.
pub const DOUBT_FRAMES: u32 = 50;
/// A converged claim that the cameras cannot measure (a camera blind, the
/// LEDs hidden) fails the task after this many frames (5 s): long enough
/// for an occlusion to pass.
pub const UNCONFIRMED_FRAMES: u32 = 125;
/// The estimate agrees with the cameras when its G3 and G5 lie this close
/// to the measured ones (m); one camera's LEDs then carry that agreement
/// for `AGREED_FRAMES` (10 s), as the paper's hybrid filter does through an
/// occlusion, provided the filter had settled in stereo first (without,
/// K1 frozen early let 12 mm pass: a campaign scene blind from 0.9 s).
/// Their line must also agree within `AGREE_RAD`, since e_θ rests on it:
/// two points 4 mm off each could turn it by a tenth of a radian.
pub const AGREE_M: f64 = 0.004;
pub const AGREE_RAD: f64 = 0.02;
pub const AGREED_FRAMES: u64 = 250;
/// The fewest LEDs with which one camera carries an agreement on. Three fix
/// a pose only up to P3P's ambiguity, and its depth loosely: seed 271828's
/// s0115, carried on the left camera's three for 3.8 s after agreeing in
/// stereo 1.9 mm off, converged 5.04 mm and 0.045 rad truly off.
pub const CARRY_LEDS: usize = 4;
pub use vservo_schemas::messages::VIEW_GAZE_RAD;
/// A task that has not found its target in this many frames (16 s), the
/// gripper having risen clear of it and the head having searched round
/// home, fails naming what is missing.
pub const TARGETLESS_FRAMES: u32 = 400;
/// How long the supervisor waits, after a service's token went, for a Fault
/// naming the cause before it fails the task itself.
pub const SERVICE_GONE_GRACE: Duration = Duration::from_secs(1);
/// How long a follower waits for a result after the supervisor's token went.
pub const GONE_GRACE: Duration = Duration::from_millis(500);
/// A realtime task fails when the estimates fall this many frames behind.
pub const REALTIME_LAG_FRAMES: u64 = 12;

/// Eq. 17: e_T = |½(Ĝ3 + Ĝ5) − Â|.
pub fn e_t(g3: &Point3<f64>, g5: &Point3<f64>, a: &Point3<f64>) -> f64 {
    (nalgebra::center(g3, g5) - a).norm()
}

/// Eq. 18: e_θ, the angle between the lines (Â, B̂) and (Ĝ3, Ĝ5).
pub fn e_theta(g3: &Point3<f64>, g5: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let (g, o) = (g5 - g3, b - a);
    (g.dot(&o) / (g.norm() * o.norm())).clamp(-1.0, 1.0).acos()
}

/// Whether estimated grasp LEDs (G3, G5) agree with measured ones: each
/// within `AGREE_M`, their line within `AGREE_RAD`.
pub fn agrees(estimated: &[Point3<f64>; 2], measured: &[Point3<f64>; 2]) -> bool {
    let off = [0, 1].map(|k| (estimated[k] - measured[k]).norm());
    let turned = (estimated[1] - estimated[0]).angle(&(measured[1] - measured[0]));
    off.iter().all(|d| *d < AGREE_M) && turned < AGREE_RAD
}

/// The four reconstructed points of one frame: G3, G5, A, B.
pub type Points = [Point3<f64>; 4];

/// e_T (m) and e_θ (rad) of points averaged over frames.
pub fn errors<'a>(frames: impl Iterator<Item = &'a Points>) -> Option<(f64, f64)> {
    let (mut sum, mut n) = ([nalgebra::Vector3::zeros(); 4], 0usize);
    for p in frames {
        for (s, x) in sum.iter_mut().zip(p) {
            *s += x.coords;
        }
        n += 1;
    }
    if n == 0 {
        return None;
    }
    let [g3, g5, a, b] = sum.map(|s| Point3::from(s / n as f64));
    Some((e_t(&g3, &g5, &a), e_theta(&g3, &g5, &a, &b)))
}

/// How well LEDs at `model` (in E) fix the direction of a line along
/// `line` when fitted: with an error ε at each, the line turns by about
/// ε / lever (m). The fit's rotation error has covariance ε² M⁻¹, M the
/// points' inertia about their centroid; the line turns with the part of it
/// across the line.
pub fn grasp_lever(model: &[Point3<f64>], line: &nalgebra::Vector3<f64>) -> f64 {
    let centroid = model
        .iter()
        .fold(nalgebra::Vector3::zeros(), |s, p| s + p.coords)
        / model.len().max(1) as f64;
    let inertia = model.iter().fold(nalgebra::Matrix3::zeros(), |m, p| {
        let q = p.coords - centroid;
        m + nalgebra::Matrix3::identity() * q.norm_squared() - q * q.transpose()
    });
    let Some(inverse) = inertia.try_inverse() else {
        return 0.0;
    };
    let d = line.normalize();
    let across = nalgebra::Matrix3::identity() - d * d.transpose();
    let spread = (across * inverse * across).trace();
    if spread > 0.0 {
        1.0 / spread.sqrt()
    } else {
        0.0
    }
}

/// Checks a task and announces it until every service it lists is ready.
pub async fn launch(session: &Session, spec: &TaskSpec, timeout: Duration) -> Result<()> {
    RobotModel::of_task(spec).context("the task's calibration")?;
    let keys = TaskKeys::new(&spec.id);
    let mut inbox = Inbox::subscribe(session, &[&keys.ready_all(), &keys.fault()]).await?;
    let mut waiting: HashSet<Service> = spec.services.iter().copied().collect();
    let deadline = Instant::now() + timeout;
    while !waiting.is_empty() {
        if Instant::now() > deadline {
            let mut missing: Vec<_> = waiting.into_iter().map(Service::name).collect();
            missing.sort();
            bail!(
                "services not ready within {timeout:?}: {} (are they running and connected?)",
                missing.join(", ")
            );
        }
        put(session, &keys.task(), spec).await?;
        let until = Instant::now() + Duration::from_millis(200);
        while let Some(msg) = inbox
            .next(until.saturating_duration_since(Instant::now()))
            .await
        {
            if msg.key == keys.fault() {
                if let Ok(f) = msg.decode::<Fault>() {
                    bail!("{} could not start the task: {}", f.service, f.message);
                }
            } else if let Ok(r) = msg.decode::<Ready>()
                && let Some(s) = Service::from_name(&r.service)
            {
                waiting.remove(&s);
                // Start at once, not at the end of the announcement's window.
                if waiting.is_empty() {
                    break;
                }
            }
        }
    }
    put(
        session,
        &keys.start(),
        &Start {
            services: spec.services.clone(),
        },
    )
    .await
}

pub async fn serve(session: Session, placement: vservo_bus::Placement) -> Result<()> {
    vservo_bus::serve(session, NAME, placement, run_task).await
}

/// Runs a task from outside the pipeline: launches it, hands every status to
/// `on_status` and returns the result.
pub async fn follow(
    session: &Session,
    spec: &TaskSpec,
    mut on_status: impl FnMut(&Status),
) -> Result<TaskResult> {
    let keys = TaskKeys::new(&spec.id);
    // The supervisor's token goes when its process does: then no result
    // will come, and the task must not hold its caller forever.
    let mut inbox = Inbox::subscribe_watching(
        session,
        &[&keys.status(), &keys.result()],
        &keys.alive(NAME),
    )
    .await?;
    launch(session, spec, Duration::from_secs(20)).await?;
    loop {
        let msg = inbox.recv().await.context("the Zenoh session closed")?;
        if keys.alive_service(&msg.key).is_some() {
            // The token's removal may overtake the result it follows
            // (declarations travel ahead of data): wait for that first.
            let until = Instant::now() + GONE_GRACE;
            while let Some(msg) = inbox
                .next(until.saturating_duration_since(Instant::now()))
                .await
            {
                if msg.key == keys.result() {
                    if let Ok(r) = msg.decode::<TaskResult>() {
                        return Ok(r);
                    }
                } else if let Ok(s) = msg.decode::<Status>() {
                    on_status(&s);
                }
            }
            // The rest of the pipeline still runs the task: stop it.
            let _ = cancel(session, &spec.id, "follow").await;
            bail!(
                "the {NAME} service stopped during the task, or the link to it went down (its liveliness token went away); the task was cancelled"
            );
        }
        if msg.key == keys.status() {
            match msg.decode::<Status>() {
                Ok(s) => on_status(&s),
                Err(e) => dropped(&msg.key, &e),
            }
        } else {
            match msg.decode::<TaskResult>() {
                Ok(r) => return Ok(r),
                Err(e) => dropped(&msg.key, &e),
            }
        }
    }
}

/// Asks every service of a task to stop; the supervisor ends it `cancelled`.
pub async fn cancel(session: &Session, id: &str, by: &str) -> Result<()> {
    put(
        session,
        &TaskKeys::new(id).cancel(),
        &Ready { service: by.into() },
    )
    .await
}

async fn run_task(session: Session, spec: TaskSpec) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    let mut inbox = Inbox::listen_watching(
        &session,
        &keys,
        NAME,
        &[
            &keys.truth(),
            &keys.estimate(),
            &keys.object(),
            &keys.screw(),
            &keys.leds(CameraSide::Left),
            &keys.leds(CameraSide::Right),
            &keys.init(),
            &keys.fault(),
            &keys.cancel(),
        ],
        &keys.alive_all(),
    )
    .await?;
    let mut sup = Supervisor::new(spec, Instant::now())?;
    let end = loop {
        let msg = inbox.next(Duration::from_millis(250)).await;
        match sup.on(msg.as_ref(), Instant::now()) {
            Step::Wait => {}
            Step::Status(status) => put(&session, &keys.status(), &status).await?,
            Step::End(status) => break status,
        }
    };
    put(&session, &keys.status(), &end).await?;
    put(&session, &keys.result(), &sup.result(&end)).await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq17_and_eq18() {
        let (g3, g5) = (Point3::new(0.0, -0.03, 0.0), Point3::new(0.0, 0.03, 0.0));
        let (a, b) = (
            Point3::new(0.0, 0.0, 0.004),
            Point3::new(0.0, 0.06, 0.004 + 0.06 * 0.1f64.tan()),
        );
        assert!((e_t(&g3, &g5, &a) - 0.004).abs() < 1e-15);
        assert!((e_theta(&g3, &g5, &a, &b) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn leds_nearly_on_a_line_cannot_fix_the_grasp_line() {
        let e_g = vservo_model::Gripper::default().e_g();
        let line = e_g[4] - e_g[2];
        let lever =
            |set: &[usize]| grasp_lever(&set.iter().map(|&i| e_g[i]).collect::<Vec<_>>(), &line);
        assert!(
            lever(&[0, 1, 2, 3, 4, 5]) > 0.06,
            "{}",
            lever(&[0, 1, 2, 3, 4, 5])
        );
        // G1, G3 and G4: the forefinger and the post, 1 cm off one line.
        assert!(
            (0.006..0.01).contains(&lever(&[0, 2, 3])),
            "{}",
            lever(&[0, 2, 3])
        );
        assert!(lever(&[0, 2, 3]) < MIN_LEVER_M);
        assert!(lever(&[1, 2, 3]) < MIN_LEVER_M);
        assert!(lever(&[0, 1, 2]) > MIN_LEVER_M);
        assert!(lever(&[2, 3, 4]) > MIN_LEVER_M);
        // Every set of three or more is on one side of the threshold with room.
        for mask in 0u32..64 {
            let set: Vec<usize> = (0..6).filter(|i| mask & (1 << i) != 0).collect();
            if set.len() >= 3 {
                let l = lever(&set);
                assert!(!(0.018..0.026).contains(&l), "{set:?}: lever {l}");
            }
        }
        // A line through the points leaves nothing to fix the turn about it.
        let collinear = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(0.0, 0.0, 0.1),
            Point3::new(0.0, 0.0, 0.2),
        ];
        assert_eq!(grasp_lever(&collinear, &nalgebra::Vector3::y()), 0.0);
    }

    #[test]
    fn grasp_leds_agree_in_place_and_in_line() {
        let e_g = vservo_model::Gripper::default().e_g();
        let (g3, g5) = (e_g[2], e_g[4]);
        assert!(agrees(&[g3, g5], &[g3, g5]));
        // Each 3 mm off, within AGREE_M, but in opposite directions across
        // the line: it turns by more than e_θ may be wrong by.
        let across = (g5 - g3).cross(&nalgebra::Vector3::z()).normalize() * 0.003;
        let turned = [g3 + across, g5 - across];
        assert!((g5 - g3).angle(&(turned[1] - turned[0])) > AGREE_RAD);
        assert!(!agrees(&[g3, g5], &turned));
        // Both moved 3 mm the same way: in line, and each near enough.
        assert!(agrees(&[g3, g5], &[g3 + across, g5 + across]));
        assert!(!agrees(&[g3, g5], &[g3 + across * 2.0, g5 + across * 2.0]));
    }
}
