//! The server's settings and their defaults (the command line is in [`crate::cli`]).

use std::time::Duration;

use crate::log::LogLevel;

/// Default of `--poll-us`: long enough for a client to turn a reply into its next request.
pub const DEFAULT_POLL_US: u64 = 200;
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
            log_level: LogLevel::Info,
            poll: Duration::from_micros(DEFAULT_POLL_US),
            handle_signals: true,
        }
    }
}
