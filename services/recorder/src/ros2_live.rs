//! `vservo up --ros2`: every task's messages, live, as ROS 2 topics on
//! rmw_zenoh's keys, with its liveliness tokens, so that `ros2 topic list`
//! and `ros2 topic echo` (rmw_zenoh_cpp, through a Zenoh router) see them
//! under `/vservo/<task>/...`.

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use sha2::{Digest, Sha256};
use vservo_bus::zenoh::Session;
use vservo_bus::zenoh::Wait;
use vservo_bus::zenoh::liveliness::LivelinessToken;
use vservo_bus::zenoh::pubsub::Publisher;
use vservo_schemas::ros2::rmw;

use crate::ros2::{Names, Ros2Layout};
use crate::{Sample, SchemaDef, Sink};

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
    endpoints: Vec<Option<Endpoint>>,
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
            endpoints: Vec::new(),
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
        let entity = self.endpoints.len() as u64 + 1;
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
        self.endpoints.push(Some(Endpoint {
            publisher,
            _token: token,
            gid,
        }));
        u32::try_from(self.endpoints.len() - 1).context("too many ROS 2 topics")
    }

    fn log(
        &mut self,
        channel: u32,
        sequence: u32,
        payload: &[u8],
        _log_time: u64,
        _publish_time: u64,
    ) -> Result<()> {
        let Some(Some(e)) = self.endpoints.get(channel as usize) else {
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
        if let Some(slot) = self.endpoints.get_mut(channel as usize) {
            *slot = None;
        }
    }
}

/// Starts the bridge: every task under `vservo/**` republished in ROS 2's
/// form in `domain`. It runs as long as the session.
pub async fn serve(session: Session, domain: u32) -> Result<()> {
    let sink = RmwSink::new(session.clone(), domain)?;
    let (tx, rx) = std::sync::mpsc::channel::<Sample>();
    let budget = vservo_bus::Budget::new("the ROS 2 bridge's queue", 256 << 20);
    let door = budget.clone();
    let subscriber = session
        .declare_subscriber("vservo/**")
        .callback(move |sample| {
            let cost = vservo_bus::Budget::cost(sample.key_expr().as_str(), sample.payload().len());
            if door.admit(cost) {
                let _ = tx.send(Sample::received(&sample));
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to vservo/**: {e}"))?;
    tokio::task::spawn_blocking(move || {
        let _keep = subscriber;
        let mut layout = Ros2Layout::new(sink, Names::PerTask);
        while let Ok(s) = rx.recv() {
            budget.release(s.cost());
            if let Err(e) = layout.write(&s.key, &s.payload) {
                tracing::warn!(key = %s.key, "not published to ROS 2: {e:#}");
            }
        }
    });
    Ok(())
}
