# Set-up on a fresh machine. `make demo` and `make test` each build .venv from nothing.
PY ?= python3
VENV ?= .venv
BIN = $(VENV)/bin
# dev/CI take the CPU torch wheel; GPU users install their own torch before `pip install fsi2p`.
TORCH_SPEC ?= torch==2.13.0

.PHONY: install demo test clean

$(BIN)/fsi2p: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q "$(TORCH_SPEC)"
	$(BIN)/pip install -q -e ".[dev]"
	touch $(BIN)/fsi2p

install: $(BIN)/fsi2p

demo: install
	$(BIN)/fsi2p demo --out out/demo

test: install
	$(BIN)/pytest

clean:
	rm -rf $(VENV) out
