//! `vservo router`: a Zenoh router for deployments whose processes cannot
//! all reach each other, in place of zenohd. It takes the common Zenoh
//! arguments (TLS and the access list too) and routes until SIGINT/SIGTERM.

use anyhow::{Context, Result};

pub fn run(zenoh: &vservo_bus::ZenohArgs) -> Result<()> {
    let mut args = zenoh.clone();
    if args.listen.is_empty() {
        args.listen = vec!["tcp/127.0.0.1:7447".into()];
    }
    let mut config = args.config()?;
    config
        .insert_json5("mode", "\"router\"")
        .map_err(|e| anyhow::anyhow!("Zenoh config mode = router: {e}"))?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let session = vservo_bus::open(config).await?;
        eprintln!(
            "vservo router: routing on {} (Ctrl-C stops)",
            args.listen.join(", ")
        );
        crate::up::shutdown().await?;
        session
            .close()
            .await
            .map_err(|e| anyhow::anyhow!("closing the Zenoh session: {e}"))
    })
}

/// `vservo router`'s arguments.
#[derive(clap::Args)]
pub(crate) struct RouterArgs {
    #[command(flatten)]
    pub(crate) zenoh: vservo_bus::ZenohArgs,
}

pub(crate) fn command(a: RouterArgs) -> anyhow::Result<()> {
    run(&a.zenoh)
}
