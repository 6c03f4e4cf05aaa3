//! A ROS 2 node on a Zenoh session, in rmw_zenoh's form: publishers and
//! subscriptions on `<domain>/<topic>/<type>/<hash>`, each announced by its
//! liveliness token, so that a robot, vservo and the `ros2` tools see one
//! graph.

use std::marker::PhantomData;

use anyhow::Result;
use sha2::{Digest, Sha256};
use tokio::sync::mpsc;
use vservo_schemas::ros2::{self, RosMessage, rmw};
use zenoh::Session;
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::qos::{CongestionControl, Reliability};

/// A node of the graph; its publishers and subscriptions live as long as
/// they do, the node's token as long as it.
pub struct Node {
    session: Session,
    graph: rmw::Node,
    _token: LivelinessToken,
    entities: u64,
}

impl Node {
    /// The node `<namespace>/<name>` in `domain`, announced at once.
    pub fn new(session: &Session, domain: u32, namespace: &str, name: &str) -> Result<Node> {
        let graph = rmw::Node {
            domain,
            zid: session.zid().to_string(),
            id: 0,
            namespace: namespace.into(),
            name: name.into(),
        };
        let token = session
            .liveliness()
            .declare_token(graph.token())
            .wait()
            .map_err(|e| anyhow::anyhow!("announcing the ROS 2 node {namespace}/{name}: {e}"))?;
        Ok(Node {
            session: session.clone(),
            graph,
            _token: token,
            entities: 0,
        })
    }

    fn entity(&mut self) -> Result<u64> {
        self.entities = self
            .entities
            .checked_add(1)
            .ok_or_else(|| anyhow::anyhow!("too many ROS 2 endpoints"))?;
        Ok(self.entities)
    }

    /// A publisher of already encoded messages of type `ty` on `topic`:
    /// reliable and keep-all, so a slow reader slows the writer rather
    /// than lose a sample.
    pub fn raw_publisher(&mut self, topic: &str, ty: &str) -> Result<RawPublisher> {
        let entity = self.entity()?;
        let key = rmw::data_key(self.graph.domain, topic, ty);
        let publisher = self
            .session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .reliability(Reliability::Reliable)
            .wait()
            .map_err(|e| anyhow::anyhow!("declaring the publisher on {key}: {e}"))?;
        let token_key = self.graph.publisher_token(entity, topic, ty);
        let token = self.token(&token_key, topic)?;
        let digest = Sha256::digest(token_key.as_bytes());
        let mut gid = [0u8; 16];
        gid.copy_from_slice(&digest[..16]);
        Ok(RawPublisher {
            publisher,
            _token: token,
            gid,
            sequence: 0,
            attachment: Vec::new(),
        })
    }

    /// A publisher of `T` on `topic`.
    pub fn publisher<T: RosMessage>(&mut self, topic: &str) -> Result<Publisher<T>> {
        Ok(Publisher {
            raw: self.raw_publisher(topic, T::TYPE)?,
            size: 0,
            payload: PhantomData,
        })
    }

    /// A subscription to `topic` whose messages, decoded, go to `tx` as
    /// `wrap` makes them; a sample that does not decode is dropped with a
    /// warning, and none waits once `tx` is full (the newest are dropped).
    pub async fn subscribe<T, M>(
        &mut self,
        topic: &str,
        tx: mpsc::Sender<M>,
        wrap: impl Fn(T) -> M + Send + Sync + 'static,
    ) -> Result<Subscription>
    where
        T: RosMessage + Send + 'static,
        M: Send + 'static,
    {
        let entity = self.entity()?;
        let key = rmw::data_key(self.graph.domain, topic, T::TYPE);
        let subscriber = self
            .session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                match ros2::decode::<T>(&sample.payload().to_bytes()) {
                    Ok(m) => {
                        if tx.try_send(wrap(m)).is_err() {
                            crate::dropped(key, &"the queue behind it is full");
                        }
                    }
                    Err(e) => crate::dropped(key, &e),
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
        let token = self.token(&self.graph.subscriber_token(entity, topic, T::TYPE), topic)?;
        Ok(Subscription {
            _subscriber: subscriber,
            _token: token,
        })
    }

    fn token(&self, key: &str, topic: &str) -> Result<LivelinessToken> {
        self.session
            .liveliness()
            .declare_token(key)
            .wait()
            .map_err(|e| anyhow::anyhow!("announcing {topic}: {e}"))
    }
}

/// A subscription; dropping it undeclares it.
pub struct Subscription {
    _subscriber: zenoh::pubsub::Subscriber<()>,
    _token: LivelinessToken,
}

/// One topic's publisher of encoded messages, with rmw_zenoh's attachment.
pub struct RawPublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
    _token: LivelinessToken,
    gid: [u8; 16],
    sequence: i64,
    attachment: Vec<u8>,
}

impl RawPublisher {
    fn stamp(&mut self) -> Vec<u8> {
        self.sequence += 1;
        // rmw_zenoh stamps the source time as the wall clock.
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i64);
        rmw::attachment(self.sequence, now, &self.gid, &mut self.attachment);
        self.attachment.clone()
    }

    /// Publishes from code off the async runtime.
    pub fn put_blocking(&mut self, payload: Vec<u8>) -> Result<()> {
        let attachment = self.stamp();
        self.publisher
            .put(payload)
            .attachment(attachment)
            .wait()
            .map_err(|e| anyhow::anyhow!("publishing on {}: {e}", self.publisher.key_expr()))
    }

    pub async fn put(&mut self, payload: Vec<u8>) -> Result<()> {
        let attachment = self.stamp();
        self.publisher
            .put(payload)
            .attachment(attachment)
            .await
            .map_err(|e| anyhow::anyhow!("publishing on {}: {e}", self.publisher.key_expr()))
    }
}

/// A publisher of one message type.
pub struct Publisher<T> {
    raw: RawPublisher,
    size: usize,
    payload: PhantomData<fn(&T)>,
}

impl<T: RosMessage> Publisher<T> {
    /// Encodes into a buffer of the last message's size, which Zenoh then
    /// takes as it is.
    pub async fn put(&mut self, msg: &T) -> Result<()> {
        let mut payload = Vec::with_capacity(self.size);
        ros2::encode(msg, &mut payload);
        self.size = payload.len();
        self.raw.put(payload).await
    }
}
