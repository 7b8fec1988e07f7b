# QuadSwarm: every target creates .venv when it is missing and installs the project into it.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= out/demo

.PHONY: test demo bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=25

demo: $(STAMP)
	$(BIN)/python -m scenarios.demo --out $(OUT)

bench: $(STAMP)
	$(BIN)/python -m bench --out bench/results

clean:
	rm -rf $(VENV) out bench/results
