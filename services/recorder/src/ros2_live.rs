//! `vservo up --ros2`: every task's messages, live, as ROS 2 topics on
//! rmw_zenoh's keys, with its liveliness tokens, so that `ros2 topic list`
//! and `ros2 topic echo` (rmw_zenoh_cpp, through a Zenoh router) see them
//! under `/vservo/<task>/...`.

use std::collections::{BTreeMap, HashMap};

use anyhow::{Context, Result};
use vservo_bus::ros2::{Node, RawPublisher};
use vservo_bus::zenoh::Session;

use crate::ros2::{Names, Ros2Layout};
use crate::{SchemaDef, Sink};

/// rmw_zenoh's keys as a sink: a publisher and a token per topic.
pub struct RmwSink {
    node: Node,
    /// By channel id; a task's go with its result.
    endpoints: HashMap<u32, RawPublisher>,
    next: u32,
}

impl RmwSink {
    /// The node `/vservo/bridge` in `domain`, announced at once.
    pub fn new(session: Session, domain: u32) -> Result<RmwSink> {
        Ok(RmwSink {
            node: Node::new(&session, domain, "/vservo", "bridge")?,
            endpoints: HashMap::new(),
            next: 0,
        })
    }
}

impl Sink for RmwSink {
    fn channel(
        &mut self,
        topic: &str,
        schema: Option<SchemaDef>,
        _message_encoding: &str,
        _metadata: &BTreeMap<String, String>,
    ) -> Result<u32> {
        let ty = schema.context("a ROS 2 topic without its type")?.name;
        self.next = self.next.checked_add(1).context("too many ROS 2 topics")?;
        // Keep-all: a slow reader slows the bridge, whose queue in front
        // (`serve`) bounds what waits.
        let publisher = self.node.raw_publisher(topic, ty)?;
        self.endpoints.insert(self.next, publisher);
        Ok(self.next)
    }

    fn log(
        &mut self,
        channel: u32,
        _sequence: u32,
        payload: &[u8],
        _log_time: u64,
        _publish_time: u64,
    ) -> Result<()> {
        match self.endpoints.get_mut(&channel) {
            Some(p) => p.put_blocking(payload.to_vec()),
            None => Ok(()),
        }
    }

    fn close(&mut self, channel: u32) {
        self.endpoints.remove(&channel);
    }
}

/// Starts the bridge: every task under `vservo/**` republished in ROS 2's
/// form in `domain`. It runs as long as the session.
pub async fn serve(session: Session, domain: u32) -> Result<()> {
    let mut layout = Ros2Layout::new(RmwSink::new(session.clone(), domain)?, Names::PerTask);
    crate::live::pump(&session, "the ROS 2 bridge's queue", move |s| {
        if let Err(e) = layout.write(&s.key, &s.payload) {
            tracing::warn!(key = %s.key, "not published to ROS 2: {e:#}");
        }
    })
    .await
}
