//! # atrgen_server
//!
//! Everything generic about serving an atrgen solver: the TCP/JSON server, wire-compatible with
//! Optimization Engine, and the workload replay of `NAME-bench`. A generated crate's binaries are a few
//! lines each: `atrgen_server::run_main(NAME::new_solver)` and
//! `atrgen_server::bench::run_main("NAME", NAME::solver_with_settings, NAME::default_settings())`.
//!
//! The server is generic over the runtime's own problem type: a connection owns an
//! [`atrgen_runtime::Optimizer<P>`], created on its first `Run`, so no state crosses connections; within a
//! connection the previous solution and multipliers (and, without F1, the penalty) warm-start the
//! next `Run` unless the request gives `initial_*` fields ([`session::warm_penalty`]).
//!
//! Modules: [`protocol`] (parsing and encoding, error codes), [`session`] (a connection's solver and warm
//! start, also the in-process Python bindings'), `connection` (framing, timeouts, closing), `server` (accept loop, connection limits, stop),
//! [`cli`] (the command line), [`config`] (settings and defaults), [`bench`] (workload replay).
#![deny(missing_docs)]

#[macro_use]
mod log;
pub mod bench;
pub mod cli;
pub mod config;
mod connection;
mod framing;
mod limits;
pub mod protocol;
mod server;
pub mod session;
mod signals;
mod sockopt;
mod validate;

pub use cli::{usage, CliAction};
pub use config::{ServerConfig, DEFAULT_MAX_CONNECTIONS_PER_PEER, DEFAULT_POLL_US, MAX_POLL_US};
pub use log::LogLevel;
pub use protocol::{parse_request, Request, RequestError, RunRequest};
pub use server::{run_main, serve, serve_fallible, Server};
pub use session::{MakeSolver, Session, SolveInputs, Solved, Solvers};
