# One command each for a fresh machine: `make demo` runs the main job, `make test` runs the tests.
# Both create .venv and install what they need first.
VENV := .venv
PY := $(VENV)/bin/python

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[train,robot,transfer,tracking,test]'
	touch $@

.PHONY: install demo serve test test-quick topology lint bench protos
install: $(VENV)/.installed

demo: install  ## the main job: the whole loop on the embedded default, with a report
	$(VENV)/bin/curiosity demo --data-dir curiosity-demo

serve: install
	$(VENV)/bin/curiosity serve

test: install  ## the whole suite on two workers (a module's tests share a worker and its fixtures)
	$(PY) -m pytest -q -n 2 --dist loadfile

test-quick: install  ## the tests that start no process: the edit loop
	$(PY) -m pytest -q -m "not process"

topology: install  ## the production topology on this machine (also a test: pytest -m topology)
	$(PY) scripts/topology.py

lint: install  ## ruff (lint rules and format) over the tree; mypy on the torch-free packages
	$(VENV)/bin/ruff check cli service workers robot tests bench scripts
	$(VENV)/bin/ruff format --check cli service workers robot tests bench scripts
	$(PY) scripts/typecheck.py

bench: install  ## the request paths' benchmarks, <= 10 minutes: one table, one JSON line of ratios
	$(PY) bench/suite.py

protos: install  ## after editing proto/**/*.proto
	$(PY) proto/generate.py
