//! One connection: reading requests, answering them in order, timeouts, and closing so the last reply
//! is not lost.
//!
//! One port serves two forms of the same protocol:
//! - **one-shot** (Optimization Engine): the client sends one JSON document without a trailing newline,
//!   half-closes its side, and reads one reply document until the server closes the connection;
//! - **persistent line mode**: every request is one line of JSON (ended by `\n`), every reply one line, in
//!   order, and the connection stays open.

use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use atrgen_runtime::ProblemFunctions;

use crate::config::ServerConfig;
use crate::limits::Slot;
use crate::log::LogLevel;
use crate::protocol::{
    error_reply, parse_request, solver_failed, write_error, Request, ERROR_INVALID_REQUEST,
};
use crate::session::{MakeSolver, Session};

/// At most this many "server busy" replies are drained at once.
pub(crate) const MAX_REJECTING: usize = 16;

/// State shared by the accept loop and the connection threads.
pub(crate) struct Shared<P: ProblemFunctions> {
    pub(crate) config: ServerConfig,
    pub(crate) make_solver: Box<MakeSolver<P>>,
    pub(crate) stop: AtomicBool,
    pub(crate) active_connections: AtomicUsize,
    pub(crate) busy_requests: AtomicUsize,
    /// Threads answering "server busy" at the moment.
    pub(crate) rejecting: AtomicUsize,
    pub(crate) wake_addr: SocketAddr,
}

impl<P: ProblemFunctions> Shared<P> {
    pub(crate) fn request_stop(&self) {
        if !self.stop.swap(true, Ordering::SeqCst) {
            // Wake the blocking accept() so the loop sees the flag at once.
            let _ = TcpStream::connect_timeout(&self.wake_addr, Duration::from_millis(500));
        }
    }
}

/// What a connection does after a reply.
#[derive(PartialEq)]
enum After {
    Continue,
    Stop,
}

/// Parses and answers one request; the reply (if any) is appended to `out`.
fn answer<P: ProblemFunctions>(
    bytes: &[u8],
    session: &mut Session<P>,
    shared: &Shared<P>,
    peer: &str,
    out: &mut Vec<u8>,
) -> After {
    let started = Instant::now();
    let request = match parse_request(bytes) {
        Ok(request) => request,
        Err(error) => {
            log!(
                LogLevel::Warn,
                "{peer}: rejected request: [{}] {}",
                error.code,
                error.message
            );
            write_error(out, &error);
            return After::Continue;
        }
    };
    match request {
        Request::Ping => {
            out.extend_from_slice(b"{\"Pong\":1}");
            After::Continue
        }
        Request::Kill => {
            log!(LogLevel::Info, "{peer}: Kill received, stopping");
            After::Stop
        }
        Request::Run(run) => {
            let mark = out.len();
            let result = catch_unwind(AssertUnwindSafe(|| {
                session.run(&run, shared.make_solver.as_ref(), out)
            }));
            match result {
                Ok(Ok(())) => {
                    log!(
                        LogLevel::Debug,
                        "{peer}: Run answered in {:.3} ms",
                        started.elapsed().as_secs_f64() * 1000.0
                    );
                }
                Ok(Err(error)) => {
                    log!(
                        LogLevel::Warn,
                        "{peer}: Run failed: [{}] {}",
                        error.code,
                        error.message
                    );
                    out.truncate(mark);
                    write_error(out, &error);
                }
                Err(_) => {
                    // The solver may be half-updated: drop it and start afresh on the next Run.
                    log!(
                        LogLevel::Error,
                        "{peer}: the solver panicked; its state was reset"
                    );
                    session.reset();
                    out.truncate(mark);
                    write_error(
                        out,
                        &solver_failed(
                            "solver failed: internal panic (the connection's solver was reset)"
                                .to_string(),
                        ),
                    );
                }
            }
            After::Continue
        }
    }
}

fn is_blank(bytes: &[u8]) -> bool {
    bytes.iter().all(|b| b.is_ascii_whitespace())
}

/// Sends a final reply, half-closes, and drains what the client still sends (bounded) so the kernel
/// does not reset the connection and discard the reply before the client has read it.
pub(crate) fn close_with(stream: &mut TcpStream, reply: &[u8]) {
    let _ = stream.write_all(reply);
    let _ = stream.flush();
    let _ = stream.shutdown(Shutdown::Write);
    let _ = stream.set_read_timeout(Some(Duration::from_millis(200)));
    let deadline = Instant::now() + Duration::from_secs(2);
    let mut sink = [0u8; 16 * 1024];
    let mut drained = 0usize;
    while Instant::now() < deadline && drained < (64 << 20) {
        match stream.read(&mut sink) {
            Ok(0) | Err(_) => break,
            Ok(n) => drained += n,
        }
    }
}

/// Reads without blocking for up to `poll`: the result of the first read that is not "would block", or
/// None when nothing came (or the socket cannot be switched), and the caller blocks as usual.
///
/// Blocking lets the CPU idle, and waking an idle CPU costs 50-100 us on a virtual machine, several
/// times a solve; a short spin after a reply catches the next request of a closed loop awake.
fn poll_read(
    stream: &mut TcpStream,
    chunk: &mut [u8],
    poll: Duration,
) -> Option<io::Result<usize>> {
    stream.set_nonblocking(true).ok()?;
    let started = Instant::now();
    let result = loop {
        match stream.read(chunk) {
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                if started.elapsed() >= poll {
                    break None;
                }
                std::hint::spin_loop();
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            other => break Some(other),
        }
    };
    if stream.set_nonblocking(false).is_err() {
        // A socket left non-blocking would turn the read timeouts into busy loops: give up on it.
        return Some(Err(io::Error::new(
            io::ErrorKind::Other,
            "could not switch the socket back to blocking",
        )));
    }
    result
}

/// Serves one connection until EOF, an error, a timeout, or a stop.
pub(crate) fn serve_connection<P: ProblemFunctions>(
    mut stream: TcpStream,
    shared: &Shared<P>,
    slot: &mut Slot<'_>,
) {
    serve_requests(&mut stream, shared, slot);
    slot.release();
    drop(stream);
}

/// The requests of one connection. Every way out frees the connection's slot before the socket is
/// closed: a client that has seen the close may connect again at once and must find the slot free.
fn serve_requests<P: ProblemFunctions>(
    stream: &mut TcpStream,
    shared: &Shared<P>,
    slot: &mut Slot<'_>,
) {
    let peer = stream
        .peer_addr()
        .map(|a| a.to_string())
        .unwrap_or_else(|_| "unknown peer".to_string());
    log!(LogLevel::Info, "{peer}: connected");
    let config = &shared.config;
    let _ = stream.set_nodelay(true);
    // A client that stops reading must not hold its thread forever.
    let _ = stream.set_write_timeout(Some(config.request_timeout));
    let mut session: Session<P> = Session::new();
    let mut buf: Vec<u8> = Vec::with_capacity(16 * 1024);
    let mut chunk = vec![0u8; 64 * 1024];
    let mut reply: Vec<u8> = Vec::with_capacity(16 * 1024);
    let mut scanned = 0usize; // bytes of `buf` known to hold no '\n'
    let mut pending_since: Option<Instant> = None;
    let mut current_timeout: Option<Duration> = None;
    let mut answered = false;
    loop {
        // Answer every complete line, in order.
        let mut start = 0usize;
        while let Some(pos) = buf[scanned..].iter().position(|&b| b == b'\n') {
            let end = scanned + pos;
            let line = &buf[start..end];
            scanned = end + 1;
            start = end + 1;
            if line.len() > config.max_request_bytes {
                let message = format!(
                    "request too large: {} bytes, the limit is {} bytes",
                    line.len(),
                    config.max_request_bytes
                );
                log!(LogLevel::Warn, "{peer}: {message}");
                let mut out = error_reply(ERROR_INVALID_REQUEST, message);
                out.push(b'\n');
                slot.release();
                close_with(stream, &out);
                return;
            }
            if is_blank(line) {
                continue;
            }
            reply.clear();
            shared.busy_requests.fetch_add(1, Ordering::SeqCst);
            let after = answer(line, &mut session, shared, &peer, &mut reply);
            shared.busy_requests.fetch_sub(1, Ordering::SeqCst);
            match after {
                After::Continue => {}
                After::Stop => {
                    shared.request_stop();
                    let _ = stream.shutdown(Shutdown::Both);
                    return;
                }
            }
            reply.push(b'\n');
            answered = true;
            if let Err(e) = stream.write_all(&reply) {
                log!(
                    LogLevel::Info,
                    "{peer}: could not send the reply ({e}); closing"
                );
                return;
            }
        }
        if start > 0 {
            buf.drain(..start);
        }
        // The rest of `buf` holds no newline.
        scanned = buf.len();
        if buf.len() > config.max_request_bytes {
            let message = format!(
                "request too large: at least {} bytes received without a newline or end of stream, \
                 the limit is {} bytes",
                buf.len(),
                config.max_request_bytes
            );
            log!(LogLevel::Warn, "{peer}: {message}");
            slot.release();
            close_with(stream, &error_reply(ERROR_INVALID_REQUEST, message));
            return;
        }
        if shared.stop.load(Ordering::SeqCst) {
            return;
        }
        // A pending partial request must complete within request_timeout of its first byte.
        let timeout = if is_blank(&buf) {
            pending_since = None;
            config.idle_timeout
        } else {
            let since = *pending_since.get_or_insert_with(Instant::now);
            config
                .request_timeout
                .saturating_sub(since.elapsed())
                .max(Duration::from_millis(1))
        };
        if current_timeout != Some(timeout) {
            let _ = stream.set_read_timeout(Some(timeout));
            current_timeout = Some(timeout);
        }
        // Right after a reply the next request of a closed loop is usually microseconds away.
        let polled = if answered && is_blank(&buf) && !config.poll.is_zero() {
            poll_read(stream, &mut chunk, config.poll)
        } else {
            None
        };
        answered = false;
        let received = match polled {
            Some(result) => result,
            None => stream.read(&mut chunk),
        };
        match received {
            Ok(0) => {
                if !is_blank(&buf) {
                    // One-shot form: a document without newline, then half-close. The slot is freed
                    // before the reply goes out: the client's next connection may follow its read.
                    reply.clear();
                    shared.busy_requests.fetch_add(1, Ordering::SeqCst);
                    let after = answer(&buf, &mut session, shared, &peer, &mut reply);
                    shared.busy_requests.fetch_sub(1, Ordering::SeqCst);
                    slot.release();
                    if after == After::Stop {
                        shared.request_stop();
                    } else {
                        let _ = stream.write_all(&reply);
                        let _ = stream.flush();
                    }
                }
                slot.release();
                let _ = stream.shutdown(Shutdown::Both);
                log!(LogLevel::Info, "{peer}: closed");
                return;
            }
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                if is_blank(&buf) {
                    log!(
                        LogLevel::Info,
                        "{peer}: idle for {:.1} s; closing",
                        config.idle_timeout.as_secs_f64()
                    );
                    slot.release();
                    let _ = stream.shutdown(Shutdown::Both);
                } else {
                    let message = format!(
                        "request timed out: {} bytes received without a newline or end of stream \
                         within {:.1} s; end a request with a newline (line mode) or half-close \
                         after it (one-shot)",
                        buf.len(),
                        config.request_timeout.as_secs_f64()
                    );
                    log!(LogLevel::Warn, "{peer}: {message}");
                    slot.release();
                    close_with(stream, &error_reply(ERROR_INVALID_REQUEST, message));
                }
                return;
            }
            Err(e) => {
                log!(LogLevel::Info, "{peer}: connection error ({e}); closing");
                return;
            }
        }
    }
}
