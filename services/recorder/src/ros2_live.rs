//! `vservo up --ros2`: every task's messages, live, as ROS 2 topics on
//! rmw_zenoh's keys, with its liveliness tokens, so that `ros2 topic list`
//! and `ros2 topic echo` (rmw_zenoh_cpp, through a Zenoh router) see them
//! under `/vservo/<task>/...`.

use std::collections::{BTreeMap, HashMap};

use anyhow::{Context, Result};
use sha2::{Digest, Sha256};
use vservo_bus::zenoh::Session;
use vservo_bus::zenoh::Wait;
use vservo_bus::zenoh::liveliness::LivelinessToken;
use vservo_bus::zenoh::pubsub::Publisher;
use vservo_schemas::ros2::rmw;

use crate::ros2::{Names, Ros2Layout};
use crate::{SchemaDef, Sink};

/// One ROS 2 publisher: its Zenoh publisher, token and gid.
struct Endpoint {
    publisher: Publisher<'static>,
    _token: LivelinessToken,
    gid: [u8; 16],
}

/// rmw_zenoh's keys as a sink: a publisher and a token per topic.
pub struct RmwSink {
    session: Session,
    node: rmw::Node,
    _node_token: LivelinessToken,
    /// By channel id; a task's go with its result.
    endpoints: HashMap<u32, Endpoint>,
    next: u32,
    attachment: Vec<u8>,
}

impl RmwSink {
    /// The node `/vservo/bridge` in `domain`, announced at once.
    pub fn new(session: Session, domain: u32) -> Result<RmwSink> {
        let node = rmw::Node {
            domain,
            zid: session.zid().to_string(),
            id: 0,
            namespace: "/vservo".into(),
            name: "bridge".into(),
        };
        let token = session
            .liveliness()
            .declare_token(node.token())
            .wait()
            .map_err(|e| anyhow::anyhow!("announcing the ROS 2 node: {e}"))?;
        Ok(RmwSink {
            session,
            node,
            _node_token: token,
            endpoints: HashMap::new(),
            next: 0,
            attachment: Vec::new(),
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
        let (id, entity) = (self.next, u64::from(self.next));
        let key = rmw::data_key(self.node.domain, topic, ty);
        let publisher = self
            .session
            .declare_publisher(key.clone())
            // Keep-all (`rmw::QOS`): a slow reader slows the bridge, whose
            // queue in front (`serve`) bounds what waits.
            .congestion_control(vservo_bus::zenoh::qos::CongestionControl::Block)
            .reliability(vservo_bus::zenoh::qos::Reliability::Reliable)
            .wait()
            .map_err(|e| anyhow::anyhow!("declaring the publisher on {key}: {e}"))?;
        let token_key = self.node.publisher_token(entity, topic, ty);
        let token = self
            .session
            .liveliness()
            .declare_token(token_key.clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("announcing {topic}: {e}"))?;
        let digest = Sha256::digest(token_key.as_bytes());
        let mut gid = [0u8; 16];
        gid.copy_from_slice(&digest[..16]);
        self.endpoints.insert(
            id,
            Endpoint {
                publisher,
                _token: token,
                gid,
            },
        );
        Ok(id)
    }

    fn log(
        &mut self,
        channel: u32,
        sequence: u32,
        payload: &[u8],
        _log_time: u64,
        _publish_time: u64,
    ) -> Result<()> {
        let Some(e) = self.endpoints.get(&channel) else {
            return Ok(());
        };
        // rmw_zenoh stamps the source time as the wall clock.
        let now = crate::now_ns() as i64;
        rmw::attachment(sequence.into(), now, &e.gid, &mut self.attachment);
        e.publisher
            .put(payload.to_vec())
            .attachment(self.attachment.clone())
            .wait()
            .map_err(|err| anyhow::anyhow!("publishing: {err}"))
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
