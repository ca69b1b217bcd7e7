//! The command line of `NAME-server`: `--flag VALUE` / `--flag=VALUE`, each value checked with a message
//! naming the flag, the value and what was expected.

use std::time::Duration;

use crate::config::{ServerConfig, DEFAULT_MAX_CONNECTIONS_PER_PEER, DEFAULT_POLL_US, MAX_POLL_US};
use crate::log::LogLevel;

/// What the command line asked for.
#[derive(Clone, Debug, PartialEq)]
pub enum CliAction {
    /// Run the server with this configuration.
    Serve(ServerConfig),
    /// Print the usage and exit.
    Help,
}

/// The usage text of the server binary.
pub fn usage(program: &str) -> String {
    format!(
        "usage: {program} [--host HOST] [--port PORT] [--max-request-bytes N] [--idle-timeout-s S]\n\
         \x20      [--request-timeout-s S] [--max-connections N] [--log-level error|warn|info|debug]\n\
         \x20      [--poll-us US] [--max-connections-per-peer N] [--no-kill] [--allow-remote-kill]\n\
         \n\
         TCP/JSON solver server (Optimization Engine protocol, one-shot and line mode on one port).\n\
         The first line on stdout is `listening on HOST:PORT` once the port is bound.\n\
         \n\
         defaults: --host 127.0.0.1 --port 8333 (0 picks a free port) --max-request-bytes 1048576\n\
         \x20         --idle-timeout-s 300 --request-timeout-s 10 --max-connections 64 --log-level info\n\
         \x20         --poll-us {DEFAULT_POLL_US} (after a reply, spin this long for the next request; 0: never)\n\
         \x20         --max-connections-per-peer {DEFAULT_MAX_CONNECTIONS_PER_PEER} (connections from one address)\n\
         \x20         Kill stops the server unless --no-kill; bound to a non-loopback address, only loopback\n\
         \x20         peers may send it unless --allow-remote-kill\n"
    )
}

fn parse_seconds(flag: &str, text: &str) -> Result<Duration, String> {
    match text.parse::<f64>() {
        Ok(s) if s.is_finite() && s > 0.0 && s <= 1.0e9 => Ok(Duration::from_secs_f64(s)),
        _ => Err(format!(
            "invalid value '{text}' for {flag}: expected a number of seconds in (0, 1e9]"
        )),
    }
}

fn parse_count(flag: &str, text: &str, min: usize) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(n) if n >= min => Ok(n),
        _ => Err(format!(
            "invalid value '{text}' for {flag}: expected an integer >= {min}"
        )),
    }
}

impl ServerConfig {
    /// Parses the command-line arguments (without the program name).
    pub fn from_args<I: IntoIterator<Item = String>>(args: I) -> Result<CliAction, String> {
        let mut config = ServerConfig::default();
        let mut args = args.into_iter();
        while let Some(arg) = args.next() {
            if arg == "-h" || arg == "--help" {
                return Ok(CliAction::Help);
            }
            // The two switches take no value.
            if arg == "--no-kill" {
                config.allow_kill = false;
                continue;
            }
            if arg == "--allow-remote-kill" {
                config.allow_remote_kill = true;
                continue;
            }
            let (flag, inline) = match arg.split_once('=') {
                Some((f, v)) if f.starts_with("--") => (f.to_string(), Some(v.to_string())),
                _ => (arg.clone(), None),
            };
            const FLAGS: [&str; 11] = [
                "--host",
                "--port",
                "--max-request-bytes",
                "--idle-timeout-s",
                "--request-timeout-s",
                "--max-connections",
                "--log-level",
                "--poll-us",
                "--max-connections-per-peer",
                "--no-kill",
                "--allow-remote-kill",
            ];
            if !FLAGS.contains(&flag.as_str()) {
                return Err(format!(
                    "unknown argument '{arg}'; expected one of {}",
                    FLAGS.join(", ")
                ));
            }
            let value = match inline.or_else(|| args.next()) {
                Some(v) => v,
                None => return Err(format!("missing value for {flag}")),
            };
            match flag.as_str() {
                "--host" => {
                    if value.is_empty() {
                        return Err("invalid value '' for --host: expected an address".to_string());
                    }
                    config.host = value;
                }
                "--port" => {
                    config.port = value.parse::<u16>().map_err(|_| {
                        format!(
                            "invalid value '{value}' for --port: expected an integer in 0..=65535"
                        )
                    })?;
                }
                "--max-request-bytes" => {
                    config.max_request_bytes = parse_count(&flag, &value, 64)?;
                }
                "--idle-timeout-s" => config.idle_timeout = parse_seconds(&flag, &value)?,
                "--request-timeout-s" => config.request_timeout = parse_seconds(&flag, &value)?,
                "--max-connections" => config.max_connections = parse_count(&flag, &value, 1)?,
                "--max-connections-per-peer" => {
                    config.max_connections_per_peer = parse_count(&flag, &value, 1)?
                }
                "--no-kill" | "--allow-remote-kill" => {
                    return Err(format!("{flag} takes no value (got '{value}')"))
                }
                "--poll-us" => match value.parse::<u64>() {
                    Ok(us) if us <= MAX_POLL_US => config.poll = Duration::from_micros(us),
                    _ => {
                        return Err(format!(
                            "invalid value '{value}' for --poll-us: expected an integer in 0..={MAX_POLL_US}"
                        ))
                    }
                },
                _ => {
                    config.log_level = LogLevel::parse(&value).ok_or_else(|| {
                        format!(
                            "invalid value '{value}' for --log-level: expected error, warn, info or debug"
                        )
                    })?;
                }
            }
        }
        Ok(CliAction::Serve(config))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_command_line() {
        let args = |list: &[&str]| list.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        match ServerConfig::from_args(args(&[
            "--port",
            "0",
            "--log-level=debug",
            "--idle-timeout-s",
            "0.5",
            "--poll-us=0",
            "--no-kill",
            "--max-connections-per-peer",
            "3",
            "--allow-remote-kill",
        ])) {
            Ok(CliAction::Serve(c)) => {
                assert_eq!(c.port, 0);
                assert_eq!(c.log_level, LogLevel::Debug);
                assert_eq!(c.idle_timeout, Duration::from_millis(500));
                assert_eq!(c.poll, Duration::ZERO);
                assert!(!c.allow_kill && c.allow_remote_kill);
                assert_eq!(c.max_connections_per_peer, 3);
            }
            other => panic!("unexpected {other:?}"),
        }
        for bad in [
            &["--port", "70000"][..],
            &["--port"],
            &["--frobnicate"],
            &["--log-level", "loud"],
            &["--poll-us", "-1"],
            &["--poll-us", "100001"],
            &["--max-connections-per-peer", "0"],
            &["--no-kill=1"],
        ] {
            assert!(ServerConfig::from_args(args(bad)).is_err(), "{bad:?}");
        }
    }
}
