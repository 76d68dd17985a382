# Two commands on a fresh machine: `make demo` and `make test`. Each sets everything up first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= out/demo

.PHONY: setup test test-all demo bench lint clean

$(STAMP): pyproject.toml scripts/bootstrap.sh
	VENV=$(VENV) ./scripts/bootstrap.sh

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check scenes covpr_sim covpr tests benchmarks

demo: $(STAMP)
	$(PY) -m covpr.demo --out $(DEMO_OUT)

bench: $(STAMP)
	$(PY) benchmarks/render_fps.py

clean:
	rm -rf $(VENV) out .pytest_cache
