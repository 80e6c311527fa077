# Thin wrappers: every target bootstraps .venv itself when it is missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Timing runs pin BLAS/OpenMP to one thread so that cells do not fight over the two cores.
THREADS := OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 VECLIB_MAXIMUM_THREADS=1 NUMEXPR_NUM_THREADS=1

.PHONY: install test test-fast bench bench-limits bench-ensemble regress regress-instructions valgrind tune figures microbench readme lint format clean

install: $(STAMP)

# uv (from PyPI, into .venv) installs the project and its ~95 packages in about 40 s where pip
# took 90 s on a fresh 2-core machine; it resolves the same versions from the same index.
# `make INSTALLER=pip test` uses pip alone.  Both write the packages' bytecode (.pyc) at
# install, as pip does by default: where PYTHONDONTWRITEBYTECODE is set no process writes it
# later, and every one of the suite's Python processes compiled numpy, scipy, casadi and
# matplotlib from source again (a process-heavy part of the suite took 93 s instead of 47 s).
# `make test` and `make bench` compile the project's own modules the same way (compileall
# skips those that are up to date, so an edited module is compiled once, not in every process).
BYTECODE = $(BIN)/python -m compileall -q -j 0 mpc_bench
INSTALLER ?= uv
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
ifeq ($(INSTALLER),pip)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
else
	$(BIN)/python -m pip install --quiet "uv>=0.5"
	$(BIN)/uv pip install --quiet --compile-bytecode --python $(BIN)/python -e ".[dev]"
endif
	touch $(STAMP)

test: $(STAMP)
	$(BYTECODE)
	$(THREADS) $(BIN)/python -m pytest -n auto; s=$$?; \
	  if [ $$s -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi; \
	  test $$s -eq 0 || exit $$s
	$(THREADS) $(BIN)/mpc-bench regress
	$(MAKE) --no-print-directory valgrind
	$(THREADS) $(BIN)/mpc-bench regress --counter instructions

test-fast: $(STAMP)
	$(THREADS) $(BIN)/python -m pytest -n auto -m "not slow"

bench: $(STAMP)
	$(BYTECODE)
	$(THREADS) $(BIN)/mpc-bench bench --out results

# The constrained variant: potentials only vs limits only vs both, and the QP backends on the
# constrained QPs (docs/overview.md, "Constrained variant"); pmp with the gbb rule, which holds the limits.
LIMITS_SCENARIOS := fig4_four_targets,fig5_singular_passes,joystick_random,trap,track_person_singular
bench-limits: $(STAMP)
	$(THREADS) $(BIN)/mpc-bench bench --out results/limits --scenarios $(LIMITS_SCENARIOS) \
	  --controllers pmp,ipopt,fatrop,sqp,sqp-rti,pf --backends numpy --gap-every 10 \
	  --config default --config limits --config limits-nopot --set step=gbb

# Ensembles (README, "Ensembles"): the paper scenarios as 16 seeded members under perturb=initial,
# every controller and tier but the -jit twins (the same numbers as their plain controllers),
# then pmp with the gbb rule, then the claims over 16 members.
ENSEMBLE := --scenarios paper --members 16 --jobs 2 --no-progress
bench-ensemble: $(STAMP)
	$(THREADS) $(BIN)/mpc-bench bench $(ENSEMBLE) --controllers pmp,ipopt,fatrop,sqp,sqp-rti,pf \
	  --out results/ensemble
	$(THREADS) $(BIN)/mpc-bench bench $(ENSEMBLE) --controllers pmp --set step=gbb \
	  --out results/ensemble-gbb
	$(THREADS) $(BIN)/mpc-bench claims --scenarios all \
	  --members 16 --jobs 2 --no-progress --out results/claims.md

regress: $(STAMP)
	$(THREADS) $(BIN)/mpc-bench regress

# The instruction gate (docs/benchmark.md, "Instruction gate"): instructions per step under valgrind.
regress-instructions: $(STAMP) valgrind
	$(THREADS) $(BIN)/mpc-bench regress --counter instructions

# valgrind from Debian's packages where it is missing (as root with apt-get); when that is not
# possible the instruction gate says in one line that it did not run (and fails under CI=true).
valgrind:
	@command -v valgrind >/dev/null 2>&1 || { test "$$(id -u)" -eq 0 && command -v apt-get >/dev/null 2>&1 && \
	  { apt-get install -y -q valgrind >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q valgrind >/dev/null 2>&1; }; }; } || \
	  echo "make valgrind: valgrind is missing and could not be installed here" >&2

tune: $(STAMP)
	$(THREADS) $(BIN)/mpc-bench tune --preset default --out results/tune

# the README's copies of the answers of results/report.md and results/claims.md (tests/test_docs.py)
readme: $(STAMP)
	$(BIN)/python tools/sync_readme.py

figures: $(STAMP)
	$(THREADS) $(BIN)/mpc-bench plot paper --out results/figures

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache .hypothesis
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

microbench: $(STAMP)
	$(THREADS) $(BIN)/mpc-bench microbench
