//! The server's settings and their defaults (the command line is in [`crate::cli`]).

use std::time::Duration;

use crate::log::LogLevel;

/// Default of `--poll-us`: long enough for a client to turn a reply into its next request.
pub const DEFAULT_POLL_US: u64 = 200;
/// Default of `--max-connections-per-peer`: half the default slots, so one address never holds them all.
pub const DEFAULT_MAX_CONNECTIONS_PER_PEER: usize = 32;
/// Largest `--poll-us`.
pub const MAX_POLL_US: u64 = 100_000;

/// Settings of the server; `Default` gives 127.0.0.1:8333, 1 MiB requests, 64 connections.
#[derive(Clone, Debug, PartialEq)]
pub struct ServerConfig {
    /// Address to bind (a name such as `localhost` is resolved).
    pub host: String,
    /// Port to bind; 0 picks a free port.
    pub port: u16,
    /// Largest accepted request in bytes; a larger one gets error 1000 and the connection closes.
    pub max_request_bytes: usize,
    /// A connection that sends nothing for this long is closed.
    pub idle_timeout: Duration,
    /// A request must be complete this long after its first byte, or it gets error 1000.
    pub request_timeout: Duration,
    /// Connections served at once; beyond that a new connection gets error 1000 ("server busy").
    pub max_connections: usize,
    /// Connections served at once from one peer address (beyond: "server busy").
    pub max_connections_per_peer: usize,
    /// `{"Kill":1}` stops the server (`--no-kill` turns it into error 1000).
    pub allow_kill: bool,
    /// Bound to a non-loopback address, accept Kill from non-loopback peers too.
    pub allow_remote_kill: bool,
    /// Verbosity of the stderr log.
    pub log_level: LogLevel,
    /// After a reply, wait this long for the next request by spinning instead of blocking (0: never).
    pub poll: Duration,
    /// Install SIGINT/SIGTERM handlers that stop the server (Unix).
    pub handle_signals: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            host: "127.0.0.1".to_string(),
            port: 8333,
            max_request_bytes: 1 << 20,
            idle_timeout: Duration::from_secs(300),
            request_timeout: Duration::from_secs(10),
            max_connections: 64,
            max_connections_per_peer: DEFAULT_MAX_CONNECTIONS_PER_PEER,
            allow_kill: true,
            allow_remote_kill: false,
            log_level: LogLevel::Info,
            poll: Duration::from_micros(DEFAULT_POLL_US),
            handle_signals: true,
        }
    }
}

impl ServerConfig {
    /// Whether a `Kill` from `peer` stops a server bound to `bound`; the refusal says why not.
    pub fn kill_allowed(
        &self,
        bound: std::net::IpAddr,
        peer: std::net::IpAddr,
    ) -> Result<(), String> {
        if !self.allow_kill {
            return Err("Kill is disabled on this server (--no-kill)".to_string());
        }
        if !bound.is_loopback() && !peer.is_loopback() && !self.allow_remote_kill {
            return Err(format!(
                "Kill from {peer} refused: the server listens on a non-loopback address and accepts \
                 Kill only from loopback peers unless started with --allow-remote-kill"
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::{IpAddr, Ipv4Addr, Ipv6Addr};

    #[test]
    fn kill_is_refused_when_disabled_and_from_remote_peers_of_an_exposed_server() {
        let local = IpAddr::V4(Ipv4Addr::LOCALHOST);
        let any = IpAddr::V4(Ipv4Addr::UNSPECIFIED);
        let remote = IpAddr::V4(Ipv4Addr::new(192, 168, 1, 7));
        let config = ServerConfig::default();
        assert!(config.kill_allowed(local, local).is_ok());
        assert!(config.kill_allowed(any, local).is_ok());
        assert!(config
            .kill_allowed(
                IpAddr::V6(Ipv6Addr::LOCALHOST),
                IpAddr::V6(Ipv6Addr::LOCALHOST)
            )
            .is_ok());
        let refused = config.kill_allowed(any, remote).expect_err("remote kill");
        assert!(refused.contains("--allow-remote-kill"), "{refused}");
        let open = ServerConfig {
            allow_remote_kill: true,
            ..ServerConfig::default()
        };
        assert!(open.kill_allowed(any, remote).is_ok());
        let no_kill = ServerConfig {
            allow_kill: false,
            allow_remote_kill: true,
            ..ServerConfig::default()
        };
        assert_eq!(
            no_kill.kill_allowed(local, local),
            Err("Kill is disabled on this server (--no-kill)".to_string())
        );
    }
}
