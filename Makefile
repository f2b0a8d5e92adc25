# Two commands: `make demo` and `make test`. Both create or reuse .venv.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test venv clean bench

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	@$(BIN)/python -c "import open3d" 2>/dev/null || { \
	  echo "open3d import failed: installing libusb-1.0-0"; \
	  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) || \
	  (sudo apt-get update -qq && sudo apt-get install -y -qq libusb-1.0-0); \
	  $(BIN)/python -c "import open3d"; }
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/env3d demo out=outputs/demo

test: $(STAMP)
	$(BIN)/python -m pytest tests

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) outputs
