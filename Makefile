# gtcompile — the two commands a newcomer needs:
#   make demo   set up .venv, build a mode store from the bundled sample, verify and show it
#   make test   set up .venv (dev + torch extras, pinned by constraints.txt) and run the test suite
# Also: make test-latest (the suite against the newest releases, in .venv-latest)
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# torch's CPU build is pinned here (and installed first) so pip never pulls a multi-GB
# CUDA build; the package itself asks only for torch>=2.1.
TORCH_PIN ?= torch==2.13.0
STAMP  := $(VENV)/.gtcompile-installed
# the versions the suite last passed with: a new release of a dependency cannot turn
# `make test` red overnight (pyproject.toml keeps ranges for users)
CONSTRAINTS ?= constraints.txt
LATEST ?= .venv-latest
# under CI (CI=true) hypothesis runs derandomized with no example database, so a clean
# clone sees exactly what CI saw (profiles in tests/conftest.py)
PYTEST_ARGS ?= $(if $(CI),--hypothesis-profile=ci,)
DEMO   ?= demo-out

.PHONY: setup demo test test-latest constraints bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml $(CONSTRAINTS) | $(BIN)/python
	$(BIN)/python -m pip install --quiet "$(TORCH_PIN)"
	$(BIN)/python -m pip install --quiet -c $(CONSTRAINTS) -e ".[dev,torch]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	rm -rf $(DEMO)
	$(BIN)/gtcompile sample $(DEMO)/sample
	$(BIN)/gtcompile build $(DEMO)/sample/sceneflow -o $(DEMO)/sceneflow.zarr --dataset sceneflow --window 1x9 --eps 3
	$(BIN)/gtcompile build $(DEMO)/sample/kitti2015 -o $(DEMO)/kitti2015.h5 --dataset kitti2015 --window 3x9 --eps 3
	$(BIN)/gtcompile verify $(DEMO)/sceneflow.zarr --sources $(DEMO)/sample/sceneflow
	$(BIN)/gtcompile verify $(DEMO)/kitti2015.h5 --sources $(DEMO)/sample/kitti2015
	$(BIN)/gtcompile stats $(DEMO)/sceneflow.zarr
	$(BIN)/gtcompile info $(DEMO)/kitti2015.h5
	$(BIN)/gtcompile show $(DEMO)/sceneflow.zarr --first -o $(DEMO)/modes.png
	@echo "demo: stores and picture are in $(DEMO)/"

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# the same suite against the newest release of every dependency (torch stays pinned
# to the CPU build); when it passes, `make constraints` records those versions
test-latest:
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install --quiet --upgrade pip
	$(LATEST)/bin/python -m pip install --quiet "$(TORCH_PIN)"
	$(LATEST)/bin/python -m pip install --quiet --upgrade --upgrade-strategy eager -e ".[dev,torch]"
	$(LATEST)/bin/python -m pytest $(PYTEST_ARGS)

constraints:
	{ sed -n '1,/^# Regenerate/p' $(CONSTRAINTS); \
	  $(LATEST)/bin/python -m pip freeze --exclude-editable | grep -iv '^torch=='; } > $(CONSTRAINTS).new
	mv $(CONSTRAINTS).new $(CONSTRAINTS)

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_cluster.py
	$(BIN)/python benchmarks/bench_build.py --quick
	$(BIN)/python benchmarks/bench_loss.py --quick

clean:
	rm -rf $(VENV) $(LATEST) $(DEMO) .pytest_cache

# Mutation testing (NOT part of `make test`; see docs/testing.md): mutmut over the
# numeric Python modules, one worker, one module at a time, each mutant checked by
# the fast tests that cover it ([tool.mutmut] in pyproject.toml). Takes long (hours
# on 2 shared cores); each module's run re-tests all of its mutants. The results stay
# in mutants/ (`$(BIN)/mutmut results`, `$(BIN)/mutmut show NAME`); `$(BIN)/mutmut run`
# without names resumes only the mutants not checked yet.
MUTMUT_PIN ?= mutmut==3.10.0
MUTATION_MODULES ?= gtcompile.torch.estimators gtcompile.targets gtcompile.torch.batch \
                    gtcompile.table gtcompile.torch.loss
.PHONY: mutation
mutation: $(STAMP)
	$(BIN)/python -m pip install --quiet "$(MUTMUT_PIN)"
	set -e; for m in $(MUTATION_MODULES); do \
	    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 $(BIN)/mutmut run --max-children 1 "$$m.*"; \
	done
	@$(BIN)/mutmut results --all true | awk '/__mutmut_/ { n = $$1; sub(/:$$/, "", n); \
	    sub(/\.x(_|\xc7\x81).*/, "", n); st[n, $$2]++; tot[n]++ } \
	    END { for (m in tot) printf "%-28s %4d mutants: %4d killed, %3d survived, %3d timeout, %3d not checked\n", \
	    m, tot[m], st[m, "killed"], st[m, "survived"], st[m, "timeout"], st[m, "not"] }'
