//! `vservo bench`: one hot path timed on this machine, each in its own file.

use anyhow::Result;

#[derive(clap::Subcommand)]
pub(crate) enum BenchCommand {
    /// LED detection on the table1 stereo pair (seed 1, t = 0), full frame and
    /// in the LEDs' region of interest.
    Detect(crate::bench_detect::DetectArgs),
    /// One hybrid filter update (6 LEDs in both cameras plus the kinematic
    /// pose) per frame of a moving table1 stream; only the update is timed.
    Fusion(crate::bench_fusion::FusionArgs),
    /// Stereo image pair published to control screw received, over Zenoh on
    /// TCP loopback (frames of lockstep table1 tasks), and a bare Zenoh
    /// ping-pong of the same payloads in the same run.
    Loop(crate::bench_loop::LoopArgs),
    /// The recorder's write path: one frame (a rendered stereo pair and the
    /// frame's JSON messages) into a zstd-chunked MCAP file, per iteration.
    Record(crate::bench_record::RecordArgs),
    /// Every decoder a peer or file reaches (the codec's messages, images,
    /// scenarios, the MCAP reader), fed mutated copies of a real recording's
    /// messages; exits non-zero if any input made one panic.
    Fuzz(crate::bench_fuzz::FuzzArgs),
    /// Whole lockstep tasks: each as a `vservo run` process of its own (sim
    /// time over wall time), then in this process with each stage's time.
    Trial(crate::bench_trial::TrialArgs),
    /// Many short tasks through the HTTP API of a `vservo up` of its own,
    /// its resident memory and open file descriptors sampled as they go.
    Soak(crate::bench_soak::SoakArgs),
}

impl BenchCommand {
    pub(crate) fn run(self) -> Result<()> {
        match self {
            BenchCommand::Detect(a) => crate::bench_detect::command(a),
            BenchCommand::Fusion(a) => crate::bench_fusion::command(a),
            BenchCommand::Loop(a) => crate::bench_loop::command(a),
            BenchCommand::Record(a) => crate::bench_record::command(a),
            BenchCommand::Fuzz(a) => crate::bench_fuzz::command(a),
            BenchCommand::Trial(a) => crate::bench_trial::command(a),
            BenchCommand::Soak(a) => crate::bench_soak::command(a),
        }
    }
}
