//! The recorder service: a recording per task announced, finished by its
//! result, its silence, or a stop that `Recorders` signals.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use anyhow::{Context, Result};
use vservo_bus::zenoh::Session;
use vservo_schemas::codec;
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::{Recorded, TaskSpec};

use crate::*;

/// A task that sends nothing for this long has died; its file is finished.
pub const IDLE: Duration = Duration::from_secs(60);

/// After the result, samples still arriving within this are kept.
const DRAIN: Duration = Duration::from_millis(200);

/// What a recorder's queue holds before it drops: a compressor seconds behind
/// a realtime task.
const QUEUE_BYTES: usize = 1 << 30;

/// The recordings of one process's recorder services: how many are open,
/// and the signal that finishes them all (SIGINT, SIGTERM). Clones share it.
#[derive(Clone, Default)]
pub struct Recorders(Arc<Shared>);

#[derive(Default)]
struct Shared {
    stopping: AtomicBool,
    open: AtomicUsize,
}

impl Recorders {
    /// Serves the recorder, writing into `dir`, its recordings counted here.
    pub async fn serve(
        &self,
        session: Session,
        dir: PathBuf,
        placement: vservo_bus::Placement,
    ) -> Result<()> {
        let recorders = self.clone();
        vservo_bus::serve(session, NAME, placement, move |s, spec| {
            run_task(s, spec, dir.clone(), recorders.clone())
        })
        .await
    }

    /// Finishes every open recording (summary and index written) and waits
    /// up to `timeout` for them; returns how many were still open.
    pub fn finish_all(&self, timeout: Duration) -> usize {
        self.0.stopping.store(true, Ordering::SeqCst);
        let deadline = std::time::Instant::now() + timeout;
        while self.open() > 0 && std::time::Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        self.open()
    }

    /// Recordings still open.
    pub fn open(&self) -> usize {
        self.0.open.load(Ordering::SeqCst)
    }
}

async fn run_task(
    session: Session,
    spec: TaskSpec,
    dir: PathBuf,
    recorders: Recorders,
) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    let path = path_of(&spec, &dir);
    let (tx, rx) = std::sync::mpsc::channel::<Sample>();
    let budget = vservo_bus::Budget::new("the recorder's queue", QUEUE_BYTES);
    let door = budget.clone();
    let _all = session
        .declare_subscriber(keys.all().as_str())
        .callback(move |sample| {
            let cost = vservo_bus::Budget::cost(sample.key_expr().as_str(), sample.payload().len());
            if door.admit(cost) {
                let _ = tx.send(Sample::received(&sample));
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {}: {e}", keys.all()))?;
    let result_key = keys.result();
    let writing = {
        let (spec, path) = (spec.clone(), path.clone());
        // Compression and file writes stay off the async runtime.
        let task_key = keys.task();
        tokio::task::spawn_blocking(move || -> Result<Recorded> {
            let mut rec = Guarded {
                rec: Recording::create(&path, &spec)?,
                broken: None,
            };
            let shared = &recorders.0;
            shared.open.fetch_add(1, Ordering::SeqCst);
            let _open = Defer(|| {
                shared.open.fetch_sub(1, Ordering::SeqCst);
            });
            // The announcement that started the recorder comes first.
            rec.write(&Sample {
                key: task_key.into(),
                schema: Some(<TaskSpec as vservo_schemas::codec::Message>::SCHEMA.into()),
                payload: codec::encode(&spec).into(),
                log_time: now_ns(),
            });
            let mut idle = Duration::ZERO;
            let tick = Duration::from_millis(100);
            loop {
                match rx.recv_timeout(tick) {
                    Ok(s) => {
                        budget.release(s.cost());
                        idle = Duration::ZERO;
                        rec.write(&s);
                        // Only a real result ends the file: a peer's garbage
                        // on the key must not cut the task's recording short.
                        if s.key == result_key
                            && codec::decode::<vservo_schemas::messages::TaskResult>(&s.payload)
                                .is_ok()
                        {
                            // A sample published before the result can reach
                            // this subscriber after it: take the stragglers.
                            let until = std::time::Instant::now() + 10 * DRAIN;
                            while let Ok(s) = rx.recv_timeout(DRAIN) {
                                budget.release(s.cost());
                                rec.write(&s);
                                if std::time::Instant::now() > until {
                                    break;
                                }
                            }
                            break;
                        }
                    }
                    Err(_) if shared.stopping.load(Ordering::SeqCst) => {
                        tracing::warn!(task = %spec.id, "stopping: closing the recording");
                        break;
                    }
                    Err(_) => {
                        idle += tick;
                        if idle >= IDLE {
                            tracing::warn!(task = %spec.id, "nothing for {IDLE:?}: closing the recording");
                            break;
                        }
                    }
                }
            }
            if budget.dropped() > 0 {
                tracing::warn!(task = %spec.id, dropped = budget.dropped(), "the recording misses messages its queue could not hold");
            }
            Ok(rec.finish())
        })
    };
    vservo_bus::ready(&session, &keys, NAME).await?;
    let recorded = writing.await.context("the recorder's writer panicked")??;
    tracing::info!(task = %spec.id, path = %recorded.path, messages = recorded.messages, "recorded");
    vservo_bus::put(&session, &keys.recorded(), &recorded).await
}

/// Runs its closure when dropped, however the scope ends.
pub(crate) struct Defer<F: FnMut()>(F);

impl<F: FnMut()> Drop for Defer<F> {
    fn drop(&mut self) {
        (self.0)();
    }
}
