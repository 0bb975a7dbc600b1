//! `replica-ros2dds-bridge`: a Zenoh router with the ROS 2 DDS plugin linked in, i.e. what
//! the upstream `zenoh-bridge-ros2dds` binary runs (that binary is not published as a crate;
//! the plugin and the router library are, in the same version).
//!
//! It takes the subset of `zenoh-bridge-ros2dds`' flags that docker/compose.yaml and the
//! interop suite use, with the same meaning, so both run the one config file
//! (docker/zenoh-bridge-ros2dds.json5) the same way:
//!
//!   -c, --config FILE        Zenoh JSON5 config (with a `plugins.ros2dds` section)
//!   -m, --mode MODE          router | peer | client
//!   -l, --listen EP          listen endpoint (repeatable)
//!   -e, --connect EP         connect endpoint (repeatable)
//!   --no-multicast-scouting  no multicast scouting
//!   -n, --namespace NS       the bridge's ROS namespace (`/cell1`)
//!   -d, --domain ID          DDS domain (default: $ROS_DOMAIN_ID, else 0)

use zenoh::{
    config::Config,
    internal::{plugins::PluginsManager, runtime::RuntimeBuilder},
};

fn fail(msg: &str) -> ! {
    eprintln!("replica-ros2dds-bridge: error: {msg}");
    std::process::exit(2);
}

fn set(config: &mut Config, key: &str, json: &str) {
    if let Err(e) = config.insert_json5(key, json) {
        fail(&format!("setting {key} = {json}: {e}"));
    }
}

/// A JSON string literal (the values here are endpoints, modes and ROS names).
fn quoted(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => out.push_str(&format!("\\u{:04x}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

fn parse_args() -> Config {
    let mut args = std::env::args().skip(1);
    let mut config_file: Option<String> = None;
    let mut mode: Option<String> = None;
    let mut listen: Vec<String> = Vec::new();
    let mut connect: Vec<String> = Vec::new();
    let mut no_multicast = false;
    let mut namespace: Option<String> = None;
    let mut domain: Option<String> = None;
    while let Some(flag) = args.next() {
        let mut value = |name: &str| {
            args.next()
                .unwrap_or_else(|| fail(&format!("{name} needs a value")))
        };
        match flag.as_str() {
            "-c" | "--config" => config_file = Some(value("--config")),
            "-m" | "--mode" => mode = Some(value("--mode")),
            "-l" | "--listen" => listen.push(value("--listen")),
            "-e" | "--connect" => connect.push(value("--connect")),
            "--no-multicast-scouting" => no_multicast = true,
            "-n" | "--namespace" => namespace = Some(value("--namespace")),
            "-d" | "--domain" => domain = Some(value("--domain")),
            other => fail(&format!(
                "unknown argument '{other}' (see the header of interop/bridge/src/main.rs)"
            )),
        }
    }
    let mut config = match &config_file {
        Some(path) => Config::from_file(path).unwrap_or_else(|e| fail(&format!("{path}: {e}"))),
        None => Config::default(),
    };
    set(&mut config, "mode", &quoted(mode.as_deref().unwrap_or("router")));
    let list = |eps: &[String]| {
        format!(
            "[{}]",
            eps.iter().map(|e| quoted(e)).collect::<Vec<_>>().join(",")
        )
    };
    if !listen.is_empty() {
        set(&mut config, "listen/endpoints", &list(&listen));
    }
    if !connect.is_empty() {
        set(&mut config, "connect/endpoints", &list(&connect));
    }
    if no_multicast {
        set(&mut config, "scouting/multicast/enabled", "false");
    }
    if let Some(ns) = namespace {
        set(&mut config, "plugins/ros2dds/namespace", &quoted(&ns));
    }
    if let Some(d) = domain {
        let id: u32 = d
            .parse()
            .unwrap_or_else(|_| fail(&format!("--domain: '{d}' is not a DDS domain id")));
        set(&mut config, "plugins/ros2dds/domain", &id.to_string());
    }
    // As the upstream bridge does: timestamps on publications (the plugin's publication
    // caches for TRANSIENT_LOCAL topics need them), plugin loading on, and the admin space
    // the plugin reports its routes in.
    set(&mut config, "timestamping/enabled", "true");
    set(&mut config, "plugins_loading/enabled", "true");
    set(&mut config, "adminspace/enabled", "true");
    config
}

#[tokio::main]
async fn main() {
    zenoh::init_log_from_env_or("z=warn");
    let config = parse_args();

    let mut plugins = PluginsManager::static_plugins_only();
    plugins.declare_static_plugin::<zenoh_plugin_ros2dds::ROS2Plugin, &str>("ros2dds", true);

    let mut runtime = match RuntimeBuilder::new(config).plugins_manager(plugins).build().await {
        Ok(runtime) => runtime,
        Err(e) => fail(&format!("building the router: {e}")),
    };
    if let Err(e) = runtime.start().await {
        fail(&format!("starting the router: {e}"));
    }
    // The line launchers wait for; stdout is a pipe there, so flush it.
    println!("replica-ros2dds-bridge: ready");
    let _ = std::io::Write::flush(&mut std::io::stdout());
    futures::future::pending::<()>().await;
}
