//! `vservo robot`: the sim as a ROS 2 robot. One world (`--scenario`,
//! `--seed`) on the robot's topics in rmw_zenoh's form, none of vservo's
//! keys; `vservo up --robot ros2` drives it as it would a real robot.

use anyhow::{Context, Result};
use vservo_schemas::Scenario;
use vservo_schemas::messages::Clock;
use vservo_schemas::ros2::robot::RobotTopics;

#[derive(clap::Args)]
pub(crate) struct RobotArgs {
    /// A preset (table1, occlusion) or a scenario .json file: the world.
    #[arg(long, default_value = "table1")]
    scenario: String,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// lockstep: a step each time the twist stamped with the current frame
    /// comes; realtime: a step every 40 ms on the freshest twist.
    #[arg(long, value_enum, default_value_t = Clock::Lockstep)]
    clock: Clock,
    /// The ROS 2 domain (ROS_DOMAIN_ID).
    #[arg(long, env = "ROS_DOMAIN_ID", default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=232))]
    ros_domain: u32,
    /// The namespace of the robot's topics.
    #[arg(long, default_value = "/robot")]
    namespace: String,
    /// Zenoh; default --connect tcp/127.0.0.1:7447, where `vservo up` listens.
    #[command(flatten)]
    zenoh: vservo_bus::ZenohArgs,
}

pub(crate) fn command(a: RobotArgs) -> Result<()> {
    let topics = RobotTopics::new(&a.namespace).map_err(|e| anyhow::anyhow!("--namespace: {e}"))?;
    let scenario = Scenario::load(&a.scenario)?;
    let mut zenoh = a.zenoh;
    if zenoh.listen.is_empty() && zenoh.connect.is_empty() && zenoh.zenoh_config.is_none() {
        zenoh.connect.push("tcp/127.0.0.1:7447".into());
    }
    let config = zenoh.config()?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let session = vservo_bus::open(config).await?;
        eprintln!(
            "vservo robot: the sim ({}, seed {}, {}) on ROS 2 topics {}/... in domain {}; Ctrl-C stops",
            a.scenario,
            a.seed,
            format!("{:?}", a.clock).to_lowercase(),
            topics.namespace(),
            a.ros_domain
        );
        tokio::select! {
            r = vservo_sim_service::ros2::serve(session, &scenario, a.seed, a.clock, a.ros_domain, &topics) => r,
            r = crate::up::shutdown() => r,
        }
    })
}
