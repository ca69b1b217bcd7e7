//! The errors a solver can report. Not converging is not an error: see [`crate::SolverStatus`].

use std::fmt;

/// Why a construction or a solve failed.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub enum SolverError {
    /// A cost, gradient, constraint value or input was NaN or infinite.
    NotFiniteComputation {
        /// What was not finite (e.g. `"cost"`, `"gradient"`, `"initial guess"`).
        what: &'static str,
    },
    /// A projection produced a non-finite point.
    ProjectionFailed {
        /// The set that was projected onto (e.g. `"U"`, `"C"`, `"Y"`).
        what: &'static str,
    },
    /// A vector or set had the wrong length.
    DimensionMismatch {
        /// The vector or set concerned (e.g. `"parameter"`, `"initial guess"`).
        what: &'static str,
        /// The length required.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// A setting or a constraint-set parameter is out of its allowed range.
    InvalidSettings {
        /// The field concerned (e.g. `"tolerance"`, `"Ball2.radius"`).
        field: &'static str,
        /// The offending value (counts and booleans as numbers, durations in seconds).
        value: f64,
        /// The allowed range, in words.
        expected: &'static str,
    },
}

impl fmt::Display for SolverError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SolverError::NotFiniteComputation { what } => {
                write!(f, "non-finite value (NaN or infinity) in the {what}")
            }
            SolverError::ProjectionFailed { what } => {
                write!(f, "projection onto {what} produced a non-finite point")
            }
            SolverError::DimensionMismatch {
                what,
                expected,
                got,
            } => write!(f, "{what}: got length {got}, expected {expected}"),
            SolverError::InvalidSettings {
                field,
                value,
                expected,
            } => write!(f, "invalid {field}: got {value}, expected {expected}"),
        }
    }
}

impl std::error::Error for SolverError {}

/// `Ok` when `what` has the `expected` length, else [`SolverError::DimensionMismatch`]: the one
/// length check of the optimizer, the generated problem functions and the server.
pub fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), SolverError> {
    if expected == got {
        Ok(())
    } else {
        Err(SolverError::DimensionMismatch {
            what,
            expected,
            got,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_name_what_value_and_expectation() {
        let cases = [
            (
                SolverError::NotFiniteComputation { what: "gradient" },
                "non-finite value (NaN or infinity) in the gradient",
            ),
            (
                SolverError::ProjectionFailed { what: "U" },
                "projection onto U produced a non-finite point",
            ),
            (
                SolverError::DimensionMismatch {
                    what: "parameter",
                    expected: 112,
                    got: 3,
                },
                "parameter: got length 3, expected 112",
            ),
            (
                SolverError::InvalidSettings {
                    field: "lbfgs_memory",
                    value: 0.0,
                    expected: "an integer in [1, 1000]",
                },
                "invalid lbfgs_memory: got 0, expected an integer in [1, 1000]",
            ),
        ];
        for (e, msg) in cases {
            assert_eq!(e.to_string(), msg);
            let boxed: Box<dyn std::error::Error> = Box::new(e);
            assert_eq!(boxed.to_string(), msg);
        }
    }
}
