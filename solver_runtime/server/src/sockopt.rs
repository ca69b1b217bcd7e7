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

/// Whether accepted connections inherit the listener's options on this platform (and the raw
/// option numbers below are the platform's): what the test expects of `set_on_listener`.
#[cfg(test)]
const INHERITED: bool = cfg!(all(
    target_os = "linux",
    any(
        target_arch = "x86_64",
        target_arch = "x86",
        target_arch = "aarch64",
        target_arch = "arm",
        target_arch = "riscv64"
    )
));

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

#[cfg(all(
    target_os = "linux",
    any(
        target_arch = "x86_64",
        target_arch = "x86",
        target_arch = "aarch64",
        target_arch = "arm",
        target_arch = "riscv64"
    )
))]
mod imp {
    use super::ConnectionOptions;
    use std::io;
    use std::net::{TcpListener, TcpStream};
    use std::os::fd::AsRawFd;
    use std::os::raw::{c_int, c_long, c_void};
    use std::time::Duration;

    // The generic Linux values (asm-generic/socket.h, netinet/tcp.h) of the architectures above.
    const SOL_SOCKET: c_int = 1;
    const SO_RCVTIMEO: c_int = 20;
    const SO_SNDTIMEO: c_int = 21;
    const IPPROTO_TCP: c_int = 6;
    const TCP_NODELAY: c_int = 1;
    const MSG_NOSIGNAL: c_int = 0x4000;
    const MSG_MORE: c_int = 0x8000;

    /// `struct timeval` of the SO_*TIMEO options above (the `long` pair of every architecture listed).
    #[repr(C)]
    struct Timeval {
        tv_sec: c_long,
        tv_usec: c_long,
    }

    unsafe extern "C" {
        fn setsockopt(
            fd: c_int,
            level: c_int,
            name: c_int,
            value: *const c_void,
            len: u32,
        ) -> c_int;
        fn send(fd: c_int, buf: *const c_void, len: usize, flags: c_int) -> isize;
    }

    pub(super) fn send_before_close(stream: &mut TcpStream, mut bytes: &[u8]) -> io::Result<()> {
        while !bytes.is_empty() {
            // SAFETY: `bytes` is a live slice of `bytes.len()` bytes for the duration of the call.
            let sent = unsafe {
                send(
                    stream.as_raw_fd(),
                    bytes.as_ptr().cast::<c_void>(),
                    bytes.len(),
                    MSG_MORE | MSG_NOSIGNAL,
                )
            };
            if sent < 0 {
                let error = io::Error::last_os_error();
                if error.kind() == io::ErrorKind::Interrupted {
                    continue;
                }
                return Err(error);
            }
            bytes = &bytes[(sent as usize).min(bytes.len())..];
        }
        Ok(())
    }

    fn set<T>(listener: &TcpListener, level: c_int, name: c_int, value: &T) -> io::Result<()> {
        // SAFETY: `value` points to a live T of the size given, for the duration of the call.
        let rc = unsafe {
            setsockopt(
                listener.as_raw_fd(),
                level,
                name,
                (value as *const T).cast::<c_void>(),
                std::mem::size_of::<T>() as u32,
            )
        };
        if rc == 0 {
            Ok(())
        } else {
            Err(io::Error::last_os_error())
        }
    }

    fn timeval(duration: Duration) -> Timeval {
        // Durations are bounded by the command line (hours at most), far inside a 32-bit `long`.
        Timeval {
            tv_sec: duration.as_secs().min(i32::MAX as u64) as c_long,
            tv_usec: duration.subsec_micros() as c_long,
        }
    }

    pub(super) fn set_on_listener(
        listener: &TcpListener,
        options: ConnectionOptions,
    ) -> io::Result<()> {
        set(listener, IPPROTO_TCP, TCP_NODELAY, &(1 as c_int))?;
        set(
            listener,
            SOL_SOCKET,
            SO_SNDTIMEO,
            &timeval(options.write_timeout),
        )?;
        set(
            listener,
            SOL_SOCKET,
            SO_RCVTIMEO,
            &timeval(options.read_timeout),
        )
    }
}

#[cfg(not(all(
    target_os = "linux",
    any(
        target_arch = "x86_64",
        target_arch = "x86",
        target_arch = "aarch64",
        target_arch = "arm",
        target_arch = "riscv64"
    )
)))]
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
}
