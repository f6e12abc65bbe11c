# Two commands on a fresh clone with only the machine's Python:
#   make serve   set everything up, run the registry on the embedded default (SQLite + local blobs)
#   make test    set everything up, run the whole test suite (what .ci/run calls)
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.coral-installed
DATA_DIR ?= $(HOME)/.local/share/coral
# pytest-xdist workers for `make test`: most tests wait on a server, a compiler or a subprocess, so two
# workers take the suite from ~11 to ~7 minutes on two cores. Each test file stays on one worker
# (--dist loadfile), so a module's fixtures are built once. TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= 2

.PHONY: install serve test lint bench clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned: a plain requirement would pull a multi-GB CUDA build.
	$(PY) -m pip install -q "torch==2.13.0"
	$(PY) -m pip install -q -e ".[dev]"
	@touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(VENV)/bin/coral serve --host 127.0.0.1 --port 8000 --data-dir $(DATA_DIR)

test: $(STAMP)
	bash scripts/services.sh
	# LIBERO needs mujoco<4, so it gets its own venv (~1 min with a warm pip cache, ~4.5 min cold);
	# if it cannot be built, its smoke test skips with the reason instead of failing the suite.
	bash scripts/setup_libero.sh $(PYTHON) || echo "LIBERO environment not built; tests/sim_eval/test_libero.py will skip"
	# Third-party clients in their own venvs, so their pins never clash with ours; each test skips with the
	# reason if its venv could not be built.
	bash scripts/setup_openpi.sh $(PYTHON) || echo "openpi-client environment not built; tests/sim_eval/test_openpi_client.py will skip"
	bash scripts/setup_lerobot.sh $(PYTHON) || echo "LeRobot environment not built; tests/manager/test_lerobot.py will skip"
	$(MAKE) --no-print-directory lint
	$(PY) -m pytest -q --durations=15 -n $(TEST_WORKERS) --dist loadfile --ignore=tests/sim_eval/test_ray.py
	# Ray listens on every interface whatever its node address: its tests run where loopback is the only one.
	bash scripts/loopback_only.sh $(PY) -m pytest -q --durations=5 tests/sim_eval/test_ray.py

# ruff format (line length 120, enforced by E501), ruff's rules, mypy on the packages and on the benchmarks.
lint: $(STAMP)
	$(PY) -m ruff format --check registry manager sim_eval tests benchmarks fuzz migrations
	$(PY) -m ruff check registry manager sim_eval tests benchmarks fuzz migrations
	$(PY) -m mypy
	$(PY) -m mypy --explicit-package-bases benchmarks fuzz

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) .venv-libero .venv-openpi .venv-lerobot .pytest_cache .mypy_cache .ruff_cache test-artifacts
