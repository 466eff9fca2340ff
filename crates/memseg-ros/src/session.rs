//! Opening the Zenoh session: from a config file (an explicit path, else `ZENOH_SESSION_CONFIG_URI`
//! as rmw_zenoh reads it), else a built-in loopback-only config; then `ZENOH_CONFIG_OVERRIDE`
//! (`key=value;key=value`, as rmw_zenoh) and the command line's endpoints on top.

use anyhow::{Context, Result, bail};
use std::path::PathBuf;
use zenoh::{Config, Session, Wait};

/// Where a local `rmw_zenohd` listens by default.
pub const DEFAULT_ROUTER: &str = "tcp/127.0.0.1:7447";

#[derive(Clone, Debug, Default)]
pub struct SessionOptions {
    /// A Zenoh JSON5 config file (takes precedence over `ZENOH_SESSION_CONFIG_URI`).
    pub config_file: Option<PathBuf>,
    /// Endpoints to connect to, replacing the config's (e.g. `tcp/192.168.1.10:7447`).
    pub connect: Vec<String>,
    /// Endpoints to listen on, replacing the config's.
    pub listen: Vec<String>,
}

/// The built-in config: a peer that talks only over TCP to exactly the given endpoints
/// (`memseg ros` uses a local router on 7447 and an ephemeral port on 127.0.0.1). Multicast
/// scouting and gossip are off, so it neither announces itself nor learns other addresses.
pub fn loopback_config(connect: &[String], listen: &[String]) -> Result<Config> {
    let text = format!(
        r#"{{
            mode: "peer",
            connect: {{ endpoints: {} }},
            listen: {{ endpoints: {} }},
            scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
        }}"#,
        endpoints_json(connect),
        endpoints_json(listen)
    );
    Config::from_json5(&text).map_err(|e| anyhow::anyhow!("built-in Zenoh config: {e}"))
}

fn endpoints_json(v: &[String]) -> String {
    let items: Vec<String> = v.iter().map(|e| format!("\"{e}\"")).collect();
    format!("[{}]", items.join(", "))
}

fn check_endpoints(v: &[String], what: &str) -> Result<()> {
    for e in v {
        if e.contains('"') || !e.contains('/') {
            bail!("--{what} {e}: expected a Zenoh endpoint such as tcp/127.0.0.1:7447");
        }
    }
    Ok(())
}

/// The config to open, and where it came from (for the log).
pub fn config(opts: &SessionOptions) -> Result<(Config, String)> {
    check_endpoints(&opts.connect, "connect")?;
    check_endpoints(&opts.listen, "listen")?;
    let file = opts.config_file.clone().or_else(|| {
        std::env::var_os("ZENOH_SESSION_CONFIG_URI")
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    });
    let (mut cfg, origin) = match &file {
        Some(path) => (
            Config::from_file(path)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("{}: cannot read Zenoh config", path.display()))?,
            path.display().to_string(),
        ),
        None => (
            loopback_config(&[DEFAULT_ROUTER.into()], &["tcp/127.0.0.1:0".into()])?,
            "built-in loopback config".to_string(),
        ),
    };
    if let Ok(pairs) = std::env::var("ZENOH_CONFIG_OVERRIDE") {
        for pair in pairs.split(';').filter(|p| !p.trim().is_empty()) {
            let (key, value) = pair
                .split_once('=')
                .with_context(|| format!("ZENOH_CONFIG_OVERRIDE: '{pair}' is not key=value"))?;
            cfg.insert_json5(key.trim(), value.trim())
                .map_err(|e| anyhow::anyhow!("ZENOH_CONFIG_OVERRIDE {key}: {e}"))?;
        }
    }
    if !opts.connect.is_empty() {
        cfg.insert_json5("connect/endpoints", &endpoints_json(&opts.connect))
            .map_err(|e| anyhow::anyhow!("--connect: {e}"))?;
    }
    if !opts.listen.is_empty() {
        cfg.insert_json5("listen/endpoints", &endpoints_json(&opts.listen))
            .map_err(|e| anyhow::anyhow!("--listen: {e}"))?;
    }
    Ok((cfg, origin))
}

/// Opens the session (this does not wait for the endpoints to connect: a peer retries in the
/// background, so the node may start before the router).
pub fn open(opts: &SessionOptions) -> Result<Session> {
    let (cfg, origin) = config(opts)?;
    open_config(cfg, &origin)
}

pub fn open_config(cfg: Config, origin: &str) -> Result<Session> {
    tracing::info!("opening Zenoh session ({origin})");
    zenoh::open(cfg)
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot open the Zenoh session ({origin}): {e}"))
}

/// A free TCP port on 127.0.0.1 (bound once and released: another process could take it in
/// between, which on loopback in a test or a benchmark is unlikely).
pub fn free_loopback_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Two loopback-only sessions connected to each other: the first listens on a free port of
/// 127.0.0.1, the second connects to it.
pub fn loopback_pair() -> Result<(Session, Session)> {
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port()?);
    let a = open_config(loopback_config(&[], std::slice::from_ref(&endpoint))?, &endpoint)?;
    let b = open_config(loopback_config(std::slice::from_ref(&endpoint), &[])?, &endpoint)?;
    Ok((a, b))
}
