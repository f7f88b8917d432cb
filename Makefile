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

.PHONY: help venv system-deps demo test bench bench-gpu smoke-epona eval train serve serve-triton loadtest clean

help:
	@echo "make demo   - a closed-loop DISK rollout on the embedded default model, into $(OUT)/demo"
	@echo "make test   - the test suite"
	@echo "make bench  - benchmarks into BENCHMARKS.md"
	@echo "make bench-gpu - Epona at full size (random weights) on one GPU, minutes, into BENCHMARKS.md"
	@echo "make smoke-epona - one rollout step of Epona at full size on the CPU (K=2), with its peak memory"
	@echo "make eval   - the evaluation on 16 held-out scenes into BENCHMARKS.md (about 20 min; QUICK=1: about 1 min)"
	@echo "make train  - train the tiny model on the synthetic world (STEPS=2400, about 35 min)"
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

test: $(STAMP) system-deps
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m disk.bench --out BENCHMARKS.md

bench-gpu: $(STAMP)
	$(PY) -m disk.bench_gpu --out BENCHMARKS.md $(if $(SMOKE),--smoke)

# Epona at full size (random weights, bf16 unless DTYPE=float32) on this machine: about 7 GB (float32: 13 GB)
smoke-epona: $(STAMP)
	DISK_DTYPE=$(or $(DTYPE),bfloat16) $(DISK) rollout --model epona --steps 1 --seed 1000001 --diffusion-steps 2 \
	  --out $(OUT)/smoke-epona --no-video

eval: $(STAMP)
	$(DISK) eval $(if $(QUICK),--quick) $(if $(SCENES),--scenes $(SCENES)) --json $(OUT)/eval.json --out BENCHMARKS.md

train: $(STAMP)
	OMP_WAIT_POLICY=PASSIVE $(DISK) train --steps $(or $(STEPS),2400) --minutes 36 --traj-weight 2 --out server/disk/weights/tiny.safetensors

serve: $(STAMP)
	$(DISK) serve $(if $(MODEL),--model $(MODEL)) $(if $(TRITON),--triton-url $(TRITON))

serve-triton: $(STAMP)
	$(DISK) triton $(if $(MODEL),--model $(MODEL)) $(if $(CONFIG),--model-config-name $(CONFIG))

loadtest: $(STAMP)
	$(PY) loadtest/run.py --backend $(or $(BACKEND),embedded) --users $(or $(USERS),2) --seconds $(or $(SECONDS),20)

clean:
	rm -rf $(OUT) .pytest_cache
