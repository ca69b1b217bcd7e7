//! # atrgen_python
//!
//! In-process Python bindings of an atrgen-generated solver (PyO3, stable ABI `abi3-py310`). A
//! generated crate built with its cargo feature `python` adds one line,
//! `atrgen_python::python_module!(NAME, Functions, new_solver);`, and becomes the extension module
//! `NAME` with one class, `Solver`:
//!
//! ```text
//! solver = NAME.Solver()
//! result = solver.solve(p, initial_guess=None, initial_y=None, initial_penalty=None)
//! ```
//!
//! `solve` answers like `atrgen.client.SolverClient.solve` over TCP: an `atrgen.client.SolveResult`,
//! or `atrgen.errors.SolverError(code, message)` with the server's codes and messages, because a
//! `Solver` *is* a server session ([`atrgen_server::Session`]): the same length checks (3003, 1600,
//! 1700), the same failure reports (2000) and the same warm start (previous solution and multipliers,
//! and the previous penalty for a problem without F1, unless given). Inputs the TCP client refuses before sending (not numbers, not finite, a
//! bad penalty) raise `atrgen.errors.ConfigError` naming the argument, as the client does.
//!
//! Contiguous float64 arrays are read in place; anything else (lists, other dtypes) goes through
//! `atrgen.inprocess.as_vector`, the Python-side conversion. The values are copied once into
//! buffers of the call before the GIL is released for the solve, so another Python thread writing
//! the same array cannot race it. One `Solver` may be shared by threads: a mutex serialises its
//! solves (it is taken only while the GIL is released, so a waiting thread never holds the GIL).
#![deny(missing_docs)]

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Mutex, MutexGuard};
use std::time::Instant;

use atrgen_runtime::{Dimensions, ExitStatus, Optimizer, ProblemFunctions, SolverError};
use atrgen_server::protocol::{RequestError, ERROR_SOLVER_FAILED};
use atrgen_server::{Session, SolveInputs, Solvers};
use numpy::{PyArray1, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyString, PyType};
use pyo3::{intern, IntoPyObjectExt};

pub use numpy;
pub use pyo3;

/// One list for the fields of `atrgen.client.SolveResult`, in its order: it makes the [`Outcome`] a
/// solve hands back, the names `SolveResult` is checked against ([`RESULT_FIELDS`]) and the
/// `(name, value)` pairs of a result ([`Outcome::into_fields`]).
macro_rules! solve_result_fields {
    ($($(#[$doc:meta])* $field:ident: $type:ty,)+) => {
        /// What one solve hands back across the GIL: owned, so the session's lock is released
        /// before any Python object is made.
        struct Outcome {
            $($(#[$doc])* $field: $type,)+
        }

        /// The fields of `atrgen.client.SolveResult`, which every result sets.
        const RESULT_FIELDS: &[&str] = &[$(stringify!($field)),+];

        impl Outcome {
            /// The `(name, value)` pairs of the result (names interned once per process).
            fn into_fields(
                self,
                py: Python<'_>,
            ) -> PyResult<[(&Bound<'_, PyString>, Bound<'_, PyAny>); RESULT_FIELDS.len()]> {
                Ok([$((intern!(py, stringify!($field)), self.$field.into_field(py)?),)+])
            }
        }
    };
}

solve_result_fields! {
    solution: Vec<f64>,
    exit_status: ExitStatus,
    num_outer_iterations: usize,
    num_inner_iterations: usize,
    last_problem_norm_fpr: f64,
    delta_y_norm_over_c: f64,
    f2_norm: f64,
    solve_time_ms: f64,
    penalty: f64,
    lagrange_multipliers: Vec<f64>,
    cost: f64,
    /// Set by `solve` once the outcome is back (the solve's own time is `solve_time_ms`).
    round_trip_ms: f64,
}

/// A field's value as the Python object a `SolveResult` holds.
trait ResultField {
    fn into_field(self, py: Python<'_>) -> PyResult<Bound<'_, PyAny>>;
}

impl ResultField for f64 {
    fn into_field(self, py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
        self.into_bound_py_any(py)
    }
}

impl ResultField for usize {
    fn into_field(self, py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
        self.into_bound_py_any(py)
    }
}

/// A read-only float64 array owning the values (no copy), as the TCP client's results are read-only.
impl ResultField for Vec<f64> {
    fn into_field(self, py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
        let array = PyArray1::from_vec(py, self);
        // SAFETY: the array was just created here and nobody else holds it; clearing
        // NPY_ARRAY_WRITEABLE is what numpy's PyArray_CLEARFLAGS does.
        unsafe {
            (*array.as_array_ptr()).fields.flags &= !numpy::npyffi::NPY_ARRAY_WRITEABLE;
        }
        Ok(array.into_any())
    }
}

/// The variant's name, interned once per process.
impl ResultField for ExitStatus {
    fn into_field(self, py: Python<'_>) -> PyResult<Bound<'_, PyAny>> {
        let name = match self {
            ExitStatus::Converged => intern!(py, "Converged"),
            ExitStatus::NotConvergedIterations => intern!(py, "NotConvergedIterations"),
            ExitStatus::NotConvergedOutOfTime => intern!(py, "NotConvergedOutOfTime"),
        };
        Ok(name.clone().into_any())
    }
}

/// What the binding hands results and errors to, looked up once per extension module.
struct PythonSide {
    /// `atrgen.client.SolveResult`.
    solve_result: Py<PyType>,
    /// True when `SolveResult` is a plain dataclass with exactly [`RESULT_FIELDS`]: a result is then
    /// made by `object.__new__` and its `__dict__` filled, as its generated frozen `__init__` would,
    /// without that `__init__`'s twelve `object.__setattr__` calls (a few µs a solve).
    fill_dict: bool,
    /// `object.__new__`.
    object_new: Py<PyAny>,
    /// `atrgen.errors.SolverError`.
    solver_error: Py<PyAny>,
    /// `atrgen.errors.ConfigError`.
    config_error: Py<PyAny>,
    /// `atrgen.inprocess.as_vector(name, value)`: any other input as a checked float64 array.
    as_vector: Py<PyAny>,
}

static PYTHON_SIDE: PyOnceLock<PythonSide> = PyOnceLock::new();

fn python_side(py: Python<'_>) -> PyResult<&PythonSide> {
    PYTHON_SIDE.get_or_try_init(py, || {
        // atrgen.client re-exports these whichever way the client is laid out.
        let client = py.import("atrgen.client")?;
        let errors = py.import("atrgen.errors")?;
        let inprocess = py.import("atrgen.inprocess")?;
        let solve_result = client.getattr("SolveResult")?.cast_into::<PyType>()?;
        let fill_dict = plain_dataclass_with_result_fields(py, &solve_result)?;
        let solver_error = match client.getattr("SolverError") {
            Ok(class) => class,
            Err(_) => errors.getattr("SolverError")?,
        };
        Ok(PythonSide {
            solve_result: solve_result.unbind(),
            fill_dict,
            object_new: py
                .import("builtins")?
                .getattr("object")?
                .getattr("__new__")?
                .unbind(),
            solver_error: solver_error.unbind(),
            config_error: errors.getattr("ConfigError")?.unbind(),
            as_vector: inprocess.getattr("as_vector")?.unbind(),
        })
    })
}

/// Whether `class` is a dataclass whose fields are exactly [`RESULT_FIELDS`], with a `__dict__`
/// (no `__slots__`) and no `__post_init__` to run.
fn plain_dataclass_with_result_fields(py: Python<'_>, class: &Bound<'_, PyType>) -> PyResult<bool> {
    let fields = py.import("dataclasses")?.getattr("fields")?.call1((class,));
    let Ok(fields) = fields else {
        return Ok(false); // not a dataclass
    };
    let mut names = Vec::new();
    for field in fields.try_iter()? {
        names.push(field?.getattr("name")?.extract::<String>()?);
    }
    let same = names.len() == RESULT_FIELDS.len()
        && RESULT_FIELDS.iter().all(|f| names.iter().any(|n| n == f));
    Ok(same && !class.hasattr("__slots__")? && !class.hasattr("__post_init__")?)
}

/// `SolverError(code, message)` of a request error.
fn solver_error(py: Python<'_>, error: RequestError) -> PyErr {
    match python_side(py) {
        Ok(side) => match side
            .solver_error
            .bind(py)
            .call1((error.code, error.message))
        {
            Ok(exception) => PyErr::from_value(exception),
            Err(e) => e,
        },
        Err(e) => e,
    }
}

/// `ConfigError(message)`.
fn config_error(py: Python<'_>, message: String) -> PyErr {
    match python_side(py) {
        Ok(side) => match side.config_error.bind(py).call1((message,)) {
            Ok(exception) => PyErr::from_value(exception),
            Err(e) => e,
        },
        Err(e) => e,
    }
}

/// A non-finite number as Python's `repr` writes it.
fn python_repr(x: f64) -> &'static str {
    if x.is_nan() {
        "nan"
    } else if x > 0.0 {
        "inf"
    } else {
        "-inf"
    }
}

/// The values of the vector argument `name`: a contiguous 1-D float64 array is read in place, anything
/// else is converted (and checked) by `atrgen.inprocess.as_vector`. Non-finite entries raise
/// `ConfigError` naming the first one, as the TCP client does.
fn vector(py: Python<'_>, name: &'static str, value: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    if let Ok(array) = value.cast::<PyArray1<f64>>() {
        if array.is_contiguous() {
            let view = array.readonly();
            let values = view.as_slice()?;
            if let Some(i) = values.iter().position(|x| !x.is_finite()) {
                let shown = python_repr(values[i]);
                return Err(config_error(
                    py,
                    format!("{name}[{i}] = {shown}: expected a finite number"),
                ));
            }
            return Ok(values.to_vec());
        }
    }
    let converted = python_side(py)?.as_vector.bind(py).call1((name, value))?;
    let array = converted.cast::<PyArray1<f64>>().map_err(|_| {
        PyTypeError::new_err(format!(
            "atrgen.inprocess.as_vector({name}) returned no 1-D float64 array"
        ))
    })?;
    Ok(array.readonly().as_slice()?.to_vec())
}

/// The optional `initial_penalty`: a positive finite number (`ConfigError` otherwise, as the client).
fn penalty(py: Python<'_>, value: Option<&Bound<'_, PyAny>>) -> PyResult<Option<f64>> {
    let Some(value) = value else {
        return Ok(None);
    };
    match value.extract::<f64>() {
        Ok(c) if c.is_finite() && c > 0.0 => Ok(Some(c)),
        _ => {
            let shown = value
                .repr()
                .map(|r| r.to_string())
                .unwrap_or_else(|_| "?".into());
            Err(config_error(
                py,
                format!("initial_penalty = {shown}: expected a positive finite number"),
            ))
        }
    }
}

/// The generic part of a generated `Solver` class: a server session behind a mutex.
pub struct Binding<P: ProblemFunctions + Send + 'static> {
    session: Mutex<Session<P>>,
    /// Makes the session's solver (none kept spare: a reset drops it, as the server does after a panic).
    solvers: Solvers<P>,
    dims: Dimensions,
}

impl<P: ProblemFunctions + Send + 'static> Binding<P> {
    /// A binding whose solver `make_solver` creates (now once, to fail early and read the dimensions,
    /// then on the first solve and after a reset).
    pub fn new<F>(py: Python<'_>, make_solver: F) -> PyResult<Self>
    where
        F: Fn() -> Result<Optimizer<P>, SolverError> + Send + Sync + 'static,
    {
        python_side(py)?;
        let dims = match make_solver() {
            Ok(solver) => solver.dimensions(),
            Err(e) => {
                return Err(solver_error(
                    py,
                    RequestError {
                        code: ERROR_SOLVER_FAILED,
                        message: format!("could not create the solver: {e}"),
                    },
                ))
            }
        };
        Ok(Binding {
            session: Mutex::new(Session::new()),
            solvers: Solvers::new(Box::new(make_solver), 0),
            dims,
        })
    }

    fn lock(&self) -> MutexGuard<'_, Session<P>> {
        // A panic is caught inside the lock (and resets the session), so a poisoned lock holds a
        // usable session; reset it all the same.
        self.session.lock().unwrap_or_else(|poisoned| {
            let mut session = poisoned.into_inner();
            session.reset();
            session
        })
    }

    /// `solve(parameter, initial_guess=None, initial_y=None, initial_penalty=None)`; see the crate docs.
    pub fn solve<'py>(
        &self,
        py: Python<'py>,
        parameter: &Bound<'py, PyAny>,
        initial_guess: Option<&Bound<'py, PyAny>>,
        initial_y: Option<&Bound<'py, PyAny>>,
        initial_penalty: Option<&Bound<'py, PyAny>>,
        initial_lagrange_multipliers: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let started = Instant::now();
        let initial_y =
            match (initial_y, initial_lagrange_multipliers) {
                (Some(_), Some(_)) => return Err(config_error(
                    py,
                    "initial_y and initial_lagrange_multipliers: both given, expected at most one \
                     (they are the same argument)"
                        .to_string(),
                )),
                (y, None) | (None, y) => y,
            };
        let p = vector(py, "parameter", parameter)?;
        let u0 = initial_guess
            .map(|v| vector(py, "initial_guess", v))
            .transpose()?;
        let y0 = initial_y.map(|v| vector(py, "initial_y", v)).transpose()?;
        let c0 = penalty(py, initial_penalty)?;
        let inputs = SolveInputs {
            parameter: &p,
            initial_guess: u0.as_deref(),
            initial_lagrange_multipliers: y0.as_deref(),
            initial_penalty: c0,
        };
        let outcome = py.detach(|| self.solve_detached(inputs));
        let mut outcome = outcome.map_err(|e| solver_error(py, e))?;
        outcome.round_trip_ms = started.elapsed().as_secs_f64() * 1000.0;
        result(py, outcome)
    }

    /// The solve itself, without the GIL: the session's lock is taken and given back here.
    fn solve_detached(&self, inputs: SolveInputs<'_>) -> Result<Outcome, RequestError> {
        let mut session = self.lock();
        let solved = catch_unwind(AssertUnwindSafe(|| {
            session.solve(inputs, &self.solvers).map(|s| Outcome {
                exit_status: s.status.exit_status,
                num_outer_iterations: s.status.num_outer_iterations,
                num_inner_iterations: s.status.num_inner_iterations,
                last_problem_norm_fpr: s.status.last_problem_norm_fpr,
                delta_y_norm_over_c: s.status.delta_y_norm_over_c,
                f2_norm: s.status.f2_norm,
                solve_time_ms: s.status.solve_time.as_secs_f64() * 1000.0,
                penalty: s.status.penalty,
                cost: s.status.cost,
                solution: s.solution.to_vec(),
                lagrange_multipliers: s.multipliers.to_vec(),
                round_trip_ms: 0.0,
            })
        }));
        match solved {
            Ok(outcome) => outcome,
            Err(_) => {
                // The solver may be half-updated: the next solve builds a fresh one.
                session.reset();
                Err(RequestError {
                    code: ERROR_SOLVER_FAILED,
                    message: "solver failed: internal panic (this Solver's state was reset)"
                        .to_string(),
                })
            }
        }
    }

    /// Forgets the warm start (and the solver): the next solve starts as a new connection's first.
    pub fn reset(&self, py: Python<'_>) {
        py.detach(|| self.lock().reset());
    }

    /// `{"n_u", "n_p", "n_f1", "n_f2"}`, as in the crate's atrgen.json.
    pub fn dimensions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("n_u", self.dims.n_u)?;
        d.set_item("n_p", self.dims.n_p)?;
        d.set_item("n_f1", self.dims.n_f1)?;
        d.set_item("n_f2", self.dims.n_f2)?;
        Ok(d)
    }
}

/// The `atrgen.client.SolveResult` of `outcome`.
fn result(py: Python<'_>, outcome: Outcome) -> PyResult<Bound<'_, PyAny>> {
    let side = python_side(py)?;
    let values = outcome.into_fields(py)?;
    let class = side.solve_result.bind(py);
    if side.fill_dict {
        let instance = side.object_new.bind(py).call1((class,))?;
        let dict = instance
            .getattr(intern!(py, "__dict__"))?
            .cast_into::<PyDict>()?;
        for (key, value) in values {
            dict.set_item(key, value)?;
        }
        Ok(instance)
    } else {
        let kwargs = PyDict::new(py);
        for (key, value) in values {
            kwargs.set_item(key, value)?;
        }
        class.call((), Some(&kwargs))
    }
}

/// Defines the extension module `$module` (a `#[pymodule]`) with the class `Solver` over the problem
/// functions `$functions`, whose solver `$make_solver()` creates, and the constants `CRATE_NAME` and
/// `CRATE_VERSION` (the generated crate's, whose build metadata is the hash of its sources: atrgen
/// compares it with atrgen.json to tell a stale module). The calling crate must name this crate
/// `atrgen_python` in its dependencies.
#[macro_export]
macro_rules! python_module {
    ($module:ident, $functions:ty, $make_solver:path) => {
        /// The Python extension module (cargo feature `python`).
        mod python_module {
            // `$functions` and `$make_solver` are written at the call site, one module up.
            #[allow(unused_imports)]
            use super::*;
            use atrgen_python::pyo3::prelude::*;
            use atrgen_python::pyo3::types::{PyAny, PyDict};

            /// The solver, with the `solve` of `atrgen.client.SolverClient`; see the crate `atrgen_python`.
            #[pyclass(name = "Solver", frozen)]
            #[pyo3(crate = "atrgen_python::pyo3")]
            pub struct Solver(atrgen_python::Binding<$functions>);

            #[pymethods]
            #[pyo3(crate = "atrgen_python::pyo3")]
            impl Solver {
                #[new]
                fn new(py: Python<'_>) -> PyResult<Self> {
                    atrgen_python::Binding::new(py, $make_solver).map(Solver)
                }

                /// Solves for `parameter`; omitted initial values default to this object's previous solve.
                #[pyo3(signature = (parameter, initial_guess=None, initial_y=None, initial_penalty=None, *, initial_lagrange_multipliers=None))]
                fn solve<'py>(
                    &self,
                    py: Python<'py>,
                    parameter: &Bound<'py, PyAny>,
                    initial_guess: Option<&Bound<'py, PyAny>>,
                    initial_y: Option<&Bound<'py, PyAny>>,
                    initial_penalty: Option<&Bound<'py, PyAny>>,
                    initial_lagrange_multipliers: Option<&Bound<'py, PyAny>>,
                ) -> PyResult<Bound<'py, PyAny>> {
                    self.0.solve(
                        py,
                        parameter,
                        initial_guess,
                        initial_y,
                        initial_penalty,
                        initial_lagrange_multipliers,
                    )
                }

                /// Forgets the warm start: the next solve starts like a new connection's first.
                fn reset(&self, py: Python<'_>) {
                    self.0.reset(py)
                }

                /// `{"n_u", "n_p", "n_f1", "n_f2"}`, as in the crate's atrgen.json.
                #[getter]
                fn dimensions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
                    self.0.dimensions(py)
                }
            }

            #[pymodule]
            #[pyo3(crate = "atrgen_python::pyo3")]
            fn $module(m: &Bound<'_, PyModule>) -> PyResult<()> {
                m.add_class::<Solver>()?;
                m.add("CRATE_NAME", env!("CARGO_PKG_NAME"))?;
                m.add("CRATE_VERSION", env!("CARGO_PKG_VERSION"))?;
                Ok(())
            }
        }
    };
}
