//! One connection: reading requests, answering them in order, timeouts, and closing so the last reply
//! is not lost.
//!
//! One port serves two forms of the same protocol:
//! - **one-shot** (Optimization Engine): the client sends one JSON document without a trailing newline,
//!   half-closes its side, and reads one reply document until the server closes the connection;
//! - **persistent line mode**: every request is one line of JSON (ended by `\n`), every reply one line, in
//!   order, and the connection stays open.

use std::io::{self, Read, Write};
use std::net::{IpAddr, Shutdown, SocketAddr, TcpStream};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::thread::Thread;
use std::time::{Duration, Instant};

use atrgen_runtime::ProblemFunctions;

use crate::config::ServerConfig;
use crate::framing::{Framer, Step};
use crate::limits::{Slot, Slots};
use crate::log::LogLevel;
use crate::protocol::{
    certain_error, error_reply, parse_request, solver_failed, write_error, Request,
    ERROR_INVALID_REQUEST,
};
use crate::session::{Session, Solvers};
use crate::sockopt::{self, ConnectionOptions};

/// At most this many "server busy" replies are drained at once.
pub(crate) const MAX_REJECTING: usize = 16;

/// State shared by the accept loop and the connection threads.
pub(crate) struct Shared<P: ProblemFunctions> {
    pub(crate) config: ServerConfig,
    pub(crate) solvers: Solvers<P>,
    pub(crate) stop: AtomicBool,
    pub(crate) slots: Slots,
    pub(crate) busy_requests: AtomicUsize,
    /// Threads answering "server busy" at the moment.
    pub(crate) rejecting: AtomicUsize,
    pub(crate) wake_addr: SocketAddr,
    /// The address the server listens on (Kill from remote peers depends on it).
    pub(crate) bound_ip: IpAddr,
    /// Connection threads waiting in `accept`.
    pub(crate) accepting: AtomicUsize,
    /// Accepted connections already have the [`Shared::options`] (set on the listener, inherited).
    pub(crate) options_inherited: bool,
    /// The thread that waits for the stop (parked, not polling).
    pub(crate) main_thread: Thread,
}

impl<P: ProblemFunctions> Shared<P> {
    pub(crate) fn request_stop(&self) {
        if !self.stop.swap(true, Ordering::SeqCst) {
            self.main_thread.unpark();
            // Wake the blocking accept() so the loop sees the flag at once.
            let _ = TcpStream::connect_timeout(&self.wake_addr, Duration::from_millis(500));
        }
    }

    /// The options every connection starts with: the write timeout, and the idle timeout to read.
    pub(crate) fn options(&self) -> ConnectionOptions {
        connection_options(&self.config)
    }
}

/// The socket options of a new connection under `config`.
pub(crate) fn connection_options(config: &ServerConfig) -> ConnectionOptions {
    ConnectionOptions {
        write_timeout: config.request_timeout,
        read_timeout: whole_millis(config.idle_timeout),
    }
}

/// `d` rounded up to whole milliseconds (at least 1): a socket timeout never fires before its deadline,
/// and the same deadline gives the same value, so the socket's timeout is not reset on every read.
fn whole_millis(d: Duration) -> Duration {
    let millis = d.as_nanos().div_ceil(1_000_000).clamp(1, u64::MAX as u128) as u64;
    Duration::from_millis(millis)
}

/// A connection thread's buffers, kept from one connection to the next: a one-shot connection
/// allocates (and zeroes) nothing. Each is emptied before a connection starts and given back to its
/// initial size when a connection made it large, so an idle thread holds only these few KiB.
pub(crate) struct Buffers {
    chunk: Vec<u8>,
    doc: Vec<u8>,
    reply: Vec<u8>,
}

const CHUNK_BYTES: usize = 16 * 1024;
const DOC_BYTES: usize = 4 * 1024;
const REPLY_BYTES: usize = 16 * 1024;

impl Buffers {
    pub(crate) fn new() -> Self {
        Buffers {
            chunk: vec![0u8; CHUNK_BYTES],
            doc: Vec::with_capacity(DOC_BYTES),
            reply: Vec::with_capacity(REPLY_BYTES),
        }
    }

    /// Empty buffers of at most their initial size, for the next connection.
    fn tidy(&mut self) {
        reset_document(&mut self.doc);
        if self.reply.capacity() > 4 * REPLY_BYTES {
            self.reply = Vec::with_capacity(REPLY_BYTES);
        } else {
            self.reply.clear();
        }
    }
}

/// What a connection does after a reply.
#[derive(PartialEq)]
enum After {
    Continue,
    /// The request could not be parsed: the rest of its line is dropped.
    Refused,
    Stop,
}

/// Parses and answers one request; the reply (if any) is appended to `out`.
fn answer<P: ProblemFunctions>(
    bytes: &[u8],
    session: &mut Session<P>,
    shared: &Shared<P>,
    peer: SocketAddr,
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
            return After::Refused;
        }
    };
    match request {
        Request::Ping => {
            out.extend_from_slice(b"{\"Pong\":1}");
            After::Continue
        }
        Request::Kill => match shared.config.kill_allowed(shared.bound_ip, peer.ip()) {
            Ok(()) => {
                log!(LogLevel::Info, "{peer}: Kill received, stopping");
                After::Stop
            }
            Err(message) => {
                log!(LogLevel::Warn, "{peer}: {message}");
                write_error(out, &crate::protocol::invalid(message));
                After::Continue
            }
        },
        Request::Run(run) => {
            let mark = out.len();
            let result = catch_unwind(AssertUnwindSafe(|| session.run(&run, &shared.solvers, out)));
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
        return Some(Err(io::Error::other(
            "could not switch the socket back to blocking",
        )));
    }
    result
}

/// Serves one connection from `peer` until EOF, an error, a timeout, or a stop, with the
/// connection thread's `buffers` (emptied first: nothing of an earlier connection is read).
pub(crate) fn serve_connection<P: ProblemFunctions>(
    mut stream: TcpStream,
    peer: SocketAddr,
    shared: &Shared<P>,
    slot: &mut Slot<'_>,
    buffers: &mut Buffers,
) {
    buffers.tidy();
    let mut session: Session<P> = Session::new();
    serve_requests(&mut stream, peer, shared, slot, &mut session, buffers);
    session.close(&shared.solvers);
    slot.release();
    // Closed first: a one-shot reply waiting in the socket leaves with the close.
    drop(stream);
    buffers.tidy();
}

/// Where the request timeout and the idle timeout stand.
struct Clock {
    /// First byte of the request being received (whitespace beyond a document's line counts).
    pending_since: Option<Instant>,
    /// Last reply (or the connection's start): the idle timeout runs from here, not from the last byte.
    idle_since: Instant,
}

impl Clock {
    fn timeout(&self, config: &ServerConfig) -> Duration {
        let left = match self.pending_since {
            Some(since) => config.request_timeout.saturating_sub(since.elapsed()),
            None => config
                .idle_timeout
                .saturating_sub(self.idle_since.elapsed()),
        };
        whole_millis(left)
    }
}

/// Empties the document buffer, giving back the memory of a large one: a connection that sent one
/// large request should not keep its megabyte while it idles.
fn reset_document(doc: &mut Vec<u8>) {
    if doc.capacity() > EARLY_CHECK_BYTES {
        *doc = Vec::with_capacity(4 * 1024);
    } else {
        doc.clear();
    }
}

/// A document this long or longer is checked for a certain error each time it doubles, so a large
/// malformed request is refused (and dropped) early instead of buffered to the limit.
const EARLY_CHECK_BYTES: usize = 64 * 1024;

/// The requests of one connection. Every way out frees the connection's slot before the socket is
/// closed: a client that has seen the close may connect again at once and must find the slot free.
fn serve_requests<P: ProblemFunctions>(
    stream: &mut TcpStream,
    peer: SocketAddr,
    shared: &Shared<P>,
    slot: &mut Slot<'_>,
    session: &mut Session<P>,
    buffers: &mut Buffers,
) {
    log!(LogLevel::Info, "{peer}: connected");
    let config = &shared.config;
    // TCP_NODELAY, the write timeout (a client that stops reading must not hold its thread forever)
    // and the idle timeout: inherited from the listener where the platform does that.
    let options = shared.options();
    if !shared.options_inherited {
        sockopt::set_on_connection(stream, options);
    }
    let mut current_timeout: Option<Duration> = Some(options.read_timeout);
    let mut framer = Framer::default();
    let Buffers { chunk, doc, reply } = buffers;
    // A reply is held until the byte after its document shows the form: a newline (line mode, the
    // reply gets one), more data (sent with a newline), or the end of the stream (one-shot, sent as is).
    let mut held = false;
    let mut checked = 0usize;
    let mut clock = Clock {
        pending_since: None,
        idle_since: Instant::now(),
    };
    let mut answered = false;
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return;
        }
        let timeout = clock.timeout(config);
        if current_timeout != Some(timeout) {
            let _ = stream.set_read_timeout(Some(timeout));
            current_timeout = Some(timeout);
        }
        // Right after a reply the next request of a closed loop is usually microseconds away.
        let polled = if answered && !held && clock.pending_since.is_none() && !config.poll.is_zero()
        {
            poll_read(stream, chunk, config.poll)
        } else {
            None
        };
        answered = false;
        let received = match polled {
            Some(result) => result,
            None => stream.read(chunk),
        };
        let n = match received {
            Ok(0) => {
                // End of stream: the one-shot form. A document cut short is answered as it is.
                if framer.in_document() && !doc.is_empty() {
                    reply.clear();
                    shared.busy_requests.fetch_add(1, Ordering::SeqCst);
                    let after = answer(doc, session, shared, peer, reply);
                    shared.busy_requests.fetch_sub(1, Ordering::SeqCst);
                    if after == After::Stop {
                        shared.request_stop();
                        return;
                    }
                    held = true;
                }
                // The solver and the slot are freed before the reply goes out: the client's next
                // connection may follow its read.
                session.close(&shared.solvers);
                slot.release();
                if held {
                    let _ = sockopt::send_before_close(stream, reply);
                }
                // Everything the client sent has been read: dropping the socket sends the FIN
                // (no reset), with the reply, as a shutdown would, one system call less.
                log!(LogLevel::Info, "{peer}: closed");
                return;
            }
            Ok(n) => n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                if held {
                    // A document without newline, and the stream stays open: answer it as a line.
                    reply.push(b'\n');
                    held = false;
                    if stream.write_all(reply).is_err() {
                        return;
                    }
                    clock.idle_since = Instant::now();
                    continue;
                }
                if clock.pending_since.is_none() {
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
                        doc.len(),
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
        };
        let mut i = 0;
        while i < n {
            if framer.in_document() && !held {
                // The bulk of a document a run at a time: bytes the per-byte path below would only
                // append (no newline, not the last byte), up to where it checks the size.
                let quiet_until = config
                    .max_request_bytes
                    .min(EARLY_CHECK_BYTES.max(2 * checked) - 1);
                let limit = (n - i).min(quiet_until.saturating_sub(doc.len()));
                let run = framer.inside_run(&chunk[i..i + limit]);
                if run > 0 {
                    clock.pending_since.get_or_insert_with(Instant::now);
                    doc.extend_from_slice(&chunk[i..i + run]);
                    i += run;
                    continue;
                }
            }
            let b = chunk[i];
            i += 1;
            let step = framer.push(b);
            if held && (step != Step::Dropped || b == b'\n') {
                // The byte after a document: send its reply as a line.
                reply.push(b'\n');
                held = false;
                answered = true;
                if let Err(e) = stream.write_all(reply) {
                    log!(
                        LogLevel::Info,
                        "{peer}: could not send the reply ({e}); closing"
                    );
                    return;
                }
            }
            match step {
                Step::Dropped => {
                    if framer.skipping() {
                        clock.pending_since.get_or_insert_with(Instant::now);
                    } else if b == b'\n' && clock.pending_since.is_some() && doc.is_empty() {
                        // The end of a skipped line.
                        clock.pending_since = None;
                    }
                    continue;
                }
                Step::Waiting => {
                    clock.pending_since.get_or_insert_with(Instant::now);
                    continue;
                }
                Step::Inside | Step::InsideNewline | Step::Complete => {
                    clock.pending_since.get_or_insert_with(Instant::now);
                    doc.push(b);
                }
            }
            if doc.len() > config.max_request_bytes {
                let message = format!(
                    "request too large: at least {} bytes of one JSON document, the limit is {} bytes",
                    doc.len(),
                    config.max_request_bytes
                );
                log!(LogLevel::Warn, "{peer}: {message}");
                let mut out = error_reply(ERROR_INVALID_REQUEST, message);
                out.push(b'\n');
                slot.release();
                close_with(stream, &out);
                return;
            }
            let check = match step {
                Step::InsideNewline => doc.len() < EARLY_CHECK_BYTES || doc.len() >= 2 * checked,
                Step::Inside => doc.len() >= EARLY_CHECK_BYTES && doc.len() >= 2 * checked,
                _ => false,
            };
            if check {
                checked = doc.len();
                if let Some(error) = certain_error(doc) {
                    // Already wrong whatever follows: answer now, drop the rest of the line.
                    log!(
                        LogLevel::Warn,
                        "{peer}: rejected request: [{}] {}",
                        error.code,
                        error.message
                    );
                    reply.clear();
                    write_error(reply, &error);
                    reply.push(b'\n');
                    if stream.write_all(reply).is_err() {
                        return;
                    }
                    reset_document(doc);
                    checked = 0;
                    if b == b'\n' {
                        framer = Framer::default();
                        clock.pending_since = None;
                    } else {
                        framer.skip_line();
                    }
                    clock.idle_since = Instant::now();
                    answered = true;
                }
                continue;
            }
            if step != Step::Complete {
                continue;
            }
            reply.clear();
            shared.busy_requests.fetch_add(1, Ordering::SeqCst);
            let after = answer(doc, session, shared, peer, reply);
            shared.busy_requests.fetch_sub(1, Ordering::SeqCst);
            reset_document(doc);
            checked = 0;
            clock.pending_since = None;
            clock.idle_since = Instant::now();
            match after {
                After::Stop => {
                    shared.request_stop();
                    slot.release();
                    let _ = stream.shutdown(Shutdown::Both);
                    return;
                }
                // (A document that ended with its line has no rest of the line to drop.)
                After::Refused if b != b'\n' => framer.skip_line(),
                After::Refused | After::Continue => {}
            }
            if b == b'\n' {
                // A document that ended with its line (not an object or array): answer the line now.
                reply.push(b'\n');
                answered = true;
                if stream.write_all(reply).is_err() {
                    return;
                }
            } else {
                held = true;
            }
        }
    }
}
