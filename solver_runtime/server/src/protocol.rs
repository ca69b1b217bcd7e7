//! The wire protocol: requests parsed from JSON text, replies written as JSON text, error codes.
//!
//! Requests are `{"Ping":1}`, `{"Kill":1}` and
//! `{"Run":{"parameter":[..],"initial_guess":[..],"initial_lagrange_multipliers":[..],"initial_penalty":c}}`
//! (only `parameter` is required). Errors are `{"type":"Error","code":N,"message":"..."}`.

use std::fmt::Write as _;
use std::io;

use atrgen_runtime::SolverStatus;
use serde::de::DeserializeSeed;
use serde::Deserialize;

use crate::validate::{Asks, Faults, RequestSeed};

/// Error code: invalid request (malformed JSON, invalid UTF-8, unknown request, wrong types, too large).
pub const ERROR_INVALID_REQUEST: u16 = 1000;
/// Error code: `initial_guess` has the wrong length.
pub const ERROR_INITIAL_GUESS_LENGTH: u16 = 1600;
/// Error code: `initial_lagrange_multipliers` has the wrong length.
pub const ERROR_MULTIPLIERS_LENGTH: u16 = 1700;
/// Error code: the solver failed.
pub const ERROR_SOLVER_FAILED: u16 = 2000;
/// Error code: `parameter` has the wrong length.
pub const ERROR_PARAMETER_LENGTH: u16 = 3003;

/// A request the server rejects: the error code and a message naming what was wrong.
#[derive(Clone, Debug, PartialEq)]
pub struct RequestError {
    /// One of the `ERROR_*` codes.
    pub code: u16,
    /// What was provided and what was expected.
    pub message: String,
}

pub(crate) fn invalid(message: String) -> RequestError {
    RequestError {
        code: ERROR_INVALID_REQUEST,
        message,
    }
}

/// A parsed `Run` request.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunRequest {
    /// The parameter vector.
    pub parameter: Vec<f64>,
    /// Initial guess of the decision vector, if given.
    pub initial_guess: Option<Vec<f64>>,
    /// Initial Lagrange multipliers, if given.
    pub initial_lagrange_multipliers: Option<Vec<f64>>,
    /// Initial penalty parameter, if given.
    pub initial_penalty: Option<f64>,
}

/// A parsed request.
#[derive(Clone, Debug, PartialEq)]
pub enum Request {
    /// `{"Ping":..}`: answer `{"Pong":1}`.
    Ping,
    /// `{"Kill":..}`: stop the server.
    Kill,
    /// `{"Run":{..}}`: solve.
    Run(RunRequest),
}

/// At most this many key names are listed in an error message.
pub(crate) const MAX_NAMES_SHOWN: usize = 8;
/// Longest name echoed in an error message, in characters.
const MAX_NAME_CHARS: usize = 64;

/// `name` as echoed in an error message and the log: cut to `MAX_NAME_CHARS`, so a hostile client
/// cannot make every reply and log line as long as its request.
pub(crate) fn shown(name: &str) -> String {
    match name.char_indices().nth(MAX_NAME_CHARS) {
        Some((cut, _)) => format!("{}...", &name[..cut]),
        None => name.to_string(),
    }
}

/// Explains a serde_json error, naming non-finite numbers (`NaN`, `Infinity`, `1e999`) as such.
fn json_error(text: &str, err: &serde_json::Error) -> RequestError {
    let description = err.to_string();
    if description.starts_with("number out of range") {
        return invalid(format!(
            "non-finite number in the request ({description}): numbers must be finite, \
             with magnitude at most 1.7976931348623157e308"
        ));
    }
    if err.is_syntax() {
        // Find the byte where serde_json stopped and look for a NaN/Infinity literal around it.
        let line_start: usize = text
            .split_inclusive('\n')
            .take(err.line().saturating_sub(1))
            .map(str::len)
            .sum();
        let at = line_start + err.column().saturating_sub(1);
        let from = at.saturating_sub(1);
        let window: String = text
            .bytes()
            .skip(from)
            .take(10)
            .map(|b| b.to_ascii_lowercase() as char)
            .collect();
        for literal in ["nan", "infinity", "inf"] {
            if window.starts_with(literal)
                || window.get(1..).is_some_and(|w| w.starts_with(literal))
            {
                return invalid(format!(
                    "non-finite number literal at line {} column {}: JSON numbers must be finite \
                     (NaN and Infinity are not JSON)",
                    err.line(),
                    err.column()
                ));
            }
        }
    }
    if description.starts_with("recursion limit exceeded") {
        return invalid(format!(
            "malformed JSON: {description}: arrays and objects may be nested at most 128 deep"
        ));
    }
    if err.is_eof() {
        return invalid(format!(
            "malformed JSON: the request ended before the document was complete ({description})"
        ));
    }
    invalid(format!("malformed JSON: {description}"))
}

/// The body of a well-formed `Run`, deserialised straight from the text (no JSON tree): a null field
/// is "not given", as in the tree path.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TypedRun {
    parameter: Vec<f64>,
    initial_guess: Option<Vec<f64>>,
    initial_lagrange_multipliers: Option<Vec<f64>>,
    initial_penalty: Option<f64>,
}

/// The value of a `Ping` or `Kill` on the fast path: a number, string, boolean or null (anything
/// else takes the checking path, which accepts any value there too).
struct Scalar;

impl<'de> Deserialize<'de> for Scalar {
    fn deserialize<D: serde::Deserializer<'de>>(de: D) -> Result<Scalar, D::Error> {
        struct Visit;
        impl serde::de::Visitor<'_> for Visit {
            type Value = Scalar;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number, string, boolean or null")
            }
            fn visit_bool<E>(self, _: bool) -> Result<Scalar, E> {
                Ok(Scalar)
            }
            fn visit_i64<E>(self, _: i64) -> Result<Scalar, E> {
                Ok(Scalar)
            }
            fn visit_u64<E>(self, _: u64) -> Result<Scalar, E> {
                Ok(Scalar)
            }
            fn visit_f64<E>(self, _: f64) -> Result<Scalar, E> {
                Ok(Scalar)
            }
            fn visit_str<E>(self, _: &str) -> Result<Scalar, E> {
                Ok(Scalar)
            }
            fn visit_unit<E>(self) -> Result<Scalar, E> {
                Ok(Scalar)
            }
        }
        de.deserialize_any(Visit)
    }
}

/// `{"Run":{..}}`, `{"Ping":x}`, `{"Kill":x}` with one key; every other document takes the
/// checking path.
#[derive(Deserialize)]
enum TypedRequest {
    Run(TypedRun),
    Ping(Scalar),
    Kill(Scalar),
}

/// The fast path of a valid request (no error value is built when it is one, as the checking path
/// would for its names and keys): None whenever anything is off (then the checking path names the
/// fault).
pub(crate) fn parse_typed(text: &str) -> Option<Request> {
    let run = match serde_json::from_str::<TypedRequest>(text).ok()? {
        TypedRequest::Ping(Scalar) => return Some(Request::Ping),
        TypedRequest::Kill(Scalar) => return Some(Request::Kill),
        TypedRequest::Run(run) => run,
    };
    let vectors_ok = [
        Some(&run.parameter[..]),
        run.initial_guess.as_deref(),
        run.initial_lagrange_multipliers.as_deref(),
    ]
    .into_iter()
    .flatten()
    .all(|xs| xs.iter().all(|x| x.is_finite()));
    let penalty_ok = match run.initial_penalty {
        Some(c) => c.is_finite() && c > 0.0,
        None => true,
    };
    if !(vectors_ok && penalty_ok) {
        return None;
    }
    Some(Request::Run(RunRequest {
        parameter: run.parameter,
        initial_guess: run.initial_guess,
        initial_lagrange_multipliers: run.initial_lagrange_multipliers,
        initial_penalty: run.initial_penalty,
    }))
}

/// The fast path of a valid `Run` (see [`parse_typed`]).
#[cfg(test)]
pub(crate) fn parse_typed_run(text: &str) -> Option<RunRequest> {
    match parse_typed(text)? {
        Request::Run(run) => Some(run),
        _ => None,
    }
}

/// Parses one request document (the bytes of a line or of a one-shot request).
///
/// A valid `Run` is deserialised directly into vectors (fast, and 8 bytes per number); anything else,
/// or a `Run` the fast path rejects, takes the streaming slow path that names the first fault.
pub fn parse_request(bytes: &[u8]) -> Result<Request, RequestError> {
    // RFC 8259 lets a parser ignore a leading byte-order mark; some Windows tools write one.
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let text = std::str::from_utf8(bytes).map_err(|e| {
        invalid(format!(
            "request is not valid UTF-8: invalid byte at offset {}",
            e.valid_up_to()
        ))
    })?;
    let refused = |refusal| match refusal {
        Refusal::Json(e) => json_error(text, &e),
        Refusal::Fault(message) => invalid(message),
    };
    // A large document is checked first, storing nothing, so a large faulty one costs only its
    // text (the fast path would first store every number before its fault).
    if text.len() > LARGE_DOCUMENT_BYTES {
        parse_validating(text).map_err(refused)?;
    }
    if let Some(request) = parse_typed(text) {
        return Ok(request);
    }
    match parse_validating(text).map_err(refused)? {
        Asks::Ping => Ok(Request::Ping),
        Asks::Kill => Ok(Request::Kill),
        // The fast path takes every valid Run (a unit test holds the two to that).
        Asks::Run => Err(invalid(
            "malformed Run request: expected a 'parameter' array of numbers".to_string(),
        )),
    }
}

/// Documents longer than this are checked before the typed parse.
const LARGE_DOCUMENT_BYTES: usize = 64 * 1024;

/// Why the check refused a document.
pub(crate) enum Refusal {
    /// Not JSON (or nested too deep, or not finished): serde_json's error.
    Json(serde_json::Error),
    /// Well-formed JSON that is not a valid request: the first fault, in words.
    Fault(String),
}

/// The check: one streaming pass over `text` that says what it asks for or names its first fault,
/// without a JSON tree and without storing numbers (see `validate`).
pub(crate) fn parse_validating(text: &str) -> Result<Asks, Refusal> {
    let faults = Faults::default();
    let mut de = serde_json::Deserializer::from_str(text);
    let request = RequestSeed(&faults)
        .deserialize(&mut de)
        .and_then(|request| de.end().map(|()| request))
        .map_err(Refusal::Json)?;
    match (faults.take(), request) {
        (Some(fault), _) => Err(Refusal::Fault(fault)),
        (None, Some(request)) => Ok(request),
        (None, None) => Err(Refusal::Fault("not a request".to_string())),
    }
}

/// For a document still being received: the error it will get whatever follows, if that is already
/// certain (a syntax error or a fault before the end of the text so far), else None.
pub(crate) fn certain_error(bytes: &[u8]) -> Option<RequestError> {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    // A multi-byte character may be cut at the end: judge only the complete prefix.
    let text = match std::str::from_utf8(bytes) {
        Ok(text) => text,
        Err(e) if e.error_len().is_none() => std::str::from_utf8(&bytes[..e.valid_up_to()]).ok()?,
        Err(_) => return Some(utf8_error(bytes)),
    };
    match parse_validating(text) {
        Err(Refusal::Json(e)) if !e.is_eof() => Some(json_error(text, &e)),
        _ => None,
    }
}

fn utf8_error(bytes: &[u8]) -> RequestError {
    let at = std::str::from_utf8(bytes)
        .err()
        .map_or(0, |e| e.valid_up_to());
    invalid(format!(
        "request is not valid UTF-8: invalid byte at offset {at}"
    ))
}

/// Appends `{"type":"Error","code":N,"message":"..."}` to `out`.
pub(crate) fn write_error(out: &mut Vec<u8>, error: &RequestError) {
    let mut text = String::with_capacity(64 + error.message.len());
    let _ = write!(
        text,
        "{{\"type\":\"Error\",\"code\":{},\"message\":",
        error.code
    );
    // A String always serialises; the fallback keeps the reply valid JSON regardless.
    match serde_json::to_string(&error.message) {
        Ok(quoted) => text.push_str(&quoted),
        Err(_) => text.push_str("\"error\""),
    }
    text.push('}');
    out.extend_from_slice(text.as_bytes());
}

fn write_number(out: &mut Vec<u8>, x: f64) -> Result<(), RequestError> {
    serde_json::to_writer(&mut *out, &x).map_err(|e| RequestError {
        code: ERROR_SOLVER_FAILED,
        message: format!("could not write the reply: {e}"),
    })
}

fn write_array(out: &mut Vec<u8>, xs: &[f64]) -> Result<(), RequestError> {
    out.push(b'[');
    for (i, &x) in xs.iter().enumerate() {
        if i > 0 {
            out.push(b',');
        }
        write_number(out, x)?;
    }
    out.push(b']');
    Ok(())
}

/// Appends the success reply of a `Run`, fields in Optimization Engine's order.
pub(crate) fn write_success(
    out: &mut Vec<u8>,
    status: &SolverStatus,
    solution: &[f64],
    multipliers: &[f64],
) -> Result<(), RequestError> {
    out.push(b'{');
    // Straight into the connection's reused buffer; writing to a Vec cannot fail.
    let _ = io::Write::write_fmt(
        out,
        format_args!(
            "\"exit_status\":\"{}\",\"num_outer_iterations\":{},\"num_inner_iterations\":{},\"last_problem_norm_fpr\":",
            status.exit_status, status.num_outer_iterations, status.num_inner_iterations
        ),
    );
    write_number(out, status.last_problem_norm_fpr)?;
    out.extend_from_slice(b",\"delta_y_norm_over_c\":");
    write_number(out, status.delta_y_norm_over_c)?;
    out.extend_from_slice(b",\"f2_norm\":");
    write_number(out, status.f2_norm)?;
    out.extend_from_slice(b",\"solve_time_ms\":");
    write_number(out, status.solve_time.as_secs_f64() * 1000.0)?;
    out.extend_from_slice(b",\"penalty\":");
    write_number(out, status.penalty)?;
    out.extend_from_slice(b",\"solution\":");
    write_array(out, solution)?;
    out.extend_from_slice(b",\"lagrange_multipliers\":");
    write_array(out, multipliers)?;
    out.extend_from_slice(b",\"cost\":");
    write_number(out, status.cost)?;
    out.push(b'}');
    Ok(())
}

pub(crate) fn solver_failed(message: String) -> RequestError {
    RequestError {
        code: ERROR_SOLVER_FAILED,
        message,
    }
}

/// The name of the first non-finite value of a finished solve, if any.
pub(crate) fn first_non_finite(
    status: &SolverStatus,
    solution: &[f64],
    multipliers: &[f64],
) -> Option<String> {
    let scalars = [
        ("cost", status.cost),
        ("penalty", status.penalty),
        ("last_problem_norm_fpr", status.last_problem_norm_fpr),
        ("delta_y_norm_over_c", status.delta_y_norm_over_c),
        ("f2_norm", status.f2_norm),
    ];
    if let Some((name, _)) = scalars.iter().find(|(_, x)| !x.is_finite()) {
        return Some((*name).to_string());
    }
    if let Some(i) = solution.iter().position(|x| !x.is_finite()) {
        return Some(format!("solution[{i}]"));
    }
    multipliers
        .iter()
        .position(|x| !x.is_finite())
        .map(|i| format!("lagrange_multipliers[{i}]"))
}

/// A complete error reply.
pub(crate) fn error_reply(code: u16, message: String) -> Vec<u8> {
    let mut out = Vec::with_capacity(64 + message.len());
    write_error(&mut out, &RequestError { code, message });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_three_requests() {
        assert_eq!(parse_request(br#"{"Ping":1}"#), Ok(Request::Ping));
        assert_eq!(parse_request(br#"{"Kill":1}"#), Ok(Request::Kill));
        let run = RunRequest {
            parameter: vec![1.0, 2.5],
            initial_guess: None,
            initial_lagrange_multipliers: Some(vec![3.0]),
            initial_penalty: Some(15.0),
        };
        assert_eq!(
            parse_request(
                br#"{"Run":{"parameter":[1,2.5],"initial_guess":null,"initial_lagrange_multipliers":[3],"initial_penalty":15.0}}"#
            ),
            Ok(Request::Run(run))
        );
    }

    #[test]
    fn a_large_request_with_a_fault_at_the_end_is_named_without_a_tree() {
        let n = 200_000;
        let body = vec!["0"; n].join(",");
        let text = [r#"{"Run":{"parameter":["#, &body, r#","x"]}}"#].concat();
        let error = parse_request(text.as_bytes()).expect_err("must be rejected");
        assert_eq!(error.code, ERROR_INVALID_REQUEST);
        assert_eq!(
            error.message,
            format!("wrong type of 'parameter[{n}]': expected a number, found a string")
        );
    }

    #[test]
    fn duplicate_keys_are_refused_by_name() {
        for (text, message) in [
            (
                r#"{"Run":{"parameter":[1,2,3,4,5],"parameter":[1]}}"#,
                "duplicate key 'parameter' in Run",
            ),
            (
                r#"{"Run":{"parameter":[1],"initial_penalty":-1,"initial_penalty":5}}"#,
                "invalid 'initial_penalty': provided -1, expected a positive finite number",
            ),
            (
                r#"{"Run":{"parameter":[1],"initial_penalty":5,"initial_penalty":-1}}"#,
                "duplicate key 'initial_penalty' in Run",
            ),
            (
                r#"{"Run":{"parameter":[1]},"Run":{"parameter":[2]}}"#,
                "duplicate key 'Run' in the request",
            ),
            (
                r#"{"Ping":1,"Ping":1}"#,
                "duplicate key 'Ping' in the request",
            ),
        ] {
            let error = parse_request(text.as_bytes()).expect_err(text);
            assert_eq!(error.code, ERROR_INVALID_REQUEST);
            assert_eq!(error.message, message, "{text}");
        }
    }

    #[test]
    fn a_document_still_arriving_is_refused_early_only_when_certain() {
        assert_eq!(certain_error(br#"{"Run":{"parameter":[1,2"#), None);
        assert_eq!(certain_error(b"{\n  \"Ping\": 1\n"), None);
        assert_eq!(
            certain_error("{\"Run\":{\"parameter\":[1,\"é".as_bytes()).map(|e| e.code),
            None
        );
        let cut = "{\"Run\":{\"parameter\":[1],\"é".as_bytes();
        assert_eq!(certain_error(&cut[..cut.len() - 1]), None);
        let error = certain_error(b"{oops").expect("certain");
        assert!(
            error
                .message
                .starts_with("malformed JSON: key must be a string"),
            "{}",
            error.message
        );
        assert!(certain_error(b"{\"Run\" \"parameter\"").is_some());
    }

    #[test]
    fn the_fast_path_agrees_with_the_tree_path_and_leaves_every_fault_to_it() {
        // Valid Runs: both paths give the same request, bit for bit.
        for text in [
            r#"{"Run":{"parameter":[1,2.5,-0.0,1e-320,0.1,-7.25e300]}}"#,
            r#"{"Run":{"initial_penalty":2,"parameter":[],"initial_guess":[0.30000000000000004]}}"#,
            r#"{"Run":{"parameter":[3],"initial_guess":null,"initial_lagrange_multipliers":null,"initial_penalty":null}}"#,
            " \n{ \"Run\" : { \"parameter\" : [ 1 , 2 ] } }\n",
        ] {
            let fast = parse_typed_run(text).map(Request::Run);
            assert!(fast.is_some(), "fast path refused {text}");
            assert_eq!(parse_validating(text).ok(), Some(Asks::Run), "{text}");
            assert_eq!(parse_request(text.as_bytes()).ok(), fast, "{text}");
        }
        // Anything the tree path treats differently (or rejects) is refused by the fast path.
        for text in [
            r#"{"Run":{"parameter":[1],"parameter":[2]}}"#,
            r#"{"Run":{"parameter":[1]},"Run":{"parameter":[2]}}"#,
            r#"{"Run":{"parameter":null}}"#,
            r#"{"Run":{"parameter":[1],"extra":1}}"#,
            r#"{"Run":{"parameter":[1],"initial_penalty":0}}"#,
            r#"{"Run":{"parameter":[1],"initial_penalty":-1}}"#,
            r#"{"Run":{"parameter":[1e999]}}"#,
            r#"{"Run":{"parameter":[1,"2"]}}"#,
            r#"{"Run":{"parameter":[1]}} x"#,
            r#"{"Run":[1]}"#,
            r#"{"Ping":1}"#,
        ] {
            assert_eq!(parse_typed_run(text), None, "{text}");
        }
        // Ping and Kill: the fast path takes scalar values, as the checking path does, and leaves
        // everything else (other values, more keys, trailing text, faults) to it.
        for (text, request) in [
            (r#"{"Ping":1}"#, Request::Ping),
            (" {\n \"Ping\" : \"x\"\n}\n", Request::Ping),
            (r#"{"Ping":null}"#, Request::Ping),
            (r#"{"Kill":true}"#, Request::Kill),
            (r#"{"Kill":-2.5}"#, Request::Kill),
        ] {
            assert_eq!(parse_typed(text), Some(request.clone()), "{text}");
            assert_eq!(parse_request(text.as_bytes()), Ok(request), "{text}");
        }
        for text in [
            r#"{"Ping":[1]}"#,
            r#"{"Ping":{}}"#,
            r#"{"Ping":1,"Ping":1}"#,
            r#"{"Ping":1,"Kill":1}"#,
            r#"{"Ping":1} x"#,
            r#"{"Ping":1e999}"#,
            r#"{"ping":1}"#,
        ] {
            assert!(parse_typed(text).is_none(), "{text}");
        }
        assert_eq!(parse_request(br#"{"Ping":[1]}"#), Ok(Request::Ping));
        assert_eq!(code_of(br#"{"Ping":1,"Ping":1}"#), ERROR_INVALID_REQUEST);
        assert_eq!(code_of(br#"{"Ping":1,"Kill":1}"#), ERROR_INVALID_REQUEST);
    }

    fn code_of(bytes: &[u8]) -> u16 {
        match parse_request(bytes) {
            Err(e) => e.code,
            Ok(_) => 0,
        }
    }

    #[test]
    fn rejects_bad_requests_with_code_1000_and_a_reason() {
        for (bytes, needle) in [
            (&b"{\"Ping\":1"[..], "ended before"),
            (b"\xff\xfe", "not valid UTF-8"),
            (br#"{"Run":{"parameter":[NaN]}}"#, "non-finite"),
            (br#"{"Run":{"parameter":[-Infinity]}}"#, "non-finite"),
            (br#"{"Run":{"parameter":[1e999]}}"#, "non-finite"),
            (
                br#"{"Run":{"parameter":"abc"}}"#,
                "wrong type of 'parameter'",
            ),
            (br#"{"Run":{"parameter":[1,"x"]}}"#, "'parameter[1]'"),
            (
                br#"{"Run":{"parameter":[1],"initial_penalty":-1}}"#,
                "positive finite",
            ),
            (
                br#"{"Run":{"parameter":[1],"initial_y":[1]}}"#,
                "unknown field 'initial_y'",
            ),
            (br#"{"Run":{}}"#, "missing field 'parameter'"),
            (br#"{"Run":3}"#, "wrong type of 'Run'"),
            (br#"{"Jump":1}"#, "unknown request 'Jump'"),
            (br#"{"Ping":1,"Kill":1}"#, "exactly one key"),
            (br#"[1,2]"#, "found an array"),
        ] {
            let error = parse_request(bytes).expect_err("must be rejected");
            assert_eq!(error.code, ERROR_INVALID_REQUEST, "{}", error.message);
            assert!(
                error.message.contains(needle),
                "{needle:?} not in {:?}",
                error.message
            );
        }
        assert_eq!(code_of(b"{\"Ping\":1}"), 0);
    }

    #[test]
    fn ignores_a_byte_order_mark_and_bounds_the_nesting() {
        assert_eq!(
            parse_request(b"\xEF\xBB\xBF{\"Ping\":1}"),
            Ok(Request::Ping)
        );
        // 100 000 open brackets: serde_json stops at depth 128 instead of overflowing the stack.
        let deep = vec![b'['; 100_000];
        let error = parse_request(&deep).expect_err("must be rejected");
        assert_eq!(error.code, ERROR_INVALID_REQUEST);
        assert!(
            error.message.contains("nested at most 128 deep"),
            "{}",
            error.message
        );
    }

    #[test]
    fn long_names_in_messages_are_cut() {
        let long = "x".repeat(100_000);
        let many: Vec<String> = (0..1000).map(|i| format!("\"k{i}\":1")).collect();
        for request in [
            ["{\"", &long, "\":1}"].concat(),
            ["{\"Run\":{\"parameter\":[1],\"", &long, "\":1}", "}"].concat(),
            ["{", &many.join(","), "}"].concat(),
        ] {
            let error = parse_request(request.as_bytes()).expect_err("must be rejected");
            assert!(error.message.len() < 1000, "{} bytes", error.message.len());
        }
        assert_eq!(shown("Solve"), "Solve");
        assert_eq!(shown(&"é".repeat(70)), format!("{}...", "é".repeat(64)));
    }
}
