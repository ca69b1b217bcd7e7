//! The accept loop: connection slots, a thread per connection, stop on `Kill` or a signal; and the
//! entry points `serve` and `run_main` of a server binary.

use std::io::{self, Write};
use std::net::{
    IpAddr, Ipv4Addr, Ipv6Addr, Shutdown, SocketAddr, TcpListener, TcpStream, ToSocketAddrs,
};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use atrgen_runtime::{Optimizer, ProblemFunctions, SolverError};

use crate::cli::{usage, CliAction};
use crate::config::ServerConfig;
use crate::connection::{
    close_with, connection_options, serve_connection, Buffers, Shared, MAX_REJECTING,
};
use crate::limits::{Slot, Slots};
use crate::log::{set_log_level, LogLevel};
use crate::protocol::{error_reply, ERROR_INVALID_REQUEST};
use crate::session::Solvers;
use crate::signals;
use crate::sockopt;

/// A bound server, not yet accepting; `local_addr` tells the port when it was 0.
pub struct Server {
    listener: TcpListener,
    config: ServerConfig,
    addr: SocketAddr,
}

impl Server {
    /// Binds `config.host:config.port`.
    pub fn bind(config: ServerConfig) -> io::Result<Server> {
        let addrs: Vec<SocketAddr> = (config.host.as_str(), config.port)
            .to_socket_addrs()
            .map_err(|e| {
                io::Error::new(
                    e.kind(),
                    format!("cannot resolve host '{}': {e}", config.host),
                )
            })?
            .collect();
        let listener = TcpListener::bind(&addrs[..]).map_err(|e| {
            io::Error::new(
                e.kind(),
                format!("cannot listen on {}:{}: {e}", config.host, config.port),
            )
        })?;
        let addr = listener.local_addr()?;
        Ok(Server {
            listener,
            config,
            addr,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Accepts connections until `Kill`, SIGINT or SIGTERM.
    pub fn run<P, F>(self, make_solver: F) -> io::Result<()>
    where
        P: ProblemFunctions + Send + 'static,
        F: Fn() -> Result<Optimizer<P>, SolverError> + Send + Sync + 'static,
    {
        set_log_level(self.config.log_level);
        let wake_ip = match self.addr.ip() {
            IpAddr::V4(ip) if ip.is_unspecified() => IpAddr::V4(Ipv4Addr::LOCALHOST),
            IpAddr::V6(ip) if ip.is_unspecified() => IpAddr::V6(Ipv6Addr::LOCALHOST),
            ip => ip,
        };
        // Set once here, the options reach every accepted connection (where the platform does that).
        let options_inherited =
            sockopt::set_on_listener(&self.listener, connection_options(&self.config)).is_ok();
        let shared = Arc::new(Shared {
            config: self.config.clone(),
            solvers: Solvers::new(Box::new(make_solver), self.config.max_connections),
            stop: AtomicBool::new(false),
            slots: Slots::new(
                self.config.max_connections,
                self.config.max_connections_per_peer,
            ),
            busy_requests: AtomicUsize::new(0),
            rejecting: AtomicUsize::new(0),
            wake_addr: SocketAddr::new(wake_ip, self.addr.port()),
            bound_ip: self.addr.ip(),
            accepting: AtomicUsize::new(0),
            options_inherited,
            main_thread: thread::current(),
        });
        if self.config.handle_signals {
            signals::install();
            let watcher = Arc::clone(&shared);
            thread::Builder::new()
                .name("signal-watch".to_string())
                .spawn(move || {
                    while !watcher.stop.load(Ordering::SeqCst) {
                        if signals::received() {
                            log!(LogLevel::Info, "signal received, stopping");
                            watcher.request_stop();
                            break;
                        }
                        thread::sleep(Duration::from_millis(20));
                    }
                })?;
        }
        log!(
            LogLevel::Info,
            "listening on {} (max {} connections, requests up to {} bytes)",
            self.addr,
            self.config.max_connections,
            self.config.max_request_bytes
        );
        let listener = Arc::new(self.listener);
        spawn_acceptor(&listener, &shared)?;
        // This thread only waits for the stop (`request_stop` unparks it); the connection threads
        // accept and serve.
        while !shared.stop.load(Ordering::SeqCst) {
            thread::park_timeout(Duration::from_secs(1));
        }
        // Give requests in flight a moment to finish; idle connections are simply dropped.
        let deadline = Instant::now() + Duration::from_secs(2);
        while shared.busy_requests.load(Ordering::SeqCst) > 0 && Instant::now() < deadline {
            thread::sleep(Duration::from_millis(5));
        }
        log!(LogLevel::Info, "stopped");
        Ok(())
    }
}

/// Starts one more connection thread (see [`accept_and_serve`]).
fn spawn_acceptor<P: ProblemFunctions + Send + 'static>(
    listener: &Arc<TcpListener>,
    shared: &Arc<Shared<P>>,
) -> io::Result<()> {
    let (listener, shared) = (Arc::clone(listener), Arc::clone(shared));
    thread::Builder::new()
        .name("connection".to_string())
        .spawn(move || accept_and_serve(&listener, &shared))
        .map(|_| ())
}

/// A connection thread: waits in `accept` itself, serves the connection it gets, and goes back to
/// `accept`. Idle threads all wait in `accept` and the kernel wakes one per connection, so a
/// connection costs one wake-up, as with a single-threaded server, not an accept wake-up plus a
/// hand-over to another thread (each 50-100 us on a virtual machine). A thread that takes a
/// connection while no other is waiting starts one more, so accepting never stops; there are at most
/// about `--max-connections` + 1 of them, as many as were ever busy at once. Each keeps its buffers
/// from one connection to the next.
fn accept_and_serve<P: ProblemFunctions + Send + 'static>(
    listener: &Arc<TcpListener>,
    shared: &Arc<Shared<P>>,
) {
    let mut buffers = Buffers::new();
    loop {
        shared.accepting.fetch_add(1, Ordering::SeqCst);
        let incoming = listener.accept();
        let others = shared.accepting.fetch_sub(1, Ordering::SeqCst) - 1;
        if shared.stop.load(Ordering::SeqCst) {
            // Pass the stop on to the next thread waiting in accept.
            if others > 0 {
                let _ = TcpStream::connect_timeout(&shared.wake_addr, Duration::from_millis(500));
            }
            return;
        }
        let (stream, peer_addr) = match incoming {
            Ok(accepted) => accepted,
            // The listener's read timeout (the idle timeout, inherited by connections) also ends
            // a long wait in accept: nothing happened, wait again.
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock
                        | io::ErrorKind::TimedOut
                        | io::ErrorKind::Interrupted
                ) =>
            {
                continue
            }
            Err(e) => {
                // E.g. out of file descriptors: back off instead of spinning.
                log!(LogLevel::Warn, "accept failed: {e}");
                thread::sleep(Duration::from_millis(10));
                continue;
            }
        };
        if others == 0 {
            if let Err(e) = spawn_acceptor(listener, shared) {
                log!(LogLevel::Error, "cannot start a connection thread: {e}");
            }
        }
        let peer = peer_addr.ip();
        if let Err(message) = shared.slots.try_take(peer) {
            reject(shared, stream, message);
            continue;
        }
        let mut slot = Slot::taken(&shared.slots, peer);
        // A panic outside the solver (caught in `answer`) ends only this connection.
        let _ = catch_unwind(AssertUnwindSafe(|| {
            serve_connection(stream, peer_addr, shared, &mut slot, &mut buffers)
        }));
        drop(slot);
    }
}

/// Answers "server busy" and closes. A few short-lived threads drain what the client sent, so the
/// reply is not lost to a reset; under a flood beyond that, reply and drop at once.
fn reject<P: ProblemFunctions + Send + 'static>(
    shared: &Arc<Shared<P>>,
    mut stream: TcpStream,
    message: String,
) {
    log!(LogLevel::Warn, "{message}");
    let _ = stream.set_write_timeout(Some(Duration::from_millis(100)));
    let mut reply = error_reply(ERROR_INVALID_REQUEST, message);
    reply.push(b'\n');
    if shared.rejecting.fetch_add(1, Ordering::SeqCst) < MAX_REJECTING {
        let reject_shared = Arc::clone(shared);
        let spawned = thread::Builder::new()
            .name("reject".to_string())
            .spawn(move || {
                close_with(&mut stream, &reply);
                reject_shared.rejecting.fetch_sub(1, Ordering::SeqCst);
            });
        if spawned.is_err() {
            shared.rejecting.fetch_sub(1, Ordering::SeqCst);
        }
    } else {
        shared.rejecting.fetch_sub(1, Ordering::SeqCst);
        let _ = stream.write_all(&reply);
        let _ = stream.shutdown(Shutdown::Write);
    }
}

/// Checks that `host` resolves to at least one address (the port does not matter here).
pub(crate) fn resolve_host(host: &str) -> Result<(), String> {
    match (host, 0u16).to_socket_addrs().map(|mut addrs| addrs.next()) {
        Ok(Some(_)) => Ok(()),
        Ok(None) => {
            Err("it resolves to no address; expected an IP address or a host name".to_string())
        }
        Err(e) => Err(format!(
            "cannot resolve it ({e}); expected an IP address or a host name"
        )),
    }
}

/// Announces the bound address on stdout: the first line is `listening on HOST:PORT`, flushed.
fn announce(addr: SocketAddr) {
    let mut stdout = io::stdout().lock();
    if writeln!(stdout, "listening on {addr}")
        .and_then(|_| stdout.flush())
        .is_err()
    {
        log!(
            LogLevel::Warn,
            "could not write the bound address to stdout"
        );
    }
}

/// Binds, prints `listening on HOST:PORT` as the first stdout line, and serves until stopped.
pub fn serve<P: ProblemFunctions + Send + 'static>(
    config: ServerConfig,
    make_solver: impl Fn() -> Optimizer<P> + Send + Sync + 'static,
) -> io::Result<()> {
    serve_fallible(config, move || Ok(make_solver()))
}

/// As [`serve`], for a solver whose construction can fail (the failure is error 2000 on `Run`).
pub fn serve_fallible<P, F>(config: ServerConfig, make_solver: F) -> io::Result<()>
where
    P: ProblemFunctions + Send + 'static,
    F: Fn() -> Result<Optimizer<P>, SolverError> + Send + Sync + 'static,
{
    let server = Server::bind(config)?;
    announce(server.local_addr());
    server.run(make_solver)
}

/// The whole `main` of a server binary: parse arguments (bad ones exit 2), check that a solver can be
/// built (exit 1 if not), serve until stopped (exit 0).
pub fn run_main<P, F>(make_solver: F) -> ExitCode
where
    P: ProblemFunctions + Send + 'static,
    F: Fn() -> Result<Optimizer<P>, SolverError> + Send + Sync + 'static,
{
    let mut args = std::env::args();
    let program = args.next().unwrap_or_else(|| "server".to_string());
    let config = match ServerConfig::from_args(args) {
        Ok(CliAction::Serve(config)) => config,
        Ok(CliAction::Help) => {
            let _ = write!(io::stdout().lock(), "{}", usage(&program));
            return ExitCode::SUCCESS;
        }
        Err(message) => {
            let _ = writeln!(
                io::stderr().lock(),
                "{program}: {message}\n{}",
                usage(&program)
            );
            return ExitCode::from(2);
        }
    };
    // A host that names no address is a bad argument (exit 2); failing to bind it is not.
    if let Err(reason) = resolve_host(&config.host) {
        let _ = writeln!(
            io::stderr().lock(),
            "{program}: invalid value '{}' for --host: {reason}\n{}",
            config.host,
            usage(&program)
        );
        return ExitCode::from(2);
    }
    set_log_level(config.log_level);
    if let Err(e) = make_solver() {
        log!(LogLevel::Error, "cannot create the solver: {e}");
        return ExitCode::from(1);
    }
    match serve_fallible(config, make_solver) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            log!(LogLevel::Error, "{e}");
            ExitCode::from(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use atrgen_runtime::constraints::{BallInf, NoConstraints};
    use atrgen_runtime::{AlmSets, Dimensions, Settings};
    use serde_json::Value;
    use std::io::Read;
    use std::net::TcpStream;

    /// f = (u0 - p0)² + (u1 - p1)², one ALM row F1 = u0 + u1 in a box that never binds; p2 < 0 makes
    /// the cost fail and p2 = 99 makes it panic.
    pub(crate) struct Toy;

    impl ProblemFunctions for Toy {
        fn dimensions(&self) -> Dimensions {
            Dimensions {
                n_u: 2,
                n_p: 3,
                n_f1: 1,
                n_f2: 0,
            }
        }
        fn constraints(
            &mut self,
            u: &[f64],
            _: &[f64],
            f1: &mut [f64],
            _: &mut [f64],
        ) -> Result<(), SolverError> {
            f1[0] = u[0] + u[1];
            Ok(())
        }
        fn cost_gradient(
            &mut self,
            u: &[f64],
            p: &[f64],
            w1: &[f64],
            _: &[f64],
            grad: &mut [f64],
        ) -> Result<f64, SolverError> {
            if p[2] < 0.0 {
                return Err(SolverError::NotFiniteComputation { what: "toy cost" });
            }
            if p[2] == 99.0 {
                panic!("toy solver panics on purpose");
            }
            grad[0] = 2.0 * (u[0] - p[0]) + w1[0];
            grad[1] = 2.0 * (u[1] - p[1]) + w1[0];
            Ok((u[0] - p[0]).powi(2) + (u[1] - p[1]).powi(2))
        }
    }

    pub(crate) fn toy() -> Result<Optimizer<Toy>, SolverError> {
        let sets = AlmSets {
            c: Box::new(BallInf::new(None, 1e3)?),
            y: Box::new(BallInf::new(None, 1e6)?),
        };
        Optimizer::new(
            Toy,
            Box::new(NoConstraints::new()),
            Some(sets),
            Settings::default(),
        )
    }

    #[test]
    fn a_host_that_names_no_address_is_rejected() {
        assert!(resolve_host("127.0.0.1").is_ok());
        assert!(resolve_host("::1").is_ok());
        let reason = resolve_host("no such host.invalid").expect_err("must not resolve");
        assert!(
            reason.contains("expected an IP address or a host name"),
            "{reason}"
        );
    }

    fn request(stream: &mut TcpStream, line: &str) -> Value {
        let mut text = line.to_string();
        text.push('\n');
        stream.write_all(text.as_bytes()).expect("send");
        let mut reply = Vec::new();
        let mut byte = [0u8; 1];
        while stream.read(&mut byte).expect("receive") == 1 && byte[0] != b'\n' {
            reply.push(byte[0]);
        }
        serde_json::from_slice(&reply).expect("reply is JSON")
    }

    #[test]
    fn serves_line_mode_with_warm_start_and_one_shot() {
        let server = Server::bind(ServerConfig {
            port: 0,
            handle_signals: false,
            log_level: LogLevel::Error,
            ..ServerConfig::default()
        })
        .expect("bind");
        let addr = server.local_addr();
        let handle = thread::spawn(move || server.run(toy));

        let mut line = TcpStream::connect(addr).expect("connect");
        assert_eq!(
            request(&mut line, r#"{"Ping":1}"#),
            serde_json::json!({"Pong":1})
        );
        let first = request(&mut line, r#"{"Run":{"parameter":[1,2,0]}}"#);
        let second = request(&mut line, r#"{"Run":{"parameter":[1,2,0]}}"#);
        assert!(first["num_inner_iterations"].as_u64() > second["num_inner_iterations"].as_u64());
        assert_eq!(first["exit_status"], "Converged");
        let solution = first["solution"].as_array().expect("solution");
        assert!(
            (solution[0].as_f64().unwrap_or(0.0) - 1.0).abs() < 1e-3,
            "{first}"
        );
        assert!(
            (solution[1].as_f64().unwrap_or(0.0) - 2.0).abs() < 1e-3,
            "{first}"
        );
        // The cold start given explicitly repeats the first solve exactly.
        let explicit = request(
            &mut line,
            r#"{"Run":{"parameter":[1,2,0],"initial_guess":[0,0],"initial_lagrange_multipliers":[0],"initial_penalty":1}}"#,
        );
        for field in [
            "num_inner_iterations",
            "solution",
            "lagrange_multipliers",
            "penalty",
        ] {
            assert_eq!(explicit[field], first[field], "{field}");
        }
        for (body, code) in [
            (r#"{"Run":{"parameter":[1]}}"#, 3003),
            (r#"{"Run":{"parameter":[1,2,0],"initial_guess":[1]}}"#, 1600),
            (
                r#"{"Run":{"parameter":[1,2,0],"initial_lagrange_multipliers":[]}}"#,
                1700,
            ),
            (r#"{"Run":{"parameter":[1,2,-1]}}"#, 2000),
            ("{oops", 1000),
            ("42", 1000),
            (
                r#"{"Run":{"parameter":[1,2,0]},"Run":{"parameter":[1,2,0]}}"#,
                1000,
            ),
        ] {
            let reply = request(&mut line, body);
            assert_eq!(reply["type"], "Error");
            assert_eq!(reply["code"], code, "{body} -> {reply}");
        }
        assert_eq!(
            request(&mut line, r#"{"Run":{"parameter":[1,2,0]}}"#)["exit_status"],
            "Converged"
        );

        let mut one_shot = TcpStream::connect(addr).expect("connect");
        one_shot.write_all(br#"{"Ping":1}"#).expect("send");
        one_shot.shutdown(Shutdown::Write).expect("half-close");
        let mut text = String::new();
        one_shot.read_to_string(&mut text).expect("receive");
        assert_eq!(text, r#"{"Pong":1}"#);

        let mut kill = TcpStream::connect(addr).expect("connect");
        kill.write_all(b"{\"Kill\":1}\n").expect("send");
        handle
            .join()
            .expect("server thread")
            .expect("server result");
    }

    fn start(
        make: fn() -> Result<Optimizer<Toy>, SolverError>,
    ) -> (SocketAddr, thread::JoinHandle<io::Result<()>>) {
        let server = Server::bind(ServerConfig {
            port: 0,
            handle_signals: false,
            log_level: LogLevel::Error,
            ..ServerConfig::default()
        })
        .expect("bind");
        let addr = server.local_addr();
        (addr, thread::spawn(move || server.run(make)))
    }

    fn kill(addr: SocketAddr, handle: thread::JoinHandle<io::Result<()>>) {
        let mut kill = TcpStream::connect(addr).expect("connect");
        kill.write_all(b"{\"Kill\":1}\n").expect("send");
        handle
            .join()
            .expect("server thread")
            .expect("server result");
    }

    #[test]
    fn a_panicking_solver_is_answered_with_2000_and_rebuilt() {
        let (addr, handle) = start(toy);
        let mut line = TcpStream::connect(addr).expect("connect");
        let warm = request(&mut line, r#"{"Run":{"parameter":[1,2,0]}}"#);
        let reply = request(&mut line, r#"{"Run":{"parameter":[1,2,99]}}"#);
        assert_eq!(reply["code"], 2000);
        assert_eq!(
            reply["message"],
            "solver failed: internal panic (the connection's solver was reset)"
        );
        // A fresh solver, no warm start: the same iterations as the very first Run.
        let after = request(&mut line, r#"{"Run":{"parameter":[1,2,0]}}"#);
        assert_eq!(after["num_inner_iterations"], warm["num_inner_iterations"]);
        kill(addr, handle);
    }

    #[test]
    fn a_solver_that_cannot_be_built_is_answered_with_2000() {
        fn broken() -> Result<Optimizer<Toy>, SolverError> {
            Err(SolverError::InvalidSettings {
                field: "tolerance",
                value: -1.0,
                expected: "> 0",
            })
        }
        let (addr, handle) = start(broken);
        let mut line = TcpStream::connect(addr).expect("connect");
        let reply = request(&mut line, r#"{"Run":{"parameter":[1,2,0]}}"#);
        assert_eq!(reply["code"], 2000);
        let message = reply["message"].as_str().unwrap_or_default();
        assert!(
            message.starts_with("could not create the solver: "),
            "{message}"
        );
        assert_eq!(
            request(&mut line, r#"{"Ping":1}"#),
            serde_json::json!({"Pong":1})
        );
        kill(addr, handle);
    }

    fn one_shot(addr: SocketAddr, text: &str) -> Value {
        let mut stream = TcpStream::connect(addr).expect("connect");
        stream.write_all(text.as_bytes()).expect("send");
        stream.shutdown(Shutdown::Write).expect("half-close");
        let mut reply = String::new();
        stream.read_to_string(&mut reply).expect("receive");
        serde_json::from_str(&reply).expect("reply is JSON")
    }

    #[test]
    fn connection_threads_reuse_buffers_without_carrying_bytes_and_outlive_accept_timeouts() {
        // The idle timeout is also the listener's read timeout (inherited by connections), so
        // accept itself times out every 100 ms here.
        let server = Server::bind(ServerConfig {
            port: 0,
            handle_signals: false,
            log_level: LogLevel::Error,
            idle_timeout: Duration::from_millis(100),
            max_connections: 1,
            ..ServerConfig::default()
        })
        .expect("bind");
        let addr = server.local_addr();
        let handle = thread::spawn(move || server.run(toy));
        // A document cut short by the end of the stream leaves bytes in the thread's buffers...
        let cut = one_shot(addr, r#"{"Run":{"parameter":[1,2,"#);
        assert_eq!(cut["code"], 1000, "{cut}");
        let timeless = |mut reply: Value| {
            reply
                .as_object_mut()
                .map(|fields| fields.remove("solve_time_ms"));
            reply
        };
        let run = timeless(one_shot(addr, r#"{"Run":{"parameter":[1,2,0]}}"#));
        assert_eq!(run["exit_status"], "Converged");
        // ...and accept timed out a few times before the next connections.
        thread::sleep(Duration::from_millis(350));
        for _ in 0..3 {
            assert_eq!(
                one_shot(addr, r#"{"Ping":1}"#),
                serde_json::json!({"Pong":1})
            );
            let again = timeless(one_shot(addr, r#"{"Run":{"parameter":[1,2,0]}}"#));
            assert_eq!(again, run);
        }
        // The inherited idle timeout closes a silent connection (the client's own timeout only
        // guards against a hang), and its slot, the only one, is free again afterwards.
        let mut silent = TcpStream::connect(addr).expect("connect");
        silent
            .set_read_timeout(Some(Duration::from_secs(20)))
            .expect("timeout");
        let mut rest = Vec::new();
        silent.read_to_end(&mut rest).expect("closed by the server");
        assert!(rest.is_empty());
        let mut reply = None;
        for _ in 0..200 {
            let answer = one_shot(addr, r#"{"Ping":1}"#);
            if answer.get("Pong").is_some() {
                reply = Some(answer);
                break;
            }
            thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(reply, Some(serde_json::json!({"Pong":1})));
        kill(addr, handle);
    }

    #[test]
    fn a_closed_connections_solver_serves_the_next_connection_cold() {
        static BUILT: AtomicUsize = AtomicUsize::new(0);
        fn counted() -> Result<Optimizer<Toy>, SolverError> {
            BUILT.fetch_add(1, Ordering::SeqCst);
            toy()
        }
        let (addr, handle) = start(counted);
        let run = r#"{"Run":{"parameter":[1,2,0]}}"#;
        let first = one_shot(addr, run);
        // A warm connection in between leaves nothing behind in the solver it hands back.
        let mut line = TcpStream::connect(addr).expect("connect");
        request(&mut line, r#"{"Run":{"parameter":[3,-1,0]}}"#);
        request(&mut line, r#"{"Run":{"parameter":[3,-1,0]}}"#);
        drop(line);
        thread::sleep(Duration::from_millis(50));
        let second = one_shot(addr, run);
        for field in [
            "num_inner_iterations",
            "solution",
            "lagrange_multipliers",
            "penalty",
            "cost",
        ] {
            assert_eq!(first[field], second[field], "{field}");
        }
        assert!(
            BUILT.load(Ordering::SeqCst) <= 2,
            "{}",
            BUILT.load(Ordering::SeqCst)
        );
        kill(addr, handle);
    }
}
