//! The Zenoh side of every service: one set of common arguments that becomes
//! a Zenoh `Config` (after zenoh's examples), typed publishing through the
//! schemas' codecs, and an inbox that gathers a task's keys into one stream.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result};
use tokio::sync::mpsc;
use vservo_schemas::codec::{self, DecodeError, Message};
use vservo_schemas::keys::{Image, Topic};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::{Config, Session, Wait};

pub use zenoh;

pub mod commands;
pub mod ros2;
pub mod stage;

/// How a process joins the Zenoh network. Peer mode, explicit endpoints,
/// multicast scouting off unless asked for.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// Endpoints to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; the
    /// environment variable takes a comma-separated list).
    #[arg(long = "listen", env = "VSERVO_LISTEN", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Endpoints to connect to (other processes, or a zenohd router).
    #[arg(long = "connect", env = "VSERVO_CONNECT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// A Zenoh config file (JSON5) for anything else; the flags above override it.
    #[arg(long = "zenoh-config", env = "VSERVO_ZENOH_CONFIG")]
    pub zenoh_config: Option<std::path::PathBuf>,
    /// Find peers by UDP multicast scouting (off by default).
    #[arg(long, env = "VSERVO_MULTICAST_SCOUTING")]
    pub multicast_scouting: bool,
    /// Mutual TLS: the CA (PEM) whose certificates every process must show.
    /// Endpoints are then `tls/host:port`, and a peer without such a
    /// certificate cannot connect.
    #[arg(long = "tls-ca", env = "VSERVO_TLS_CA", requires_all = ["tls_cert", "tls_key"])]
    pub tls_ca: Option<PathBuf>,
    /// This process's certificate (PEM), signed by the CA; its common name is
    /// the process's name in `--acl`.
    #[arg(long = "tls-cert", env = "VSERVO_TLS_CERT", requires = "tls_ca")]
    pub tls_cert: Option<PathBuf>,
    /// The certificate's private key (PEM).
    #[arg(long = "tls-key", env = "VSERVO_TLS_KEY", requires = "tls_ca")]
    pub tls_key: Option<PathBuf>,
    /// Who may run what (JSON): `{"<certificate common name>": ["sim", "vision"], ...}`.
    /// Only a process named for a service may put that service's keys (only
    /// control's screws drive the arm); a name not listed may do nothing.
    #[arg(long = "acl", env = "VSERVO_ACL", requires = "tls_ca")]
    pub acl: Option<PathBuf>,
}

/// Each certificate's common name and the services its process runs.
pub type Roles = std::collections::BTreeMap<String, Vec<vservo_schemas::messages::Service>>;

/// Every task's capture queryable.
const CAPTURE_KEYS: &str = "vservo/*/capture";

/// Zenoh's access control for `roles`: everything under `vservo/**` for a
/// listed name, less the keys of services it does not run; nothing for any
/// other. Every process carries the same list, so a forged put is refused by
/// the first process it reaches.
pub fn access_control(roles: &Roles) -> serde_json::Value {
    use serde_json::json;
    use vservo_schemas::messages::Service;
    let names: Vec<&String> = roles.keys().collect();
    let mut rules = vec![json!({
        "id": "vservo",
        "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                     "reply", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
        "flows": ["ingress", "egress"],
        "permission": "allow",
        "key_exprs": ["vservo/**"],
    })];
    let mut policies = vec![json!({"rules": ["vservo"], "subjects": names})];
    for service in Service::ALL {
        let others: Vec<&String> = roles
            .iter()
            .filter(|(_, runs)| !runs.contains(&service))
            .map(|(name, _)| name)
            .collect();
        if others.is_empty() {
            continue;
        }
        // Its keys; the token that says it runs a task (a forged one going
        // away failed the task); the sim answers the initialisation's
        // captures, which vision alone asks for (a forged answer fed vision
        // LEDs drawn where a peer liked, a forged question turned the head).
        let alive = format!("vservo/*/alive/{}", service.name());
        let mut owned: Vec<(&str, Vec<&str>, Vec<&str>)> = vec![
            (
                "",
                vec!["put", "delete"],
                vservo_schemas::keys::owned_by(service).to_vec(),
            ),
            ("-alive", vec!["liveliness_token"], vec![alive.as_str()]),
        ];
        match service {
            Service::Sim => owned.push((
                "-answers",
                vec!["declare_queryable", "reply"],
                vec![CAPTURE_KEYS],
            )),
            Service::Vision => owned.push(("-asks", vec!["query"], vec![CAPTURE_KEYS])),
            _ => {}
        }
        for (suffix, messages, key_exprs) in owned {
            if key_exprs.is_empty() {
                continue;
            }
            let id = format!("only-{}{suffix}", service.name());
            rules.push(json!({
                "id": id,
                "messages": messages,
                "flows": ["ingress"],
                "permission": "deny",
                "key_exprs": key_exprs,
            }));
            policies.push(json!({"rules": [id], "subjects": others}));
        }
    }
    let subjects: Vec<_> = names
        .iter()
        .map(|n| json!({"id": n, "cert_common_names": [n]}))
        .collect();
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// Reads `--acl`'s file: names of the certificate alphabet, known services.
pub fn read_roles(path: &Path) -> Result<Roles> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the access list {}", path.display()))?;
    let roles: Roles = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected {{\"<certificate common name>\": [\"sim\", ...]}}",
            path.display()
        )
    })?;
    if roles.is_empty() {
        anyhow::bail!("{}: the access list names no process", path.display());
    }
    for name in roles.keys() {
        let ok = !name.is_empty()
            && name.len() <= 64
            && name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b));
        if !ok {
            anyhow::bail!(
                "{}: `{name}` is not a certificate common name vservo accepts (1 to 64 of A-Z a-z 0-9 - _ .)",
                path.display()
            );
        }
    }
    Ok(roles)
}

impl ZenohArgs {
    pub fn config(&self) -> Result<Config> {
        let mut config = match &self.zenoh_config {
            Some(path) => Config::from_file(path)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("reading the Zenoh config {}", path.display()))?,
            None => Config::default(),
        };
        let set = |config: &mut Config, key: &str, value: serde_json::Value| {
            config
                .insert_json5(key, &value.to_string())
                .map_err(|e| anyhow::anyhow!("Zenoh config {key} = {value}: {e}"))
        };
        if self.zenoh_config.is_none() {
            set(&mut config, "mode", "peer".into())?;
        }
        if !self.listen.is_empty() {
            set(&mut config, "listen/endpoints", self.listen.clone().into())?;
        }
        if !self.connect.is_empty() {
            set(
                &mut config,
                "connect/endpoints",
                self.connect.clone().into(),
            )?;
        }
        if let (Some(ca), Some(cert), Some(key)) = (&self.tls_ca, &self.tls_cert, &self.tls_key) {
            if let Some(plain) = self
                .listen
                .iter()
                .chain(&self.connect)
                .find(|e| !e.starts_with("tls/"))
            {
                anyhow::bail!(
                    "endpoint `{plain}` is not TLS: with --tls-ca every --listen and --connect is tls/host:port"
                );
            }
            // Only the links asked for: no listener by default (Zenoh's is
            // plain TCP on every interface), and no gossip, which opens
            // links nobody configured. With more than two processes, use a
            // router.
            if self.zenoh_config.is_none() {
                set(&mut config, "listen/endpoints", self.listen.clone().into())?;
                set(&mut config, "scouting/gossip/enabled", false.into())?;
            }
            // Shared memory would carry the images beside the authenticated,
            // encrypted link, readable by whoever may open the segment.
            set(&mut config, "transport/shared_memory/enabled", false.into())?;
            for (path, what) in [(ca, "--tls-ca"), (cert, "--tls-cert"), (key, "--tls-key")] {
                if !path.is_file() {
                    anyhow::bail!("{what} {}: no such file", path.display());
                }
            }
            let path = |p: &PathBuf| serde_json::Value::from(p.display().to_string());
            for (k, v) in [
                ("root_ca_certificate", path(ca)),
                ("listen_certificate", path(cert)),
                ("listen_private_key", path(key)),
                ("connect_certificate", path(cert)),
                ("connect_private_key", path(key)),
                ("enable_mtls", true.into()),
                ("verify_name_on_connect", true.into()),
            ] {
                set(&mut config, &format!("transport/link/tls/{k}"), v)?;
            }
        }
        if let Some(acl) = &self.acl {
            set(
                &mut config,
                "access_control",
                access_control(&read_roles(acl)?),
            )?;
        }
        if self.zenoh_config.is_none() || self.multicast_scouting {
            set(
                &mut config,
                "scouting/multicast/enabled",
                self.multicast_scouting.into(),
            )?;
        }
        Ok(config)
    }
}

/// A session that talks only to itself: no listener, no connection, no
/// scouting. The embedded stack's services share it.
pub fn isolated_config() -> Result<Config> {
    let mut config = Config::default();
    for (key, value) in [
        ("mode", "\"peer\""),
        ("listen/endpoints", "[]"),
        ("connect/endpoints", "[]"),
        ("scouting/multicast/enabled", "false"),
        ("scouting/gossip/enabled", "false"),
    ] {
        config
            .insert_json5(key, value)
            .map_err(|e| anyhow::anyhow!("Zenoh config {key}: {e}"))?;
    }
    Ok(config)
}

pub async fn open(config: Config) -> Result<Session> {
    zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("opening the Zenoh session (is the listen endpoint free?)")
}

fn json_encoding(schema: &str) -> Encoding {
    Encoding::APPLICATION_JSON.with_schema(schema.to_string())
}

/// The encoding of binary images.
pub fn image_encoding() -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema(codec::IMAGE_SCHEMA.to_string())
}

/// Publishes a JSON message tagged with its schema name. Nothing is ever
/// dropped (a lockstep run needs every message), and small messages skip
/// batching.
pub async fn put<T: Message>(session: &Session, topic: &Topic<T>, msg: &T) -> Result<()> {
    let key = topic.as_str();
    session
        .put(key, codec::encode(msg))
        .encoding(json_encoding(T::SCHEMA))
        .congestion_control(CongestionControl::Block)
        .express(true)
        .await
        .map_err(|e| anyhow::anyhow!("publishing on {key}: {e}"))
}

/// Publishes raw bytes (images) on `key`, waiting rather than dropping when
/// the link is full.
pub async fn put_bytes(
    session: &Session,
    topic: &Topic<Image>,
    bytes: Vec<u8>,
    encoding: Encoding,
) -> Result<()> {
    let key = topic.as_str();
    session
        .put(key, bytes)
        .encoding(encoding)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("publishing on {key}: {e}"))
}

/// One sample of a task's key space.
#[derive(Debug)]
pub struct Incoming {
    pub key: String,
    /// As Zenoh delivered it: in shared memory when it came that way, so an
    /// image is not copied before its reader takes it.
    pub payload: zenoh::bytes::ZBytes,
}

impl Incoming {
    /// The payload's bytes; borrowed when they are contiguous, as they are
    /// in shared memory and in any message of one network batch.
    pub fn bytes(&self) -> std::borrow::Cow<'_, [u8]> {
        self.payload.to_bytes()
    }

    pub fn decode<T: Message>(&self) -> Result<T, DecodeError> {
        codec::decode(&self.bytes())
    }

    /// Whether this sample ends the task: a cancel, or a final status. A
    /// malformed one is logged and ends nothing.
    pub fn ends_task(&self, keys: &vservo_schemas::keys::TaskKeys) -> bool {
        use vservo_schemas::messages::{Ready, Status};
        let ends = if self.key == keys.cancel() {
            self.decode::<Ready>().map(|_| true)
        } else if self.key == keys.status() {
            self.decode::<Status>().map(|s| s.state.is_final())
        } else {
            return false;
        };
        ends.unwrap_or_else(|e| {
            dropped(&self.key, &e);
            false
        })
    }
}

/// What a queue fed by Zenoh callbacks may hold. A peer that floods a key
/// gets its messages dropped at the door instead of growing the queue without
/// end; the drops are counted and warned of.
#[derive(Debug)]
pub struct Budget {
    what: &'static str,
    limit_bytes: usize,
    held: std::sync::atomic::AtomicUsize,
    dropped: std::sync::atomic::AtomicU64,
}

impl Budget {
    pub fn new(what: &'static str, limit_bytes: usize) -> std::sync::Arc<Budget> {
        std::sync::Arc::new(Budget {
            what,
            limit_bytes,
            held: 0.into(),
            dropped: 0.into(),
        })
    }

    /// What a message of `payload` bytes on `key` costs: its bytes and the
    /// queue's bookkeeping, so that a flood of empty messages is bounded too.
    pub fn cost(key: &str, payload: usize) -> usize {
        key.len() + payload + 64
    }

    /// Takes `bytes` if they fit; otherwise counts a drop and warns at the
    /// first and at every 1000th.
    pub fn admit(&self, bytes: usize) -> bool {
        use std::sync::atomic::Ordering::Relaxed;
        let fits = self
            .held
            .fetch_update(Relaxed, Relaxed, |h| {
                (h + bytes <= self.limit_bytes).then_some(h + bytes)
            })
            .is_ok();
        if !fits {
            let n = self.dropped.fetch_add(1, Relaxed) + 1;
            if n == 1 || n.is_multiple_of(1000) {
                tracing::warn!(
                    "{}: {n} messages dropped, the queue holds its limit of {} MiB (a flood, or a consumer far behind)",
                    self.what,
                    self.limit_bytes >> 20
                );
            }
        }
        fits
    }

    /// Gives back what a message took, once it has left the queue.
    pub fn release(&self, bytes: usize) {
        self.held
            .fetch_sub(bytes, std::sync::atomic::Ordering::Relaxed);
    }

    pub fn dropped(&self) -> u64 {
        self.dropped.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// An inbox holds at most this much: a lockstep frame is a few MiB, so this is
/// tens of frames of backlog.
pub const INBOX_BYTES: usize = 256 << 20;

/// Subscriptions whose samples all arrive on one channel, in order of arrival.
/// Dropping the inbox undeclares them.
pub struct Inbox {
    rx: mpsc::UnboundedReceiver<Incoming>,
    budget: std::sync::Arc<Budget>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Inbox {
    pub async fn subscribe(session: &Session, keys: &[&str]) -> Result<Inbox> {
        Self::open(session, keys, None).await
    }

    /// `subscribe`, and the removal of every liveliness token on `alive`
    /// (a service's process gone) as a sample with that token's key and no
    /// payload.
    pub async fn subscribe_watching(
        session: &Session,
        keys: &[&str],
        alive: &str,
    ) -> Result<Inbox> {
        Self::open(session, keys, Some(alive)).await
    }

    /// A service's opening of a task: subscribes to `topics`, then tells
    /// the launcher that `service` is ready, so no message it waits for can
    /// come before it listens.
    pub async fn listen(
        session: &Session,
        keys: &vservo_schemas::keys::TaskKeys,
        service: vservo_schemas::messages::Service,
        topics: &[&str],
    ) -> Result<Inbox> {
        let inbox = Self::open(session, topics, None).await?;
        ready(session, keys, service).await?;
        Ok(inbox)
    }

    /// `listen`, watching the liveliness tokens on `alive` too.
    pub async fn listen_watching(
        session: &Session,
        keys: &vservo_schemas::keys::TaskKeys,
        service: vservo_schemas::messages::Service,
        topics: &[&str],
        alive: &str,
    ) -> Result<Inbox> {
        let inbox = Self::open(session, topics, Some(alive)).await?;
        ready(session, keys, service).await?;
        Ok(inbox)
    }

    async fn open(session: &Session, keys: &[&str], alive: Option<&str>) -> Result<Inbox> {
        let (tx, rx) = mpsc::unbounded_channel();
        let budget = Budget::new("a service's inbox", INBOX_BYTES);
        let mut subscribers = Vec::new();
        for key in keys {
            let (tx, budget) = (tx.clone(), budget.clone());
            let sub = session
                .declare_subscriber(*key)
                .callback(move |sample| {
                    let key = sample.key_expr().as_str();
                    if budget.admit(Budget::cost(key, sample.payload().len())) {
                        let _ = tx.send(Incoming {
                            key: key.to_string(),
                            payload: sample.payload().clone(),
                        });
                    }
                })
                .await
                .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
            subscribers.push(sub);
        }
        if let Some(alive) = alive {
            let budget = budget.clone();
            let watch = session
                .liveliness()
                .declare_subscriber(alive)
                .callback(move |sample| {
                    let key = sample.key_expr().as_str();
                    if sample.kind() == zenoh::sample::SampleKind::Delete
                        && budget.admit(Budget::cost(key, 0))
                    {
                        let _ = tx.send(Incoming {
                            key: key.to_string(),
                            payload: zenoh::bytes::ZBytes::new(),
                        });
                    }
                })
                .await
                .map_err(|e| anyhow::anyhow!("watching the liveliness tokens {alive}: {e}"))?;
            subscribers.push(watch);
        }
        Ok(Inbox {
            rx,
            budget,
            _subscribers: subscribers,
        })
    }

    /// The next sample; None once the session has closed.
    pub async fn recv(&mut self) -> Option<Incoming> {
        let msg = self.rx.recv().await?;
        self.budget
            .release(Budget::cost(&msg.key, msg.payload.len()));
        Some(msg)
    }

    /// Messages dropped because the inbox was full.
    pub fn dropped(&self) -> u64 {
        self.budget.dropped()
    }

    /// The next sample that is not the task's own status or cancel; None
    /// once the task has ended (a cancel, a final status) or the session closed.
    pub async fn next_of_task(
        &mut self,
        keys: &vservo_schemas::keys::TaskKeys,
    ) -> Option<Incoming> {
        loop {
            let msg = self.recv().await?;
            if msg.ends_task(keys) {
                return None;
            }
            if msg.key != keys.status() && msg.key != keys.cancel() {
                return Some(msg);
            }
        }
    }

    /// The next sample, or None after `timeout` (or when the session closes).
    pub async fn next(&mut self, timeout: Duration) -> Option<Incoming> {
        tokio::time::timeout(timeout, self.recv())
            .await
            .ok()
            .flatten()
    }
}

/// A blocking query with a JSON payload, for code that runs off the async
/// runtime; returns the first reply's bytes.
pub fn query_blocking<T: Message>(
    session: &Session,
    key: &str,
    request: &T,
    timeout: Duration,
) -> Result<Vec<u8>> {
    let replies = session
        .get(key)
        .payload(codec::encode(request))
        .encoding(json_encoding(T::SCHEMA))
        .timeout(timeout)
        .wait()
        .map_err(|e| anyhow::anyhow!("querying {key}: {e}"))?;
    let reply = replies.recv().map_err(|_| {
        anyhow::anyhow!(
            "no reply on {key}: none within {timeout:?}, or the service answering it went away"
        )
    })?;
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
        Err(e) => anyhow::bail!(
            "{key} replied with an error: {}",
            String::from_utf8_lossy(&e.payload().to_bytes())
        ),
    }
}

/// Tells the task's launcher that `service` has declared its subscribers.
pub async fn ready(
    session: &Session,
    keys: &vservo_schemas::keys::TaskKeys,
    service: vservo_schemas::messages::Service,
) -> Result<()> {
    let msg = vservo_schemas::messages::Ready {
        service: service.name().to_string(),
    };
    put(session, &keys.ready(service), &msg).await
}

/// Logs a payload that failed to decode; the caller drops it and carries on.
pub fn dropped(key: &str, error: &dyn std::fmt::Display) {
    tracing::warn!(%key, "dropped a malformed message: {error}");
}

/// Which announced tasks a stack's services take. A task may name the
/// worker stack that is to run it (`TaskSpec::worker`); experiments spread
/// their trials over workers that way.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum Placement {
    /// Tasks assigned to no worker: the embedded stack, a stack split over
    /// processes.
    #[default]
    Shared,
    /// Those, and the tasks assigned to this worker.
    Worker(std::sync::Arc<str>),
    /// Tasks whose id starts with this prefix, wherever they run: an
    /// experiment's own recorder.
    Owned(std::sync::Arc<str>),
}

impl Placement {
    pub fn takes(&self, spec: &vservo_schemas::messages::TaskSpec) -> bool {
        match (self, spec.worker.as_deref()) {
            (Placement::Owned(prefix), _) => spec.id.starts_with(&**prefix),
            (_, None) => true,
            (Placement::Worker(me), Some(assigned)) => **me == *assigned,
            (Placement::Shared, Some(_)) => false,
        }
    }
}

/// Declares this process a worker stack: a liveliness token on
/// `vservo/workers/<id>` that lives as long as the returned token (and the
/// session), so that a scheduler sees the worker come and go.
pub async fn declare_worker(
    session: &Session,
    id: &str,
) -> Result<zenoh::liveliness::LivelinessToken> {
    let key = vservo_schemas::keys::worker(id);
    session
        .liveliness()
        .declare_token(key.as_str())
        .await
        .map_err(|e| anyhow::anyhow!("declaring the worker token {key}: {e}"))
}

/// Runs `run` for every task announced on `vservo/*/task` that lists
/// `service` and that `placement` takes, once per task id. A task that fails
/// reports a `Fault`.
pub async fn serve<F, Fut>(
    session: Session,
    service: vservo_schemas::messages::Service,
    placement: Placement,
    run: F,
) -> Result<()>
where
    F: Fn(Session, vservo_schemas::messages::TaskSpec) -> Fut + Send + Sync + 'static,
    Fut: std::future::Future<Output = Result<()>> + Send + 'static,
{
    use vservo_schemas::keys::{ALL_TASKS, TaskKeys};
    use vservo_schemas::messages::{Fault, TaskSpec};
    let mut inbox = Inbox::subscribe(&session, &[ALL_TASKS]).await?;
    let mut seen = Seen::default();
    while let Some(msg) = inbox.recv().await {
        let spec: TaskSpec = match msg.decode() {
            Ok(spec) => spec,
            Err(e) => {
                dropped(&msg.key, &e);
                continue;
            }
        };
        if !spec.services.contains(&service) || !placement.takes(&spec) || !seen.insert(&spec.id) {
            continue;
        }
        let (session, id) = (session.clone(), spec.id.clone());
        // Held while the service runs the task, and gone with its process:
        // the supervisor fails a task whose service has died.
        let alive = match session
            .liveliness()
            .declare_token(TaskKeys::new(&id).alive(service))
            .await
        {
            Ok(token) => token,
            Err(e) => {
                tracing::error!(service = %service, task = %id, "declaring its liveliness token: {e}");
                continue;
            }
        };
        let task = tokio::spawn(run(session.clone(), spec));
        tokio::spawn(async move {
            // A panic in the task's logic ends that task alone, as a Fault.
            let outcome = task.await.unwrap_or_else(|e| match e.try_into_panic() {
                Ok(panic) => Err(anyhow::anyhow!(
                    "the {service} service panicked: {}",
                    panic_message(&*panic)
                )),
                Err(e) => Err(anyhow::anyhow!("the {service} service's task ended: {e}")),
            });
            if let Err(e) = outcome {
                tracing::error!(service = %service, task = %id, "{e:#}");
                let fault = Fault {
                    service: service.to_string(),
                    message: format!("{e:#}"),
                };
                let _ = put(&session, &TaskKeys::new(&id).fault(), &fault).await;
            }
            drop(alive);
        });
    }
    Ok(())
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> &str {
    panic
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| panic.downcast_ref::<String>().map(String::as_str))
        .unwrap_or("a panic without a message")
}

/// The task ids a service has taken, the oldest forgotten past `SEEN`: a
/// task is announced once, and repeats arrive within moments of it.
#[derive(Default)]
struct Seen {
    ids: std::collections::HashSet<String>,
    order: std::collections::VecDeque<String>,
}

const SEEN: usize = 4096;

impl Seen {
    fn insert(&mut self, id: &str) -> bool {
        if self.ids.contains(id) {
            return false;
        }
        if self.order.len() == SEEN
            && let Some(old) = self.order.pop_front()
        {
            self.ids.remove(&old);
        }
        self.ids.insert(id.to_string());
        self.order.push_back(id.to_string());
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_inbox_gives_back_its_budget_as_messages_leave_it() {
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async {
            let session = open(isolated_config().unwrap()).await.unwrap();
            let mut inbox = Inbox::subscribe(&session, &["vservo/t1/**"]).await.unwrap();
            for i in 0..100u32 {
                session
                    .put(format!("vservo/t1/k{i}"), vec![7u8; 1000])
                    .await
                    .unwrap();
            }
            for _ in 0..100 {
                inbox.next(Duration::from_secs(5)).await.expect("a message");
            }
            let held = inbox.budget.held.load(std::sync::atomic::Ordering::Relaxed);
            assert_eq!((held, inbox.dropped()), (0, 0));
        });
    }

    #[test]
    fn a_budget_drops_what_does_not_fit_and_takes_again_once_released() {
        let b = Budget::new("test", 1000);
        assert!(b.admit(600));
        assert!(!b.admit(600), "over the limit");
        assert!(b.admit(400), "exactly to the limit");
        assert!(!b.admit(1));
        assert_eq!(b.dropped(), 2);
        b.release(600);
        assert!(b.admit(600));
        assert_eq!(b.dropped(), 2);
        // Empty messages cost their bookkeeping: a flood of them is bounded.
        assert!(Budget::cost("k", 0) > 0);
    }

    #[test]
    fn an_acl_denies_a_service_s_keys_to_every_process_that_does_not_run_it() {
        use vservo_schemas::messages::Service;
        let roles: Roles = [
            ("robot".to_string(), vec![Service::Sim, Service::Vision]),
            (
                "brain".to_string(),
                vec![Service::Control, Service::Supervisor],
            ),
        ]
        .into();
        let acl = access_control(&roles);
        assert_eq!(acl["default_permission"], "deny");
        let denied_to = |service: &str| -> Vec<String> {
            let id = format!("only-{service}");
            acl["policies"]
                .as_array()
                .unwrap()
                .iter()
                .find(|p| p["rules"][0] == id.as_str())
                .map(|p| serde_json::from_value(p["subjects"].clone()).unwrap())
                .unwrap_or_default()
        };
        assert_eq!(denied_to("control"), ["robot"]);
        assert_eq!(denied_to("sim"), ["brain"]);
        assert_eq!(denied_to("fusion"), ["brain", "robot"]);
        assert_eq!(denied_to("sim-answers"), ["brain"]);
        assert_eq!(denied_to("vision-asks"), ["brain"]);
        assert_eq!(denied_to("control-alive"), ["robot"]);
        let rule = |id: &str| {
            acl["rules"]
                .as_array()
                .unwrap()
                .iter()
                .find(|r| r["id"] == id)
                .cloned()
                .unwrap()
        };
        assert_eq!(
            rule("only-control-alive")["key_exprs"][0],
            "vservo/*/alive/control"
        );
        assert_eq!(rule("only-sim-answers")["messages"][1], "reply");
        // Zenoh takes it as its access_control.
        let mut config = zenoh::Config::default();
        config
            .insert_json5("access_control", &acl.to_string())
            .unwrap();
    }

    #[test]
    fn seen_ids_are_bounded_and_repeats_refused() {
        let mut seen = Seen::default();
        assert!(seen.insert("a"));
        assert!(!seen.insert("a"));
        for i in 0..SEEN {
            seen.insert(&i.to_string());
        }
        assert_eq!(seen.ids.len(), SEEN);
        assert!(seen.insert("a"), "the oldest id is forgotten");
    }
}
