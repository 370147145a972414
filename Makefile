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

# Mutation testing (NOT part of `make test`; see docs/testing.md section 3): mutmut over
# the numeric Python modules, one module at a time, at most $(MUTATION_CHILDREN) workers under
# `nice`, each mutant checked by the fast tests that cover it. The test files are
# [tool.mutmut]'s selection in pyproject.toml; table.py's and loss.py's runs deselect
# the slow tests that do not test them (PYTEST_ADDOPTS; loss.py's slowest tests check the
# numba path, which is out of scope; docs/testing.md), so their stats are collected
# afresh (mutants/mutmut-stats.json removed) before and after. loss.py: only its torch
# path (LOSS_TORCH_PATH); the numba kernels are never mutated (decorated) and the CPU
# glue around them is out of scope. Takes hours on 2 shared cores; each module's run
# re-tests all of its mutants. The results stay in mutants/ (`$(BIN)/mutmut results`,
# `$(BIN)/mutmut show NAME`); the summary's "not checked" for loss.py are the out-of-scope
# mutants.
MUTMUT_PIN ?= mutmut==3.10.0
MUTATION_CHILDREN ?= 1
MUTMUT_RUN = OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 MKL_NUM_THREADS=1 nice -n 10 \
             $(BIN)/mutmut run --max-children $(MUTATION_CHILDREN)
MUTATION_SKIP_TABLE := tests/test_torch_loss.py tests/test_targets.py tests/test_estimators.py \
                       tests/test_estimators_oracle.py
MUTATION_SKIP_LOSS := tests/test_table.py tests/test_estimators.py tests/test_estimators_oracle.py \
                      tests/test_torch_loss.py::test_loss_equals_dense_cross_entropy_random_tables \
                      tests/test_torch_loss.py::test_function_equals_module_and_repeated_backward \
                      tests/test_torch_loss.py::test_loss_on_motorcycle_tables \
                      tests/test_targets.py::test_numpy_twin_equals_torch_target
# loss.py's torch path (since #13 split over torch/_common.py, torch/targets.py,
# torch/_band.py and torch/loss.py): the functions a non-CPU device runs, their checks,
# the dense target and the baselines (docs/testing.md says why each is in or out)
LOSS_MUTANTS := $(foreach f,band_radius _shape _check_gt _check_modes _check_x _check_mask _reduce,\
                  "gtcompile.torch._common.x_$(f)__mutmut_*") \
                $(foreach f,valid_mask_torch laplacian_torch target_distribution,\
                  "gtcompile.torch.targets.x_$(f)__mutmut_*") \
                "gtcompile.torch._band.x__per_pixel_torch__mutmut_*" \
                $(foreach f,adl_loss unimodal_laplacian_ce smooth_l1_soft_argmax smooth_l1_disparity \
                  multi_head_loss,"gtcompile.torch.loss.x_$(f)__mutmut_*") \
                "gtcompile.torch.loss.x?ADLLoss?*"
.PHONY: mutation
mutation: $(STAMP)
	$(BIN)/python -m pip install --quiet "$(MUTMUT_PIN)"
	rm -f mutants/mutmut-stats.json
	$(MUTMUT_RUN) "gtcompile.torch.estimators.*"
	$(MUTMUT_RUN) "gtcompile.targets.*"
	$(MUTMUT_RUN) "gtcompile.torch.batch.*"
	rm -f mutants/mutmut-stats.json
	PYTEST_ADDOPTS="$(addprefix --deselect ,$(MUTATION_SKIP_TABLE))" $(MUTMUT_RUN) "gtcompile.table.*"
	rm -f mutants/mutmut-stats.json
	PYTEST_ADDOPTS="$(addprefix --deselect ,$(MUTATION_SKIP_LOSS))" $(MUTMUT_RUN) $(LOSS_MUTANTS)
	rm -f mutants/mutmut-stats.json
	@$(BIN)/mutmut results --all true | awk '/__mutmut_/ { n = $$1; sub(/:$$/, "", n); \
	    sub(/\.x(_|\xc7\x81).*/, "", n); st[n, $$2]++; tot[n]++ } \
	    END { for (m in tot) printf "%-28s %4d mutants: %4d killed, %3d survived, %3d timeout, %3d not checked\n", \
	    m, tot[m], st[m, "killed"], st[m, "survived"], st[m, "timeout"], st[m, "not"] }'
