//! The socket calls of a one-shot connection beyond std's: the options every connection needs
//! (TCP_NODELAY, the write timeout, the first read timeout) set once on the listening socket, where
//! the platform hands them on to accepted connections, so a connection costs no `setsockopt` of its
//! own; and the last reply sent so that it leaves with the close.
//!
//! Linux copies a listening socket's options into each connection it accepts (`sk_clone_lock`);
//! `inherited_options_reach_accepted_connections` below checks exactly that on the machine running
//! the tests. Elsewhere every accepted connection sets them itself, as before.

use std::io;
use std::net::{TcpListener, TcpStream};
use std::time::Duration;

/// The options of one connection.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct ConnectionOptions {
    /// `SO_SNDTIMEO`: a client that stops reading must not hold its thread forever.
    pub(crate) write_timeout: Duration,
    /// `SO_RCVTIMEO` until the connection changes it: the idle timeout.
    pub(crate) read_timeout: Duration,
}

/// Whether accepted connections inherit the listener's options on this platform: what the test
/// expects of `set_on_listener`.
#[cfg(test)]
const INHERITED: bool = cfg!(target_os = "linux");

/// Sets `options` and TCP_NODELAY on the listener when connections inherit them; a failure is
/// returned (the caller then sets them per connection).
pub(crate) fn set_on_listener(
    listener: &TcpListener,
    options: ConnectionOptions,
) -> io::Result<()> {
    imp::set_on_listener(listener, options)
}

/// Sends the last bytes of a connection that is closed right after: on Linux with `MSG_MORE`, so
/// they wait in the socket and the close sends them with the FIN, in one segment. The client then
/// wakes once, to the reply and the end of the stream together, instead of once for the reply and
/// again for the FIN that follows a moment later. Elsewhere a plain `write_all`.
pub(crate) fn send_before_close(stream: &mut TcpStream, bytes: &[u8]) -> io::Result<()> {
    imp::send_before_close(stream, bytes)
}

/// Sets `options` and TCP_NODELAY on one accepted connection (where they are not inherited).
pub(crate) fn set_on_connection(stream: &TcpStream, options: ConnectionOptions) {
    let _ = stream.set_nodelay(true);
    let _ = stream.set_write_timeout(Some(options.write_timeout));
    let _ = stream.set_read_timeout(Some(options.read_timeout));
}

#[cfg(target_os = "linux")]
mod imp {
    use super::ConnectionOptions;
    use std::io::{self, Write};
    use std::net::{TcpListener, TcpStream};
    use std::os::fd::AsRawFd;
    use std::time::Duration;

    /// The result of a libc call that returns -1 and sets `errno` when it fails.
    fn os_result(rc: isize) -> io::Result<usize> {
        usize::try_from(rc).map_err(|_| io::Error::last_os_error())
    }

    /// A connection whose writes are sent with `MSG_MORE`; std's `write_all` on it retries the
    /// short and the interrupted sends.
    struct SendMore<'a>(&'a TcpStream);

    impl Write for SendMore<'_> {
        fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
            // SAFETY: `bytes` is a live slice of `bytes.len()` bytes for the duration of the call.
            os_result(unsafe {
                libc::send(
                    self.0.as_raw_fd(),
                    bytes.as_ptr().cast(),
                    bytes.len(),
                    libc::MSG_MORE | libc::MSG_NOSIGNAL,
                )
            })
        }

        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    pub(super) fn send_before_close(stream: &mut TcpStream, bytes: &[u8]) -> io::Result<()> {
        SendMore(stream).write_all(bytes)
    }

    fn set<T>(
        listener: &TcpListener,
        level: libc::c_int,
        name: libc::c_int,
        value: &T,
    ) -> io::Result<()> {
        // SAFETY: `value` points to a live T of the size given, for the duration of the call.
        let rc = unsafe {
            libc::setsockopt(
                listener.as_raw_fd(),
                level,
                name,
                (value as *const T).cast(),
                size_of::<T>() as libc::socklen_t,
            )
        };
        os_result(rc as isize).map(drop)
    }

    fn timeval(duration: Duration) -> libc::timeval {
        // Durations are bounded by the command line (hours at most), far inside a 32-bit `time_t`.
        libc::timeval {
            tv_sec: duration.as_secs().min(i32::MAX as u64) as libc::time_t,
            tv_usec: duration.subsec_micros() as libc::suseconds_t,
        }
    }

    pub(super) fn set_on_listener(
        listener: &TcpListener,
        options: ConnectionOptions,
    ) -> io::Result<()> {
        set(
            listener,
            libc::IPPROTO_TCP,
            libc::TCP_NODELAY,
            &(1 as libc::c_int),
        )?;
        set(
            listener,
            libc::SOL_SOCKET,
            libc::SO_SNDTIMEO,
            &timeval(options.write_timeout),
        )?;
        set(
            listener,
            libc::SOL_SOCKET,
            libc::SO_RCVTIMEO,
            &timeval(options.read_timeout),
        )
    }
}

#[cfg(not(target_os = "linux"))]
mod imp {
    use super::ConnectionOptions;
    use std::io::{self, Write};
    use std::net::{TcpListener, TcpStream};

    pub(super) fn send_before_close(stream: &mut TcpStream, bytes: &[u8]) -> io::Result<()> {
        stream.write_all(bytes)
    }

    pub(super) fn set_on_listener(_: &TcpListener, _: ConnectionOptions) -> io::Result<()> {
        Err(io::Error::new(
            io::ErrorKind::Unsupported,
            "accepted connections do not inherit the listener's options here",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    #[test]
    fn inherited_options_reach_accepted_connections() {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let options = ConnectionOptions {
            write_timeout: Duration::from_millis(2500),
            read_timeout: Duration::from_millis(7000),
        };
        let inherited = set_on_listener(&listener, options).is_ok();
        assert_eq!(inherited, INHERITED);
        let mut client = TcpStream::connect(listener.local_addr().expect("addr")).expect("connect");
        let (mut accepted, _) = listener.accept().expect("accept");
        if !inherited {
            set_on_connection(&accepted, options);
        }
        // What the server relies on, read back from the accepted socket itself.
        assert!(accepted.nodelay().expect("nodelay"));
        assert_eq!(
            accepted.write_timeout().expect("write timeout"),
            Some(options.write_timeout)
        );
        assert_eq!(
            accepted.read_timeout().expect("read timeout"),
            Some(options.read_timeout)
        );
        client.write_all(b"x").expect("send");
        let mut byte = [0u8; 1];
        assert_eq!(accepted.read(&mut byte).expect("receive"), 1);
    }

    #[test]
    fn the_last_reply_arrives_whole_before_the_end_of_the_stream() {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let mut client = TcpStream::connect(listener.local_addr().expect("addr")).expect("connect");
        let (mut accepted, _) = listener.accept().expect("accept");
        // Larger than the socket buffers: the sender waits for the client to read, in several sends.
        let reply: Vec<u8> = (0..4_000_000u32).map(|i| (i % 251) as u8).collect();
        let expected = reply.clone();
        let sender = std::thread::spawn(move || {
            send_before_close(&mut accepted, &reply).expect("send");
            // `accepted` is dropped here: the close sends what MSG_MORE held back.
        });
        let mut received = Vec::new();
        client.read_to_end(&mut received).expect("receive");
        sender.join().expect("sender thread");
        assert_eq!(received.len(), expected.len());
        assert!(received == expected);
    }
}
