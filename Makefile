# rvfuse: `make demo` runs the main job on synthetic data; `make test` runs the tests.
# Both create .venv on first use: torch (CPU wheel) first, then the project with every extra
# (all: the sources, training, Ray, S3) and the dev tools.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# The suite runs on every core (pytest-xdist; an idle worker takes tests from a busy one's
# queue); `make test JOBS=0` runs it in one process.
JOBS ?= auto
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-all lint bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[all,dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m pipelines.demo

test: $(STAMP)
	$(PY) -m pytest -n $(JOBS) --dist worksteal

# The default suite and the slow one (marked slow: whole experiments, external clusters, long
# fuzz and exit loops), in one run, so neither rots.
test-all: $(STAMP)
	$(PY) -m pytest -n $(JOBS) --dist worksteal -m 'not gpu'

lint: $(STAMP)
	$(VENV)/bin/ruff check rvdata rvmodel pipelines tests bench
	$(VENV)/bin/mypy

bench: $(STAMP)
	$(PY) -m bench.run_all

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache demo_out
