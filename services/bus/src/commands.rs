//! The robot's side of a task: the commands that answer its frames (the
//! screw, the head, the status), taken in frame order so that a replay can
//! neither move the arm nor push aside the frame's own. The sim and the
//! robot service over ROS 2 both hold to it.

use std::time::{Duration, Instant};

use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::{ControlScrew, HeadCommand, Status};

/// The capture queryable of a task, answered by its robot.
pub type Captures =
    zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

/// The robot role's opening of a task: its capture queryable first (a
/// service may ask as soon as all are ready), then the inbox of what
/// answers its frames, after which `service` reports ready.
pub async fn open(
    session: &zenoh::Session,
    keys: &TaskKeys,
    service: vservo_schemas::messages::Service,
) -> anyhow::Result<(Captures, crate::Inbox)> {
    let captures = session
        .declare_queryable(keys.capture().as_str())
        .await
        .map_err(|e| anyhow::anyhow!("declaring {}: {e}", keys.capture()))?;
    let inbox = crate::Inbox::listen(
        session,
        keys,
        service,
        &[
            &keys.init(),
            &keys.head(),
            &keys.screw(),
            &keys.status(),
            &keys.cancel(),
        ],
    )
    .await?;
    Ok((captures, inbox))
}

/// The arm stops when no fresh screw arrived within this time (realtime).
pub const WATCHDOG: Duration = Duration::from_millis(100);

fn replayed(key: &str, of: u64, now: u64) {
    static IGNORED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = IGNORED.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
    if n == 1 || n.is_multiple_of(1000) {
        tracing::warn!(%key, "ignored a command for frame {of} at frame {now} ({n} so far): a replay, or from the future");
    }
}

/// What came back for the frames.
#[derive(Default)]
pub struct Commands {
    pub screw: Option<(ControlScrew, Instant)>,
    pub head: Option<HeadCommand>,
    pub status: Option<Status>,
    pub cancelled: bool,
}

impl Commands {
    /// Takes a command that answers a frame up to `frame` and no older than
    /// the one held: a replayed command is ignored, so it can neither move
    /// the arm nor push aside the frame's own.
    pub fn take(&mut self, msg: crate::Incoming, keys: &TaskKeys, frame: u64) {
        let bad = |e: &dyn std::fmt::Display| crate::dropped(&msg.key, e);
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

    pub fn finished(&self) -> bool {
        self.cancelled || self.status.as_ref().is_some_and(|s| s.state.is_final())
    }

    /// Lockstep: the screw, head and status of `frame` are all in.
    pub fn complete(&self, frame: u64) -> bool {
        self.screw.as_ref().is_some_and(|(s, _)| s.frame == frame)
            && self.head.as_ref().is_some_and(|h| h.frame == frame)
            && self.status.as_ref().is_some_and(|s| s.frame == frame)
    }
}

/// Freshness by content (realtime): a screw answers a frame of the last
/// `WATCHDOG` of sim time, and none later, so a replayed screw stops the arm
/// as surely as a missing one.
pub fn answers_recent_frame(screw_t: f64, now: f64) -> bool {
    const EPS: f64 = 1e-9;
    screw_t <= now + EPS && now - screw_t <= WATCHDOG.as_secs_f64() + EPS
}

#[cfg(test)]
mod tests {
    use super::*;
    use vservo_model::FRAME_DT_S;
    use vservo_schemas::codec;
    use vservo_schemas::messages::Twist;

    #[test]
    fn a_replayed_or_future_command_is_ignored_and_the_frame_s_own_stands() {
        let keys = TaskKeys::new("t1");
        let screw = |frame: u64, v: f64| crate::Incoming {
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
                searching: false,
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
