# quovla — the jobs a user and CI run. `make test` is what CI gates on.
CARGO ?= cargo
VENV ?= .venv
PYTHON := $(VENV)/bin/python
FIXTURES := fixtures

.PHONY: all build test rust-test peer-test lint fmt demo inspect-fixtures venv fixtures bench fuzz-check

all: build

build:
	$(CARGO) build --release -p quovla

## The main job on the bundled fixtures (grows into convert → validate → train).
demo: build
	@for f in $$(ls -d $(FIXTURES)/mcap/*.mcap $(FIXTURES)/ros1/*.bag $(FIXTURES)/ros2/*/ 2>/dev/null | head -3); do \
		echo "== quovla inspect $$f"; target/release/quovla inspect $$f || exit 1; \
		echo "== quovla cat $$f --topic /task --json"; target/release/quovla cat $$f --topic /task --json | head -2 || exit 1; \
	done

## Everything CI checks: formatting, lints, Rust tests, and the peer tests against Python readers/writers.
test: lint rust-test peer-test

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

rust-test:
	$(CARGO) test --workspace

venv: $(VENV)/.installed

$(VENV)/.installed: tests/requirements.txt
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check -r tests/requirements.txt
	touch $@

peer-test: venv
	$(CARGO) build -p quovla
	QUOVLA_BIN=$${CARGO_TARGET_DIR:-target}/debug/quovla $(PYTHON) -m pytest -q tests/peer

fixtures: venv
	$(PYTHON) tools/gen_fixtures.py --out $(FIXTURES)

fmt:
	$(CARGO) fmt --all

bench: venv
	bash bench/run.sh
