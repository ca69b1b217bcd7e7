//! The wire protocol: requests parsed from JSON text, replies written as JSON text, error codes.
//!
//! Requests are `{"Ping":1}`, `{"Kill":1}` and
//! `{"Run":{"parameter":[..],"initial_guess":[..],"initial_lagrange_multipliers":[..],"initial_penalty":c}}`
//! (only `parameter` is required). Errors are `{"type":"Error","code":N,"message":"..."}`.

use std::fmt::Write as _;
use std::io;
use std::sync::{Condvar, Mutex, MutexGuard, PoisonError};

use atrgen_runtime::SolverStatus;
use serde::Deserialize;
use serde_json::{Map, Value};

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
const MAX_NAMES_SHOWN: usize = 8;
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

fn type_name(value: &Value) -> &'static str {
    match value {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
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

fn parse_vector(name: &str, value: &Value) -> Result<Vec<f64>, RequestError> {
    let items = match value {
        Value::Array(items) => items,
        other => {
            return Err(invalid(format!(
                "wrong type of '{name}': expected an array of numbers, found {}",
                type_name(other)
            )))
        }
    };
    let mut out = Vec::with_capacity(items.len());
    for (i, item) in items.iter().enumerate() {
        match item.as_f64() {
            Some(x) if x.is_finite() => out.push(x),
            Some(_) => {
                return Err(invalid(format!(
                    "non-finite number in '{name}[{i}]': numbers must be finite"
                )))
            }
            None => {
                return Err(invalid(format!(
                    "wrong type of '{name}[{i}]': expected a number, found {}",
                    type_name(item)
                )))
            }
        }
    }
    Ok(out)
}

fn parse_run(value: &Value) -> Result<RunRequest, RequestError> {
    let fields: &Map<String, Value> = match value {
        Value::Object(fields) => fields,
        other => {
            return Err(invalid(format!(
                "wrong type of 'Run': expected an object with a 'parameter' array, found {}",
                type_name(other)
            )))
        }
    };
    let mut run = RunRequest::default();
    let mut have_parameter = false;
    for (key, field) in fields {
        if field.is_null() {
            // null means "not given", as serde's Option does in Optimization Engine.
            continue;
        }
        match key.as_str() {
            "parameter" => {
                run.parameter = parse_vector("parameter", field)?;
                have_parameter = true;
            }
            "initial_guess" => run.initial_guess = Some(parse_vector("initial_guess", field)?),
            "initial_lagrange_multipliers" => {
                run.initial_lagrange_multipliers =
                    Some(parse_vector("initial_lagrange_multipliers", field)?)
            }
            "initial_penalty" => match field.as_f64() {
                Some(c) if c.is_finite() && c > 0.0 => run.initial_penalty = Some(c),
                Some(c) => {
                    return Err(invalid(format!(
                        "invalid 'initial_penalty': provided {c}, expected a positive finite number"
                    )))
                }
                None => {
                    return Err(invalid(format!(
                        "wrong type of 'initial_penalty': expected a number, found {}",
                        type_name(field)
                    )))
                }
            },
            other => {
                return Err(invalid(format!(
                    "unknown field '{}' in Run: expected parameter, initial_guess, \
                     initial_lagrange_multipliers or initial_penalty",
                    shown(other)
                )))
            }
        }
    }
    if !have_parameter {
        return Err(invalid("missing field 'parameter' in Run".to_string()));
    }
    Ok(run)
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

/// `{"Run":{..}}` and nothing else; every other request takes the tree path.
#[derive(Deserialize)]
enum TypedRequest {
    Run(TypedRun),
}

/// The fast path of a valid `Run`: None whenever anything is off (then the tree path names the fault).
pub(crate) fn parse_typed_run(text: &str) -> Option<RunRequest> {
    let TypedRequest::Run(run) = serde_json::from_str::<TypedRequest>(text).ok()?;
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
    Some(RunRequest {
        parameter: run.parameter,
        initial_guess: run.initial_guess,
        initial_lagrange_multipliers: run.initial_lagrange_multipliers,
        initial_penalty: run.initial_penalty,
    })
}

/// Parses one request document (the bytes of a line or of a one-shot request).
///
/// A valid `Run` is deserialised directly into vectors (fast, and 8 bytes per number); anything else,
/// or a `Run` the fast path rejects, is parsed into a JSON tree to name exactly what is wrong.
pub fn parse_request(bytes: &[u8]) -> Result<Request, RequestError> {
    // RFC 8259 lets a parser ignore a leading byte-order mark; some Windows tools write one.
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    let text = std::str::from_utf8(bytes).map_err(|e| {
        invalid(format!(
            "request is not valid UTF-8: invalid byte at offset {}",
            e.valid_up_to()
        ))
    })?;
    match parse_typed_run(text) {
        Some(run) => Ok(Request::Run(run)),
        None => parse_tree(text),
    }
}

/// A request longer than this takes a permit before it is parsed into a tree.
pub(crate) const LARGE_TREE_BYTES: usize = 64 * 1024;
/// Large trees built at once, process-wide: a JSON tree costs about 15 times its text, so 64 clients
/// sending large malformed requests cost `TREE_PERMITS` trees, not 64.
pub(crate) const TREE_PERMITS: usize = 2;
static TREES_BUILDING: Mutex<usize> = Mutex::new(0);
static TREE_DONE: Condvar = Condvar::new();

/// The right to build one large tree; given back on drop.
pub(crate) struct TreePermit;

fn trees_building() -> MutexGuard<'static, usize> {
    // The counter stays consistent even if a holder panicked: only this module touches it.
    TREES_BUILDING
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
}

impl TreePermit {
    pub(crate) fn acquire() -> TreePermit {
        let mut building = trees_building();
        while *building >= TREE_PERMITS {
            building = TREE_DONE
                .wait(building)
                .unwrap_or_else(PoisonError::into_inner);
        }
        *building += 1;
        TreePermit
    }
}

impl Drop for TreePermit {
    fn drop(&mut self) {
        let mut building = trees_building();
        *building = building.saturating_sub(1);
        TREE_DONE.notify_one();
    }
}

/// The tree path: slower, but it names the first fault of any request precisely.
pub(crate) fn parse_tree(text: &str) -> Result<Request, RequestError> {
    // Held until the tree is dropped at the end of this function.
    let _permit = (text.len() > LARGE_TREE_BYTES).then(TreePermit::acquire);
    let value: Value = serde_json::from_str(text).map_err(|e| json_error(text, &e))?;
    let object = match &value {
        Value::Object(object) => object,
        other => {
            return Err(invalid(format!(
            "wrong type of request: expected an object with one key (Run, Ping or Kill), found {}",
            type_name(other)
        )))
        }
    };
    let mut entries = object.iter();
    let (key, body) = match (entries.next(), entries.next()) {
        (Some(entry), None) => entry,
        _ => {
            let keys: Vec<String> = object
                .keys()
                .take(MAX_NAMES_SHOWN)
                .map(|k| shown(k))
                .collect();
            let more = if object.len() > MAX_NAMES_SHOWN {
                ", ..."
            } else {
                ""
            };
            return Err(invalid(format!(
                "a request is an object with exactly one key (Run, Ping or Kill), found {} keys {:?}{more}",
                object.len(),
                keys
            )));
        }
    };
    match key.as_str() {
        "Ping" => Ok(Request::Ping),
        "Kill" => Ok(Request::Kill),
        "Run" => parse_run(body).map(Request::Run),
        other => Err(invalid(format!(
            "unknown request '{}': expected Run, Ping or Kill",
            shown(other)
        ))),
    }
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
    use std::thread;
    use std::time::Duration;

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
    fn large_trees_wait_for_a_permit_and_then_name_the_fault() {
        let body = vec!["0"; LARGE_TREE_BYTES].join(",");
        let text = [r#"{"Run":{"parameter":["#, &body, r#","x"]}}"#].concat();
        let held: Vec<TreePermit> = (0..TREE_PERMITS).map(|_| TreePermit::acquire()).collect();
        let parser = thread::spawn(move || parse_request(text.as_bytes()));
        thread::sleep(Duration::from_millis(100));
        assert!(
            !parser.is_finished(),
            "a large tree was built without a permit"
        );
        drop(held);
        let error = match parser.join() {
            Ok(Err(error)) => error,
            other => panic!("expected an error reply, got {other:?}"),
        };
        assert_eq!(error.code, ERROR_INVALID_REQUEST);
        assert_eq!(
            error.message,
            format!(
                "wrong type of 'parameter[{LARGE_TREE_BYTES}]': expected a number, found a string"
            )
        );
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
            assert_eq!(fast, parse_tree(text).ok(), "{text}");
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
        // Duplicate keys: the last one wins, as before the fast path existed.
        assert_eq!(
            parse_request(br#"{"Run":{"parameter":[1],"parameter":[2]}}"#),
            Ok(Request::Run(RunRequest {
                parameter: vec![2.0],
                ..RunRequest::default()
            }))
        );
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
