# quovla — the jobs a user and CI run. `make test` is what CI gates on.
CARGO ?= cargo
VENV ?= .venv
# The real openpi-client for the serve tests, in a venv of its own (it pins numpy < 2).
OPENPI_VENV ?= .venv-openpi
# Requests of the serve soak in `make test` (the debug binary answers ≈ 7 a second);
# `SERVE_SOAK=10000 make peer-test` is the full run.
SERVE_SOAK ?= 2000
# The MetaWorld closed loop's venv (sim/requirements.txt); `make sim` (sim/README.md).
SIM_VENV ?= .venv-sim
# LeRobot's PI05 on PyTorch (CPU), the reference of tests/pi05 (tests/pi05/requirements.txt).
PI05_VENV ?= .venv-pi05
# LeRobot 0.3.3 (reads LeRobot v2.1) for tests/lerobot21: a small venv that borrows the PI05
# venv's torch, av, pyarrow… through a .pth file (tests/lerobot21/requirements.txt).
LEROBOT21_VENV ?= .venv-lerobot21
PYTHON := $(VENV)/bin/python
FIXTURES := fixtures

.PHONY: all build test cuda-check rust-test peer-test pi05-test video-test report-test report-screenshot pi05-venv lint fmt demo convert validate chunk train sample serve venv openpi-venv fixtures bench sim sim-quick sim-test sim-venv lerobot21-test lerobot21-venv
OUT ?= out
QUOVLA := $${CARGO_TARGET_DIR:-target}/release/quovla

all: build

build:
	$(CARGO) build --release -p quovla

## The main job on the bundled fixtures: inspect one log of each format, convert all of them
## to a LeRobot v3.0 dataset, validate it, build the 50-step chunk dataset and validate that,
## train the tiny QuoVLA preset for a few minutes, and sample an action chunk from it.
demo: build
	@for f in $(FIXTURES)/mcap/episode_000.mcap $(FIXTURES)/ros1/episode_000.bag $(FIXTURES)/ros2/episode_000; do \
		echo "== quovla inspect $$f"; $(QUOVLA) inspect $$f || exit 1; \
	done
	@echo "== quovla cat $(FIXTURES)/ros1/episode_001.bag --topic /task --json"
	@$(QUOVLA) cat $(FIXTURES)/ros1/episode_001.bag --topic /task --json
	$(MAKE) --no-print-directory convert validate chunk train sample

## Logs → frame dataset ($(OUT)/fixtures-dataset) with the committed config.
convert: build
	$(QUOVLA) convert --config $(FIXTURES)/convert.toml --output $(OUT)/fixtures-dataset --overwrite $(FIXTURES)

validate: build
	$(QUOVLA) validate $(OUT)/fixtures-dataset --deep

## Frame dataset → 50-step chunk dataset ($(OUT)/fixtures-chunks), then validated against it.
chunk: build
	$(QUOVLA) chunk $(OUT)/fixtures-dataset --output $(OUT)/fixtures-chunks --overwrite
	$(QUOVLA) validate $(OUT)/fixtures-chunks --deep

## Chunk dataset → a trained tiny QuoVLA policy ($(OUT)/demo-run) with configs/demo.toml; prints
## the validation action MSE next to the mean-action baseline.
train: build
	$(QUOVLA) train --config configs/demo.toml

## One sampled action chunk from the demo run, next to the ground truth.
sample: build
	$(QUOVLA) sample --checkpoint $(OUT)/demo-run --dataset $(OUT)/fixtures-chunks

## The demo's policy behind openpi's WebSocket protocol on port 8000 (docs/serve.md), until Ctrl-C.
serve: build
	$(QUOVLA) serve --checkpoint $(OUT)/demo-run

## Everything CI checks: formatting, lints, Rust tests, and the peer tests against Python readers/writers.
test: lint cuda-check rust-test peer-test pi05-test video-test lerobot21-test report-test sim-test

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

## The CUDA build (`--features cuda`) linted on a machine without a GPU: nvcc and the CUDA
## headers from NVIDIA's PyPI wheels in a folder of their own (tools/cuda_requirements.txt, 0.3 GB),
## kernels for compute capability 9.0 (H100/H200); DESIGN §21.
cuda-check:
	CARGO=$(CARGO) bash tools/cuda_check.sh

## The venv first: the Rust tests' numpy and pyarrow checks run with its python (they fail
## under CI, where `CI` is set, when it or the shared samples are missing; crates/testkit).
## The test build also leaves target/debug/quovla, the binary peer-test and pi05-test run.
rust-test: venv
	QUOVLA_TEST_PYTHON=$(abspath $(PYTHON)) $(CARGO) test --workspace

venv: $(VENV)/.installed

$(VENV)/.installed: tests/requirements.txt
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check -r tests/requirements.txt
	touch $@

openpi-venv: $(OPENPI_VENV)/.installed

$(OPENPI_VENV)/.installed: tests/serve/requirements.txt
	python3 -m venv $(OPENPI_VENV)
	$(OPENPI_VENV)/bin/pip install --quiet --disable-pip-version-check -r tests/serve/requirements.txt
	touch $@

## The debug binary as the Rust tests build it (`cargo build -p quovla` would compile
## candle, parquet and gemm a second time, with the build's feature set instead of the tests').
peer-test: venv openpi-venv
	$(CARGO) test --workspace --no-run
	QUOVLA_BIN=$${CARGO_TARGET_DIR:-target}/debug/quovla QUOVLA_OPENPI_PYTHON=$(OPENPI_VENV)/bin/python \
		QUOVLA_SERVE_SOAK=$(SERVE_SOAK) $(PYTHON) -m pytest -q tests/peer

## quovla's model without the quotient block against LeRobot's PI05 (docs/pi05.md).
pi05-test: pi05-venv
	$(CARGO) test --workspace --no-run
	QUOVLA_BIN=$${CARGO_TARGET_DIR:-target}/debug/quovla $(PI05_VENV)/bin/python -m pytest -q tests/pi05

## quovla's video cameras against LeRobot 0.4.4 and PyAV, both ways, in the PI05 venv (tests/video/README.md).
video-test: pi05-venv
	$(CARGO) test --workspace --no-run
	QUOVLA_BIN=$${CARGO_TARGET_DIR:-target}/debug/quovla HF_HUB_OFFLINE=1 $(PI05_VENV)/bin/python -m pytest -q tests/video

## `quovla report`'s pages (fixtures' frame and chunk datasets, a short run) opened in headless
## Chromium over the DevTools protocol: no exception or console error, every image loads.
report-test: venv
	bash tests/report/install_chromium.sh
	$(CARGO) test --workspace --no-run
	QUOVLA_BIN=$${CARGO_TARGET_DIR:-target}/debug/quovla $(PYTHON) -m pytest -q tests/report

## docs/report-fixtures.png: the fixtures' frame-dataset report as Chromium shows it.
report-screenshot: venv
	bash tests/report/install_chromium.sh
	$(CARGO) test --workspace --no-run
	QUOVLA_BIN=$${CARGO_TARGET_DIR:-target}/debug/quovla QUOVLA_REPORT_SCREENSHOT=docs/report-fixtures.png \
		$(PYTHON) -m pytest -q tests/report -k "frames"

## quovla's LeRobot v2.1 output (export/convert --lerobot-version 2.1) loaded by LeRobot 0.3.3,
## and converted back by LeRobot 0.4.4's v2.1 → v3.0 script in the PI05 venv (tests/lerobot21).
lerobot21-test: lerobot21-venv
	$(CARGO) test --workspace --no-run
	QUOVLA_BIN=$${CARGO_TARGET_DIR:-target}/debug/quovla HF_HUB_OFFLINE=1 $(LEROBOT21_VENV)/bin/python -m pytest -q tests/lerobot21

lerobot21-venv: $(LEROBOT21_VENV)/.installed

# Its own site-packages first, then the PI05 venv's (torch etc.) through the .pth file.
$(LEROBOT21_VENV)/.installed: tests/lerobot21/requirements.txt | pi05-venv
	python3 -m venv $(LEROBOT21_VENV)
	$(LEROBOT21_VENV)/bin/pip install --quiet --disable-pip-version-check --no-deps -r tests/lerobot21/requirements.txt
	echo "import site; site.addsitedir('$$($(PI05_VENV)/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')')" \
		> "$$($(LEROBOT21_VENV)/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/zz-quovla-pi05.pth"
	touch $@

pi05-venv: $(PI05_VENV)/.installed

$(PI05_VENV)/.installed: tests/pi05/requirements.txt
	python3 -m venv $(PI05_VENV)
	$(PI05_VENV)/bin/pip install --quiet --disable-pip-version-check -r tests/pi05/requirements.txt
	$(PI05_VENV)/bin/pip install --quiet --disable-pip-version-check --no-deps lerobot==0.4.4
	touch $@

fixtures: venv
	$(PYTHON) tools/gen_fixtures.py --out $(FIXTURES)

fmt:
	$(CARGO) fmt --all

bench: venv
	bash bench/run.sh

# The closed loop in MetaWorld (sim/README.md): record → convert → train → serve → success rate.
# About 60 minutes on 2 cores; `make sim-quick` (SIM_QUICK=1) is the few-minute variant.
sim: build sim-venv
	SIM_PYTHON=$(SIM_VENV)/bin/python bash sim/run.sh

sim-quick: build sim-venv
	SIM_QUICK=1 SIM_PYTHON=$(SIM_VENV)/bin/python bash sim/run.sh

# The recorder's and evaluator's own tests (real MetaWorld, a stand-in policy server).
sim-test: sim-venv
	$(SIM_VENV)/bin/python -m pytest -q sim/tests

sim-venv: $(SIM_VENV)/.installed

$(SIM_VENV)/.installed: sim/requirements.txt
	bash sim/install_gl.sh
	python3 -m venv $(SIM_VENV)
	$(SIM_VENV)/bin/pip install --quiet --disable-pip-version-check -r sim/requirements.txt
	touch $@
