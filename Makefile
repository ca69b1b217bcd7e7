# atrgen — the two commands a fresh machine needs are `make demo` and `make test`.
PYTHON    ?= python3
VENV      := .venv
PY        := $(VENV)/bin/python
ATRGEN    := $(VENV)/bin/atrgen
# One cargo target directory for the runtime and every generated crate, so
# serde & co. are compiled once per machine, not once per crate.
export CARGO_TARGET_DIR ?= $(CURDIR)/target

.PHONY: setup test lint test-rust test-python demo bench clean mutants

setup: $(VENV)/.installed

# setuptools notes at length that an editable install with a package-dir mapping finds modules through a
# path finder; that is intended here, so that one warning is silenced (any other still shows).
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	PYTHONWARNINGS="ignore:Editable installation" $(PY) -m pip install --quiet -e '.[test]'
	touch $@

test: setup lint test-rust test-python

# Python style and types, kept by tools (configured in pyproject.toml): ruff lint, ruff format check, mypy --strict.
lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

# solver_runtime/ is a workspace: the optimizer (atrgen_runtime), the server crate (server/) and the
# Python bindings (python/, atrgen_python). The bindings have no Rust tests (a test binary would link
# libpython): tests/test_inprocess.py builds and drives them from Python.
test-rust:
	cd solver_runtime && cargo fmt --all --check
	cd solver_runtime && cargo clippy --workspace --all-targets --quiet -- -D warnings
	cd solver_runtime && cargo test --workspace --exclude atrgen_python --quiet

test-python: setup
	$(PY) -m pytest -q -rs

demo: setup
	$(ATRGEN) build
	$(ATRGEN) sim --case 2 --out out/demo

# The bench extra (opengen) is also in the test extra: tests/test_server.py uses OpEn's TCP client.
bench: setup
	$(PY) -m pip install --quiet -e '.[test,bench]'
	$(ATRGEN) bench --out out/bench

# Mutation testing of the optimizer (docs/TESTING.md): not part of `make test`, it takes
# about 1.5 hours for the 817 mutants with one job on the loaded two-core machine
# (2026-12-15). cargo-mutants copies the crate and builds each copy in its own target
# directory, so the shared CARGO_TARGET_DIR is unset for it (mutated builds must not land
# there). Doctests are left out (`--tests`): they only restate the README example; so is
# debug info (CARGO_PROFILE_DEV_DEBUG=0), which only slows down linking the test binaries.
MUTANTS_VERSION := 27.1.0
MUTANTS_JOBS    ?= 2
mutants:
	command -v cargo-mutants >/dev/null || cargo install cargo-mutants --locked --version $(MUTANTS_VERSION)
	mkdir -p out
	cd solver_runtime && env -u CARGO_TARGET_DIR CARGO_PROFILE_DEV_DEBUG=0 cargo mutants --jobs $(MUTANTS_JOBS) \
		-f 'src/panoc/*' -f 'src/alm/*' -f src/lbfgs.rs -f 'src/constraints/*' \
		--output ../out $(MUTANTS_ARGS) -- --tests

clean:
	rm -rf $(VENV) target generated/*/ out
