# atrgen — the two commands a fresh machine needs are `make demo` and `make test`.
PYTHON    ?= python3
VENV      := .venv
PY        := $(VENV)/bin/python
ATRGEN    := $(VENV)/bin/atrgen
# One cargo target directory for the runtime and every generated crate, so
# serde & co. are compiled once per machine, not once per crate.
export CARGO_TARGET_DIR ?= $(CURDIR)/target

.PHONY: setup test test-rust test-python demo bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

test: setup test-rust test-python

# solver_runtime/ is a workspace: the optimizer (atrgen_runtime), the server crate (server/) and the
# Python bindings (python/, atrgen_python). The bindings have no Rust tests (a test binary would link
# libpython): tests/test_inprocess.py builds and drives them from Python.
test-rust:
	cd solver_runtime && cargo fmt --all --check
	cd solver_runtime && cargo clippy --workspace --all-targets --quiet -- -D warnings
	cd solver_runtime && cargo test --workspace --exclude atrgen_python --quiet

test-python: setup
	$(PY) -m pytest -q

demo: setup
	$(ATRGEN) build
	$(ATRGEN) sim --case 2 --out out/demo

# Optimization Engine (opengen) is a benchmark-only dependency.
bench: setup
	$(PY) -m pip install --quiet -e '.[test,bench]'
	$(ATRGEN) bench --out out/bench

clean:
	rm -rf $(VENV) target generated/*/ out
