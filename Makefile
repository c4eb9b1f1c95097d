# Set-up and entry points. `make demo` and `make test` work on a fresh clone with Python 3.11 and apt.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_out

.PHONY: venv demo learn test test-fast typecheck bench ablation gpu-check lint clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	@$(PY) -c "import open3d" 2>/dev/null || bash scripts/install_system_deps.sh
	$(PY) -c "import open3d, torch, h5py, dask.distributed, cv2, sklearn; print('environment ok: torch', torch.__version__, 'open3d', open3d.__version__)"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m tools.demo -o $(DEMO_OUT)

test: $(STAMP)
	$(PY) -m pytest -q

typecheck: $(STAMP)
	$(VENV)/bin/mypy

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) -m benchmarks.run_all

ablation: $(STAMP)
	$(PY) -m benchmarks.ablation -o ablation_out --data learn_out/data

learn: $(STAMP)
	$(PY) -m benchmarks.learn -o learn_out

gpu-check: $(STAMP)
	$(PY) -m benchmarks.gpu_check

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) $(DEMO_OUT) bench_out learn_out ablation_out .pytest_cache
