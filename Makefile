# DISK-Serve. `make demo` and `make test` set up the virtualenv themselves when it is missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DISK := $(VENV)/bin/disk
# the install is redone when pyproject.toml changes
STAMP := $(VENV)/.installed-$(shell cksum pyproject.toml | cut -d' ' -f1)
OUT ?= out
DEMO_STEPS ?= 20
# a validation scene of the world (seeds from 1 000 000 on were never trained on)
DEMO_SEED ?= 1000001

.PHONY: help venv system-deps demo lint test bench bench-gpu smoke-epona eval train serve serve-triton loadtest clean

help:
	@echo "make demo   - a closed-loop DISK rollout on the embedded default model, into $(OUT)/demo"
	@echo "make test   - make lint, then the test suite"
	@echo "make lint   - ruff (lint and format check) and mypy over server/ and client/"
	@echo "make bench  - benchmarks into BENCHMARKS.md"
	@echo "make bench-gpu - Epona at full size (random weights) on one GPU, minutes, into BENCHMARKS.md"
	@echo "make smoke-epona - one rollout step of Epona at full size on the CPU (K=2), with its peak memory"
	@echo "make eval   - the evaluation on 16 held-out scenes into BENCHMARKS.md (about 20 min; QUICK=1: about 1 min)"
	@echo "make train  - train the frame codec, then the tiny model, on the synthetic world (about 1 h 40 min; RESUME=1 continues)"
	@echo "make serve  - the HTTP gateway on :8080 (embedded engine; TRITON=host:port for the Triton backend)"
	@echo "make loadtest - locust against a local gateway, pass/fail on failure ratio and p95 (BACKEND=triton)"
	@echo "make serve-triton - the Triton server on model_repository/ (CPU; MODEL=analytic for the analytic backend)"

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install -q --disable-pip-version-check -e ".[dev]"
	@# the Compose schema for the deployment tests, from the docker-compose wheel on PyPI
	@mkdir -p $(VENV)/share/disk
	$(PY) -m pip download -q --disable-pip-version-check --no-deps -d $(VENV)/share/disk/wheels docker-compose==1.29.2
	$(PY) -c "import glob, zipfile; z = zipfile.ZipFile(glob.glob('$(VENV)/share/disk/wheels/docker_compose-*.whl')[0]); open('$(VENV)/share/disk/compose_spec.json', 'wb').write(z.read('compose/config/compose_spec.json'))"
	@rm -f $(VENV)/.installed-*
	@touch $@

# Debian packages the browser and Prometheus tests use (installed when missing and we may)
system-deps:
	@if ! command -v chromium >/dev/null || ! command -v prometheus >/dev/null || ! command -v redis-server >/dev/null; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium prometheus redis-server >/dev/null; \
	  else echo "chromium / prometheus / redis-server missing and not root: their tests will be skipped"; fi; \
	fi

demo: $(STAMP)
	$(DISK) rollout --steps $(DEMO_STEPS) --seed $(DEMO_SEED) --out $(OUT)/demo --trace $(OUT)/demo/trace.json
	$(DISK) replay $(OUT)/demo/trace.json

# ruff and mypy as configured in pyproject.toml ([tool.ruff], [tool.mypy]); `ruff format server client` fixes the format
lint: $(STAMP)
	$(VENV)/bin/ruff check server client
	$(VENV)/bin/ruff format --check server client
	$(VENV)/bin/mypy

test: $(STAMP) system-deps lint
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m disk.bench --out BENCHMARKS.md

bench-gpu: $(STAMP)
	$(PY) -m disk.bench.gpu --out BENCHMARKS.md $(if $(SMOKE),--smoke)

# Epona at full size (random weights, bf16 unless DTYPE=float32) on this machine: 13.4 GiB peak, about 7 min
smoke-epona: $(STAMP)
	DISK_DTYPE=$(or $(DTYPE),bfloat16) $(DISK) rollout --model epona --steps 1 --seed 1000001 --diffusion-steps 2 \
	  --out $(OUT)/smoke-epona --no-video

eval: $(STAMP)
	$(DISK) eval $(if $(QUICK),--quick) $(if $(SCENES),--scenes $(SCENES)) --json $(OUT)/eval.json --out BENCHMARKS.md

# the shipped tiny checkpoint: the codec (14 min), then the world model (50 min) in the codec's latent,
# then a decoder fine-tune (22 min; in the shipped run it ran beside the world model's last 20 min);
# state, data cache and logs in $(TRAIN_DIR); RESUME=1 continues an interrupted run
TRAIN_DIR ?= $(OUT)/train
train: $(STAMP)
	@mkdir -p $(TRAIN_DIR)
	OMP_WAIT_POLICY=PASSIVE $(DISK) train-codec --minutes 14 --batch-size 32 --widths 32 64 128 128 --out $(TRAIN_DIR)/codec.safetensors $(if $(RESUME),--resume)
	OMP_WAIT_POLICY=PASSIVE $(DISK) train --codec $(TRAIN_DIR)/codec.safetensors --state-dir $(TRAIN_DIR) --out $(TRAIN_DIR)/tiny.safetensors \
	  --minutes 50 --steps 100000 --batch-size 8 --draws 4 --vis-draws 1 --lr 8e-4 --warmup-steps 40 --ema-decay 0.99 \
	  --cof-prob 0.2 --cof-start 0.5 --num-scenes 120 --frames-per-scene 60 --val-scenes 8 --val-every 100 --val-windows 16 \
	  --checkpoint-minutes 5 --log-every 10 --threads 1 --no-eval $(if $(RESUME),--resume)
	@# the decoder fine-tuned on the world model's frames (encoder frozen: the same latent), swapped in
	OMP_WAIT_POLICY=PASSIVE $(DISK) train-codec --init $(TRAIN_DIR)/codec.safetensors --decoder-only --bank $(TRAIN_DIR)/bank-train-120x60-s0.pt \
	  --minutes 22 --batch-size 32 --lr 5e-4 --threads 1 --out $(TRAIN_DIR)/codec_ft.safetensors $(if $(RESUME),--resume)
	$(DISK) train-codec --init $(TRAIN_DIR)/codec_ft.safetensors --swap-into $(TRAIN_DIR)/tiny.safetensors server/disk/weights/tiny.safetensors
	cp $(TRAIN_DIR)/tiny.train.json $(TRAIN_DIR)/tiny.loss.png server/disk/weights/
	$(PY) -c "import json; json.dump({'codec': json.load(open('$(TRAIN_DIR)/codec.json')), 'decoder_fine_tune': json.load(open('$(TRAIN_DIR)/codec_ft.json'))}, open('server/disk/weights/tiny.codec.json', 'w'), indent=1)"

serve: $(STAMP)
	$(DISK) serve $(if $(MODEL),--model $(MODEL)) $(if $(TRITON),--triton-url $(TRITON))

serve-triton: $(STAMP)
	$(DISK) triton $(if $(MODEL),--model $(MODEL)) $(if $(CONFIG),--model-config-name $(CONFIG))

loadtest: $(STAMP)
	$(PY) loadtest/run.py --backend $(or $(BACKEND),embedded) --users $(or $(USERS),2) --seconds $(or $(SECONDS),20)

clean:
	rm -rf $(OUT) .pytest_cache
