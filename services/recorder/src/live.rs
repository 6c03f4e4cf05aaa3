//! `vservo up --foxglove ADDR`: every task's messages, live, over Foxglove's
//! WebSocket protocol, laid out as a recording is (a channel per key, `/tf`,
//! `/scene`, `/status`, the cameras), so a layout made for recordings works
//! live too. The derived channels show one task at a time, from its start to
//! its result (then whichever task speaks next), so tasks running at once
//! never mix; each task's own keys are channels of their own.

use std::collections::BTreeMap;
use std::sync::Arc;

use anyhow::{Context, Result};
use foxglove::{ChannelBuilder, PartialMetadata, RawChannel, Schema, WebSocketServer};
use vservo_bus::zenoh::Session;

use crate::{Layout, Sample, SchemaDef, Sink};

/// Foxglove's WebSocket server as a sink: a raw channel per topic.
pub struct LiveSink {
    context: Arc<foxglove::Context>,
    channels: Vec<Arc<RawChannel>>,
}

impl Sink for LiveSink {
    fn channel(
        &mut self,
        topic: &str,
        schema: Option<SchemaDef>,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u32> {
        let schema = schema.map(|s| Schema::new(s.name, s.encoding, s.data.to_vec()));
        let channel = ChannelBuilder::new(topic)
            .message_encoding(message_encoding)
            .schema(schema)
            .metadata(metadata.clone())
            .context(&self.context)
            .build_raw()
            .map_err(|e| anyhow::anyhow!("the live channel {topic}: {e}"))?;
        self.channels.push(channel);
        u32::try_from(self.channels.len() - 1).context("too many live channels")
    }

    fn log(
        &mut self,
        channel: u32,
        _sequence: u32,
        payload: &[u8],
        log_time: u64,
        _publish_time: u64,
    ) -> Result<()> {
        let channel = &self.channels[channel as usize];
        // Nothing is encoded for nobody.
        if channel.has_sinks() {
            channel.log_with_meta(
                payload,
                PartialMetadata {
                    log_time: Some(log_time),
                },
            );
        }
        Ok(())
    }
}

/// Starts the live view on `addr` (`host:port`, port 0 picks one); returns
/// the bound port. It runs as long as the session.
pub async fn serve(session: Session, addr: &str) -> Result<u16> {
    let (host, port) = addr
        .rsplit_once(':')
        .and_then(|(h, p)| Some((h.to_string(), p.parse::<u16>().ok()?)))
        .with_context(|| format!("--foxglove `{addr}` is not host:port, e.g. 127.0.0.1:8765"))?;
    let context = foxglove::Context::new();
    let server = WebSocketServer::new()
        .name("vservo")
        .context(&context)
        .bind(host, port)
        .start()
        .await
        .map_err(|e| anyhow::anyhow!("starting the Foxglove WebSocket server on {addr}: {e}"))?;
    let bound = server.port();
    let sink = LiveSink {
        context,
        channels: Vec::new(),
    };
    let mut layout = Layout::live(sink);
    pump(&session, "the live view's queue", move |s| {
        let _keep = &server;
        if let Err(e) = layout.write(&s) {
            tracing::warn!(key = %s.key, "not shown live: {e:#}");
        }
    })
    .await?;
    Ok(bound)
}

/// Every sample under `vservo/**`, in order, to `handle` on a thread of its
/// own, behind a queue of at most 256 MiB (`what` names it when full), as
/// long as the session lasts.
pub(crate) async fn pump(
    session: &Session,
    what: &'static str,
    mut handle: impl FnMut(Sample) + Send + 'static,
) -> Result<()> {
    let (tx, rx) = std::sync::mpsc::channel::<Sample>();
    let budget = vservo_bus::Budget::new(what, 256 << 20);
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
        while let Ok(s) = rx.recv() {
            budget.release(s.cost());
            handle(s);
        }
    });
    Ok(())
}
