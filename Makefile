# Every target creates the virtual environment and installs what it needs when missing.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export JAX_PLATFORMS ?= cpu
# hmmlearn / numpy on small matrices: threads only add overhead (tens of times slower here).
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: demo smoke test docs bench clean venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m cflow_jax.cli experiment monitoring --out results/monitoring --resume

# The path make demo takes (model kinds side by side in threads, first imports and compilations
# from worker threads), small: about a minute and a half on 2 cores. CI runs it.
smoke: $(STAMP)
	CFLOW_JAX_CACHE_DIR=off $(BIN)/python -m cflow_jax.cli experiment monitoring --shapes Angle \
		--models hmm cflow-fixed knn-dtw --num-states 3 --repeats 1 --families truncation --out results/smoke

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist worksteal -q --durations=15

# The documentation site, built strictly (a warning fails it): docs/_build/html/index.html.
DOCS_STAMP := $(VENV)/.installed-docs
$(DOCS_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[dev,docs]'
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	$(BIN)/python -m sphinx -W --keep-going -n -q -b html -c docs -d docs/_build/doctrees . docs/_build/html

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_inference.py

clean:
	rm -rf $(VENV) build *.egg-info docs/_build
