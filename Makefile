# One entry point for a fresh machine of this kind (Debian, Python 3.11, root, PyPI + Debian mirrors only).
# Every target is idempotent: a second `make setup` takes a couple of seconds.
PY      ?= python3.11
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
SYSSTAMP := /var/lib/medpnet-sysdeps
SYS_PKGS := libusb-1.0-0 libvulkan1 mesa-vulkan-drivers
WORKDIR ?= medpnet-demo

.PHONY: setup sysdeps demo test lint bench-quick bench-deps report weights-coarse weights-edcp weights-dcpv2 weights-fusion clean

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

# The shipped weights from nothing, on CPU. Coarse (~4.6 h on 2 cores): Efficient DCP and the DCP-v2 baseline side by
# side, one torch thread each, on the same budget: the 60-minute base run (v2: 384 points, DCP's head), the 45-minute
# fine-tune from it (v3: a new pool, 640 points, through the robust head), the 90-minute one from that (v4: a third
# pool with pump bodies weighted 2.5, lr 2e-4), then the 60-minute one from v4 (v6, shipped: farthest-point samples,
# a fourth pool of 5,000 pairs, the checkpoint chosen on 100; v5 was that pool on random samples, not shipped). Each
# network in its own work dir (checkpoints, pools): resumable, and no two processes write one pool file. Progress:
# out/train-*.jsonl. The budgets are wall clock, so a faster machine takes more steps. Fusion: `medpnet train fusion` (~11 min).
BASE_MINUTES ?= 60
FT_MINUTES   ?= 45
FT2_MINUTES  ?= 90
FT3_MINUTES  ?= 60
TRAIN_PAIRS  ?= 1000
FT3_PAIRS    ?= 5000
WEIGHTS_OUT  ?= registration/weights
FT_COMMON = --n-points 640 --train-head robust --lr-min 1e-5 --threads 1 --train-pairs $(TRAIN_PAIRS) --quiet
FT_ARGS  = --seed 1 --lr 3e-4 --minutes $(FT_MINUTES) $(FT_COMMON) --out out/base
FT2_ARGS = --seed 3 --lr 2e-4 --minutes $(FT2_MINUTES) --family-weight pump_body=2.5 $(FT_COMMON) --out out/base
FT3_ARGS = --seed 4 --lr 1e-4 --lr-min 5e-6 --minutes $(FT3_MINUTES) --family-weight pump_body=2.5 --sampling fps \
  --train-pairs $(FT3_PAIRS) --val-pairs 100 --n-points 640 --train-head robust --threads 1 --quiet --out $(WEIGHTS_OUT)

weights-coarse: setup
	$(MAKE) -j2 weights-edcp weights-dcpv2

# The two networks differ only in their attention; the CLI names their base weights <net>-v2.
ATTENTION_edcp  :=
ATTENTION_dcpv2 := --attention dot
weights-edcp weights-dcpv2: weights-%: setup
	$(BIN)/medpnet train coarse $(ATTENTION_$*) --out out/base --minutes $(BASE_MINUTES) --threads 1 \
	  --train-pairs $(TRAIN_PAIRS) --work-dir out/train-coarse-$* --log-file out/train-$*.jsonl --quiet
	$(BIN)/medpnet train coarse $(ATTENTION_$*) --init out/base/$*-v2.pt --name $*-v3 $(FT_ARGS) \
	  --work-dir out/train-coarse-$* --log-file out/train-$*.jsonl
	$(BIN)/medpnet train coarse $(ATTENTION_$*) --init out/base/$*-v3.pt --name $*-v4 $(FT2_ARGS) \
	  --work-dir out/train-coarse-$* --log-file out/train-$*.jsonl
	$(BIN)/medpnet train coarse $(ATTENTION_$*) --init out/base/$*-v4.pt --name $*-v6 $(FT3_ARGS) \
	  --work-dir out/train-coarse-$* --log-file out/train-$*.jsonl

weights-fusion: setup
	$(BIN)/medpnet train fusion --out $(WEIGHTS_OUT)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
