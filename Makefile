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

# The suite in two parts (tests/conftest.py says which test is which): the offline tests on both cores, then the
# real-time ones alone; the exit status is the first failure's.  QS_SHARED_RUNS lets the second part read the
# offline flights the first made (tests/test_safety.py's conflict runs), for this run only.
test: $(STAMP)
	@shared=$$(mktemp -d); \
	QS_SHARED_RUNS=$$shared $(BIN)/python -m pytest -q -m offline -n 2 --dist loadgroup --durations=15; a=$$?; \
	QS_SHARED_RUNS=$$shared $(BIN)/python -m pytest -q -m "not offline" --durations=25; b=$$?; \
	rm -rf $$shared; test $$a -eq 0 && test $$b -eq 0

demo: $(STAMP)
	$(BIN)/python -m scenarios.demo --out $(OUT)

bench: $(STAMP)
	$(BIN)/python -m bench --out bench/results

clean:
	rm -rf $(VENV) out bench/results
