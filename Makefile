# The two commands of the README:
#   make demo   installs tplsd and runs `tplsd detect` on an example image, writing the overlay
#   make test   installs what the tests need and runs every check (CI runs this)
PYTHON ?= python3
PIP := $(PYTHON) -m pip
SHARED ?= $(abspath ../shared)
export TPLSD_SHARED := $(SHARED)

.PHONY: install install-test demo test test-rust test-python lint bench

install:
	$(PIP) install -q .

# torch (CPU use of the PyPI wheel) backs the reference checks and the training package.
install-test: install
	$(PIP) install -q "pytest>=7" "hypothesis>=6" "matplotlib>=3.5" scipy pyedgeeval line-seg-eval \
		torch torchvision onnx onnxscript

demo: install
	tplsd detect $(SHARED)/data/wireframe/images/00031546.png \
		--model $(SHARED)/models/mlsd/mlsd_tiny_512_maps.onnx --spec mlsd --draw out/

lint:
	cargo fmt --all --check
	cargo clippy --workspace --all-targets -- -D warnings

test-rust:
	cargo test --workspace
	cargo bench --no-run --workspace

test-python:
	$(PYTHON) -m pytest tests
	$(PYTHON) -m pytest --doctest-modules --pyargs tplsd -q

test: install-test lint test-rust test-python

bench:
	cargo bench --workspace
	$(PYTHON) benches/bench_decode.py
	$(PYTHON) benches/bench_metrics.py
