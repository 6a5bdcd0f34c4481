# The two commands of the README:
#   make demo   installs tplsd and runs `tplsd detect` on an example image, writing the overlay
#   make test   installs what the tests need and runs every check (CI runs this)
SHELL := /bin/bash
PYTHON ?= python3
PIP := $(PYTHON) -m pip
SHARED ?= $(abspath ../shared)
export TPLSD_SHARED := $(SHARED)

.PHONY: install install-test demo test test-rust test-readme test-python lint bench default-model fuzz fuzz-smoke

install:
	$(PIP) install -q .

# The package with its own extras: `test` (pytest, the reference packages) and `train` (torch,
# whose CPU use of the PyPI wheel backs the reference checks and the training package). One build.
install-test:
	$(PIP) install -q ".[test,train]"

demo: install
	mkdir -p out  # --json writes into a folder that exists (the CLI checks before any work)
	tplsd detect examples/room.png --draw out/ --json out/room.json

lint:
	cargo fmt --all --check
	cargo clippy --workspace --all-targets -- -D warnings
	# without the `infer` feature: decoding, encoding and the metrics build, and link neither ort nor image
	cargo clippy -p tplsd-core --no-default-features --all-targets -- -D warnings
	! cargo tree -p tplsd-core --no-default-features -e normal --prefix none | grep -E "^(ort|image) "
	$(PYTHON) -m ruff check python tests tools benches examples
	$(PYTHON) -m mypy
	$(PYTHON) -m mypy.stubtest tplsd._core

# The README's Rust blocks as a crate of their own (a user's view: tplsd-core its only dependency).
test-readme:
	cargo run -q --manifest-path tests/readme_crate/Cargo.toml --target-dir target

test-rust: test-readme
	cargo test --workspace
	cargo test -p tplsd-core --features default-model --test default_model
	cargo bench --no-run --workspace

test-python:
	$(PYTHON) -m pytest tests
	$(PYTHON) -m pytest --doctest-modules --pyargs tplsd -q

# Fuzzing (nightly toolchain, cargo-fuzz): a short smoke of each target over its committed corpus,
# about 20 s each. `make fuzz FUZZ_SECONDS=600` fuzzes for longer. An input that takes over 10 s
# is a finding like a crash (libFuzzer's own limit is 20 minutes); its bytes are printed (Base64).
# New inputs go to fuzz/scratch/ (ignored; libFuzzer writes to the first corpus folder), so a run
# leaves the committed corpus as it is: add a finding to fuzz/corpus/ deliberately.
FUZZ_TARGETS := decode image spec metrics
FUZZ_SECONDS ?= 20
fuzz-smoke:
	cargo fuzz --version >/dev/null 2>&1 || cargo install -q cargo-fuzz --version 0.13.2 --locked
	cargo +nightly fuzz build -O
	for t in $(FUZZ_TARGETS); do \
		mkdir -p fuzz/scratch/$$t; \
		cargo +nightly fuzz run -O $$t fuzz/scratch/$$t fuzz/corpus/$$t -- -max_total_time=$(FUZZ_SECONDS) -max_len=4096 \
			-rss_limit_mb=2048 -timeout=10 -print_final_stats=1 2>&1 \
			| grep -E "stat::number_of_executed_units|ERROR|panicked|Done|Base64|Test unit written" ; \
		test $${PIPESTATUS[0]} -eq 0 || exit 1; \
	done
fuzz: FUZZ_SECONDS = 600
fuzz: fuzz-smoke

test: install-test lint test-rust test-python fuzz-smoke

bench:
	cargo bench --workspace
	$(PYTHON) benches/bench_decode.py
	$(PYTHON) benches/bench_metrics.py

# Remake the shipped default model (MODEL_CARD.md) from ../shared: teacher labels, seven training
# stages, a blend of two of them, two more stages from the blend, two more from there and their blend,
# and the export, all in python/tplsd/train/recipes/default.toml; run it again to resume. About 9 hours
# on 2 CPU cores (25 to 32 minutes of them labelling). It writes runs/default/model.onnx; copy it to
# python/tplsd/models/default.onnx to ship it. On a CPU the trainer keeps glibc from returning and
# re-faulting the large buffers of every step (`run.keep_memory`, README "Training").
default-model:
	tplsd train --recipe default --shared $(SHARED) --out runs/default
