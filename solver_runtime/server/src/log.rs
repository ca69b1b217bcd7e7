//! The stderr log: one process-wide level, one line per event, never a panic on a closed stderr.

use std::io::{self, Write};
use std::sync::atomic::{AtomicU8, Ordering};

/// How much the server writes to stderr.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum LogLevel {
    /// Only failures of the server itself.
    Error,
    /// Also rejected connections and requests.
    Warn,
    /// Also start, stop and connections (the default).
    Info,
    /// Also every request.
    Debug,
}

impl LogLevel {
    fn label(self) -> &'static str {
        match self {
            LogLevel::Error => "ERROR",
            LogLevel::Warn => "WARN",
            LogLevel::Info => "INFO",
            LogLevel::Debug => "DEBUG",
        }
    }

    pub(crate) fn parse(text: &str) -> Option<LogLevel> {
        match text {
            "error" => Some(LogLevel::Error),
            "warn" => Some(LogLevel::Warn),
            "info" => Some(LogLevel::Info),
            "debug" => Some(LogLevel::Debug),
            _ => None,
        }
    }
}

pub(crate) static LOG_LEVEL: AtomicU8 = AtomicU8::new(LogLevel::Info as u8);

pub(crate) fn log_enabled(level: LogLevel) -> bool {
    level as u8 <= LOG_LEVEL.load(Ordering::Relaxed)
}

/// Writes one log line to stderr; a closed stderr is ignored rather than a reason to panic.
pub(crate) fn log_line(level: LogLevel, args: std::fmt::Arguments<'_>) {
    let _ = writeln!(
        io::stderr().lock(),
        "[atrgen-server {}] {}",
        level.label(),
        args
    );
}

macro_rules! log {
    ($level:expr, $($arg:tt)*) => {
        if $crate::log::log_enabled($level) {
            $crate::log::log_line($level, format_args!($($arg)*));
        }
    };
}

/// Sets the level every later `log!` is filtered by.
pub(crate) fn set_log_level(level: LogLevel) {
    LOG_LEVEL.store(level as u8, Ordering::Relaxed);
}
