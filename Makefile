# Two entry points (README): `make demo` sets up .venv and simulates the built-in tabletop scene;
# `make test` sets up .venv and runs lint, format check and the test suite (in two parts, see `test`).
VENV := .venv
PY := $(VENV)/bin/python
DEMO_OUT ?= out/demo

.PHONY: setup demo test lint system-deps clean

system-deps:
	@# open3d needs libusb-1.0; Mitsuba's llvm_ad_rgb variant needs LLVM's shared library.
	@if ! ldconfig -p | grep -q libusb-1.0.so.0 || ! ldconfig -p | grep -q 'libLLVM'; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 llvm; fi

$(VENV)/.installed: pyproject.toml
	$(MAKE) system-deps
	python3.11 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# torch first and pinned, so nothing later pulls a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	@# dev: every extra (node, ros, dataset: the node, MCAP recovery, ROS 2 output, Ray) plus pytest and ruff.
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

demo: setup
	rm -rf $(DEMO_OUT)
	$(VENV)/bin/dds simulate --sensor configs/sensors/kinect_v1.yaml --scene configs/scenes/tabletop.yaml \
		--out $(DEMO_OUT) --frames 1 --seed 0 --color
	@echo "demo capture folder: $(DEMO_OUT) (previews: $(DEMO_OUT)/preview.png, $(DEMO_OUT)/preview_color.png)"

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	@# Two one-thread workers for the CPU-bound tests, then the timing and transport tests alone (tests/conftest.py),
	@# with the loopback bind shim preloaded (dds_node/bind_shim.py): the tests' own Cyclone DDS readers bind the
	@# wildcard address otherwise, as Cyclone does whatever its configuration.
	OMP_NUM_THREADS=1 $(VENV)/bin/python -m pytest -q -n 2 -m "not serial"
	shim=$$($(VENV)/bin/python -c "from dds_node.bind_shim import shim_library; print(shim_library())") && \
		LD_PRELOAD="$$shim" $(VENV)/bin/python -m pytest -q -m serial

clean:
	rm -rf $(VENV) out
