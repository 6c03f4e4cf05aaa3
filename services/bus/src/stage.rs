//! Where a process's time goes: each service times its own work per frame
//! (rendering, detection, fusion, control, recording) into process-wide
//! totals, which `vservo bench trial` reads beside the wall time. An atomic
//! add per stage and frame; nothing is allocated.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use serde::Serialize;

/// A stage of the pipeline whose time is counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Render,
    Detect,
    Fuse,
    Control,
    Record,
}

impl Stage {
    pub const ALL: [Stage; 5] = [
        Stage::Render,
        Stage::Detect,
        Stage::Fuse,
        Stage::Control,
        Stage::Record,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Render => "render",
            Stage::Detect => "detect",
            Stage::Fuse => "fuse",
            Stage::Control => "control",
            Stage::Record => "record",
        }
    }
}

static NANOS: [AtomicU64; 5] = [const { AtomicU64::new(0) }; 5];
static CALLS: [AtomicU64; 5] = [const { AtomicU64::new(0) }; 5];

/// Counts the time until it is dropped against its stage.
pub struct Timer {
    stage: Stage,
    start: Instant,
}

impl Timer {
    pub fn start(stage: Stage) -> Self {
        Self {
            stage,
            start: Instant::now(),
        }
    }
}

impl Drop for Timer {
    fn drop(&mut self) {
        let k = self.stage as usize;
        NANOS[k].fetch_add(self.start.elapsed().as_nanos() as u64, Ordering::Relaxed);
        CALLS[k].fetch_add(1, Ordering::Relaxed);
    }
}

/// One stage's totals since the process started.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct StageTotal {
    pub stage: &'static str,
    pub seconds: f64,
    pub calls: u64,
}

/// Every stage's totals so far; the difference of two snapshots is what
/// happened between them.
pub fn totals() -> [StageTotal; 5] {
    Stage::ALL.map(|s| StageTotal {
        stage: s.name(),
        seconds: NANOS[s as usize].load(Ordering::Relaxed) as f64 * 1e-9,
        calls: CALLS[s as usize].load(Ordering::Relaxed),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_timer_adds_its_time_and_a_call_to_its_stage() {
        let before = totals();
        {
            let _t = Timer::start(Stage::Control);
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let after = totals();
        let k = Stage::Control as usize;
        assert_eq!(after[k].calls - before[k].calls, 1);
        assert!(after[k].seconds - before[k].seconds >= 0.005);
    }
}
