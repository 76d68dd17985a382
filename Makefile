# Two commands on a fresh machine: `make demo` and `make test`. Each sets everything up first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= out/demo

.PHONY: setup test test-scale demo bench lint clean

$(STAMP): pyproject.toml scripts/bootstrap.sh
	VENV=$(VENV) ./scripts/bootstrap.sh

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

# The scale-out tests (a local Ray cluster, torchrun with 2 processes) and the longest end-to-end run (a
# merge of one-seed bench runs against a two-seed run): a few more minutes; CI runs them too.
test-scale: $(STAMP)
	$(PY) -m pytest -q -m slow

# Lint the whole tree with the ruff version pinned in pyproject's dev extra (.ci/run runs it before the tests).
lint: $(STAMP)
	$(VENV)/bin/ruff check .

# The smoke benchmark on the shipped indoor model: generate tiny datasets, one short fine-tune each of the
# single-robot model and SRF (and of the two controls), evaluate every method, sweeps, report (a few
# minutes on 2 cores; docs/speed.md). Rerunning skips the stages already done; `make demo DEMO_OUT=...`
# writes elsewhere. The tools are then in .venv/bin (or `source .venv/bin/activate`).
demo: $(STAMP)
	$(VENV)/bin/covpr bench --preset smoke --out $(DEMO_OUT)

# Speed benchmarks (minutes each); they print Markdown tables with the machine they ran on.
# Each script also takes --quick (under 3 minutes) and --json PATH (machine-readable rates and ratios).
bench: $(STAMP)
	$(PY) benchmarks/render_fps.py
	$(PY) benchmarks/scene_build.py
	$(PY) benchmarks/generate_throughput.py
	$(PY) benchmarks/png_encode.py
	$(PY) benchmarks/render_beside_threads.py
	$(PY) benchmarks/train_throughput.py
	$(PY) benchmarks/retrieval.py
	$(PY) benchmarks/simulator_fps.py
	$(PY) benchmarks/scan_build.py
	$(PY) benchmarks/compression.py

clean:
	rm -rf $(VENV) out .pytest_cache
