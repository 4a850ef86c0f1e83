# One entry point for a fresh machine of this kind (Debian, Python 3.11, root, PyPI + Debian mirrors only).
# Every target is idempotent: a second `make setup` takes a couple of seconds.
PY      ?= python3.11
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
SYSSTAMP := /var/lib/medpnet-sysdeps
SYS_PKGS := libusb-1.0-0 libvulkan1 mesa-vulkan-drivers
WORKDIR ?= medpnet-demo

.PHONY: setup sysdeps demo test lint bench-quick bench-deps report clean

setup: sysdeps $(STAMP)

# libusb: `import open3d` needs it; vulkan + mesa: Open3D's offscreen renderer.
sysdeps:
	@if [ ! -f $(SYSSTAMP) ] || ! dpkg -s $(SYS_PKGS) >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $(SYS_PKGS) >/dev/null && \
	  $$SUDO touch $(SYSSTAMP); \
	fi

$(BIN)/python:
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch first: 2.13.0 is the CPU wheel on disk; anything else would pull a multi-GB CUDA build.
$(STAMP): $(BIN)/python pyproject.toml requirements.lock
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -c requirements.lock -e '.[dev]'
	$(BIN)/pip check
	touch $(STAMP)

demo: setup
	$(BIN)/medpnet demo --workdir $(WORKDIR)

test: setup
	$(BIN)/python -m pytest

lint: setup
	$(BIN)/ruff check .

# The benchmark report (paper tables beside the measured rows, plots) from the committed bench JSON.
report: setup
	$(BIN)/medpnet report bench/results --out docs/report

bench-quick: setup
	mkdir -p out/bench
	$(BIN)/medpnet bench fine --quick --out out/bench/fine.json

# PCL's pcl_ndt3d and pcl_icp, peers of `medpnet bench fine` only (314 MB): not part of setup or CI.
# Without them the benchmark skips the PCL rows and says so in its JSON.
bench-deps:
	@if ! command -v pcl_ndt3d >/dev/null 2>&1 || ! command -v pcl_icp >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq pcl-tools >/dev/null; \
	fi

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
