//! The workload replay of `NAME-bench`: a recorded workload through the solver in-process, every solve
//! recorded.
//!
//! ```text
//! NAME-bench WORKLOAD RESULTS [--mode warm|cold] [--repeat K] [--tolerance EPS]
//! ```
//! WORKLOAD: magic `ATRWKLD1`, u64 rows, u64 parameters per row, then the rows (f64, little-endian).
//! RESULTS: magic `ATRRES01`, u64 rows, u64 decision variables, then per solve 8 f64
//! (wall s, solver s, exit code, outer iterations, inner iterations, cost, ‖F2‖, penalty) and the solution.
//! Exit codes: 0 Converged, 1 NotConvergedIterations, 2 NotConvergedOutOfTime, 3 error.
//!
//! `warm` continues from the previous solution and multipliers (and, without F1, the penalty) with
//! `Optimizer::solve_continued`, as the server does within a connection; `cold` starts every solve from u = 0 with the default penalty. `--repeat K` replays the
//! workload K times (for profilers) and records the last pass. `--tolerance` replaces the generated
//! inner tolerance (and the initial one, when larger), to trade time for accuracy. A one-line JSON summary
//! goes to stdout.

use std::io::{Read, Write};
use std::process::ExitCode;
use std::time::Instant;

use atrgen_runtime::{ExitStatus, Optimizer, ProblemFunctions, Settings, SolverError};

const WORKLOAD_MAGIC: &[u8; 8] = b"ATRWKLD1";
const RESULTS_MAGIC: &[u8; 8] = b"ATRRES01";
const RECORD_FIELDS: usize = 8;

struct Args {
    workload: String,
    results: String,
    warm: bool,
    repeat: usize,
    tolerance: Option<f64>,
}

fn usage(program: &str) -> String {
    format!("usage: {program} WORKLOAD RESULTS [--mode warm|cold] [--repeat K] [--tolerance EPS]")
}

fn parse_args<I: IntoIterator<Item = String>>(program: &str, args: I) -> Result<Args, String> {
    let mut positional = Vec::new();
    let mut warm = true;
    let mut repeat = 1_usize;
    let mut tolerance = None;
    let mut it = args.into_iter();
    while let Some(arg) = it.next() {
        match arg.as_str() {
            "--mode" => match it.next().as_deref() {
                Some("warm") => warm = true,
                Some("cold") => warm = false,
                other => {
                    return Err(format!(
                        "--mode: got {other:?}, expected warm or cold\n{}",
                        usage(program)
                    ))
                }
            },
            "--repeat" => {
                let value = it.next();
                repeat = match value.as_deref().map(str::parse::<usize>) {
                    Some(Ok(k)) if k >= 1 => k,
                    _ => {
                        return Err(format!(
                            "--repeat: got {value:?}, expected an integer >= 1\n{}",
                            usage(program)
                        ))
                    }
                };
            }
            "--tolerance" => {
                let value = it.next();
                tolerance = match value.as_deref().map(str::parse::<f64>) {
                    Some(Ok(t)) if t.is_finite() && t > 0.0 => Some(t),
                    _ => {
                        return Err(format!(
                            "--tolerance: got {value:?}, expected a positive number\n{}",
                            usage(program)
                        ))
                    }
                };
            }
            "-h" | "--help" => return Err(usage(program)),
            _ if arg.starts_with("--") => {
                return Err(format!("unknown option {arg:?}\n{}", usage(program)))
            }
            _ => positional.push(arg),
        }
    }
    match <[String; 2]>::try_from(positional) {
        Ok([workload, results]) => Ok(Args {
            workload,
            results,
            warm,
            repeat,
            tolerance,
        }),
        Err(p) => Err(format!(
            "expected WORKLOAD and RESULTS, got {} positional argument(s)\n{}",
            p.len(),
            usage(program)
        )),
    }
}

fn u64_at(data: &[u8], offset: usize) -> u64 {
    let mut word = [0_u8; 8];
    word.copy_from_slice(&data[offset..offset + 8]);
    u64::from_le_bytes(word)
}

/// The workload's rows, each of length `n_p`.
fn read_workload(path: &str, n_p: usize) -> Result<(usize, Vec<f64>), String> {
    let mut data = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut data))
        .map_err(|e| format!("cannot read workload {path:?}: {e}"))?;
    if data.len() < 24 || &data[0..8] != WORKLOAD_MAGIC {
        return Err(format!("workload {path:?}: not an ATRWKLD1 file"));
    }
    let rows = usize::try_from(u64_at(&data, 8))
        .map_err(|_| format!("workload {path:?}: row count too large"))?;
    let cols = usize::try_from(u64_at(&data, 16))
        .map_err(|_| format!("workload {path:?}: column count too large"))?;
    if cols != n_p {
        return Err(format!(
            "workload {path:?}: {cols} parameters per problem, expected {n_p}"
        ));
    }
    let expected = rows
        .checked_mul(cols)
        .and_then(|n| n.checked_mul(8))
        .and_then(|n| n.checked_add(24));
    if expected != Some(data.len()) {
        return Err(format!(
            "workload {path:?}: {} bytes, expected 24 + 8 x {rows} x {cols}",
            data.len()
        ));
    }
    let values = data[24..]
        .chunks_exact(8)
        .map(|c| {
            let mut word = [0_u8; 8];
            word.copy_from_slice(c);
            f64::from_le_bytes(word)
        })
        .collect();
    Ok((rows, values))
}

fn exit_code(status: ExitStatus) -> f64 {
    match status {
        ExitStatus::Converged => 0.0,
        ExitStatus::NotConvergedIterations => 1.0,
        ExitStatus::NotConvergedOutOfTime => 2.0,
    }
}

fn run<P: ProblemFunctions>(
    program: &str,
    args: &Args,
    make_solver: impl Fn(Settings) -> Result<Optimizer<P>, SolverError>,
    mut settings: Settings,
) -> Result<String, String> {
    if let Some(t) = args.tolerance {
        settings.tolerance = t;
        settings.initial_tolerance = settings.initial_tolerance.max(t);
    }
    let tolerance = settings.tolerance;
    let mut solver = make_solver(settings).map_err(|e| format!("cannot create the solver: {e}"))?;
    let dims = solver.dimensions();
    let (rows, params) = read_workload(&args.workload, dims.n_p)?;
    let mut u = vec![0.0; dims.n_u];
    let mut warm_u = vec![0.0; dims.n_u];
    let mut warm_y = vec![0.0; dims.n_f1];
    let width = RECORD_FIELDS + dims.n_u;
    let mut records = vec![0.0_f64; rows * width];
    let (mut converged, mut errors) = (0_usize, 0_usize);
    let started = Instant::now();
    for pass in 0..args.repeat {
        let mut have_warm = false;
        let mut warm_penalty: Option<f64> = None;
        warm_u.iter_mut().for_each(|x| *x = 0.0);
        let last = pass + 1 == args.repeat;
        for (k, p) in params.chunks_exact(dims.n_p).enumerate() {
            // Same warm-start policy as the server within one connection.
            u.copy_from_slice(&warm_u);
            if !args.warm {
                u.iter_mut().for_each(|x| *x = 0.0);
            }
            let y0 = if args.warm && have_warm {
                Some(&warm_y[..])
            } else {
                None
            };
            let c0 = if args.warm {
                crate::session::warm_penalty(dims.n_f1, warm_penalty)
            } else {
                None
            };
            let t0 = Instant::now();
            let result = if args.warm && have_warm {
                solver.solve_continued(p, &mut u, y0, c0)
            } else {
                solver.solve(p, &mut u, y0, c0)
            };
            let wall = t0.elapsed().as_secs_f64();
            let rec = &mut records[k * width..(k + 1) * width];
            rec[0] = wall;
            match result {
                Ok(status) => {
                    rec[1] = status.solve_time.as_secs_f64();
                    rec[2] = exit_code(status.exit_status);
                    rec[3] = status.num_outer_iterations as f64;
                    rec[4] = status.num_inner_iterations as f64;
                    rec[5] = status.cost;
                    rec[6] = status.f2_norm;
                    rec[7] = status.penalty;
                    rec[RECORD_FIELDS..].copy_from_slice(&u);
                    warm_u.copy_from_slice(&u);
                    warm_y.copy_from_slice(solver.multipliers());
                    have_warm = true;
                    warm_penalty = Some(status.penalty);
                    if last && matches!(status.exit_status, ExitStatus::Converged) {
                        converged += 1;
                    }
                }
                Err(e) => {
                    rec[1..].iter_mut().for_each(|x| *x = 0.0);
                    rec[2] = 3.0;
                    if last {
                        errors += 1;
                        if errors == 1 {
                            eprintln!("{program}: solve {k} failed: {e}");
                        }
                    }
                }
            }
        }
    }
    let total = started.elapsed().as_secs_f64();
    let mut out = Vec::with_capacity(24 + records.len() * 8);
    out.extend_from_slice(RESULTS_MAGIC);
    out.extend_from_slice(&(rows as u64).to_le_bytes());
    out.extend_from_slice(&(dims.n_u as u64).to_le_bytes());
    for v in &records {
        out.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::File::create(&args.results)
        .and_then(|mut f| f.write_all(&out))
        .map_err(|e| format!("cannot write results {:?}: {e}", args.results))?;
    let floats = solver.cache_size_floats();
    let fields = format!(
        "\"solves\":{rows},\"repeat\":{},\"tolerance\":{},\"mode\":\"{}\",\"converged\":{converged},\"errors\":{errors},\
         \"total_s\":{total},\"cache_size_floats\":{floats},\"cache_size_bytes\":{}",
        args.repeat,
        tolerance,
        if args.warm { "warm" } else { "cold" },
        floats * std::mem::size_of::<f64>()
    );
    Ok(format!("{{{fields}}}"))
}

/// The whole `main` of `NAME-bench`: `make_solver` builds the solver from `settings` (the generated
/// ones, with `--tolerance` applied). Bad arguments exit 2, a failed replay 1.
pub fn run_main<P: ProblemFunctions>(
    make_solver: impl Fn(Settings) -> Result<Optimizer<P>, SolverError>,
    settings: Settings,
) -> ExitCode {
    let mut argv = std::env::args();
    // The binary's own name (`NAME-bench`), not the path it was started by.
    let program = argv
        .next()
        .as_deref()
        .and_then(|path| std::path::Path::new(path).file_name())
        .map_or_else(
            || "bench".to_string(),
            |name| name.to_string_lossy().into_owned(),
        );
    let args = match parse_args(&program, argv) {
        Ok(a) => a,
        Err(msg) => {
            eprintln!("{msg}");
            return ExitCode::from(2);
        }
    };
    match run(&program, &args, make_solver, settings) {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(msg) => {
            eprintln!("{program}: {msg}");
            ExitCode::FAILURE
        }
    }
}
