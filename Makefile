# The commands the README names. Everything installs into a project-local virtual environment, $(VENV), made on
# first use: a fresh clone (and so every CI run) starts from nothing, so a requirement that setup.cfg forgets fails
# here instead of passing on packages once installed by hand. PYTHON may point at another interpreter's environment.
VENV ?= .venv
PYTHON ?= $(VENV)/bin/python
PIP = $(PYTHON) -m pip
# A plain `torch` requirement resolves to a multi-GB CUDA build when no torch is installed. Without an NVIDIA GPU
# we install the CPU build first: the CPU wheel pip's own configuration offers (--no-index: its find-links, such as
# a wheel on local disk), else the one on PyTorch's CPU wheel index. Then pip adds torch's dependencies.
TORCH_VERSION ?= 2.13.0
TORCH_CPU_INDEX ?= https://download.pytorch.org/whl/cpu

.PHONY: help venv install-torch install install-tests demo test smoke-extras lint format clean-venv

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/^([a-z-]+):.*## /  make \1\t/' | expand -t 24

$(VENV)/bin/python:
	python3 -m venv $(VENV)

venv: $(if $(filter $(VENV)/bin/python,$(PYTHON)),$(VENV)/bin/python)  ## make the virtual environment (.venv/)

install-torch: venv  ## torch alone: the CPU build unless nvidia-smi is present
	@if $(PYTHON) -c "import torch" 2>/dev/null; then \
		echo "torch $$($(PYTHON) -c 'import torch; print(torch.__version__)') is installed"; \
	elif command -v nvidia-smi >/dev/null 2>&1; then \
		$(PIP) install "torch==$(TORCH_VERSION)"; \
	else \
		$(PIP) install --no-deps --no-index "torch==$(TORCH_VERSION)" 2>/dev/null \
			|| $(PIP) install --no-deps --index-url $(TORCH_CPU_INDEX) "torch==$(TORCH_VERSION)"; \
		$(PIP) install "torch==$(TORCH_VERSION)"; \
	fi

install: install-torch  ## the package and its core requirements
	$(PIP) install -e .

install-tests: install-torch  ## the package with the test extras
	$(PIP) install -e ".[tests]"

demo: install  ## install, then run python -m sb3_bcq.demo (a few minutes)
	$(PYTHON) -m sb3_bcq.demo

# Every test runs on one torch thread (tests/conftest.py), so the suite spreads over the cores (pytest-xdist):
# TEST_WORKERS=1 runs it in one process.
TEST_WORKERS ?= auto
test: install-tests  ## install the test extras, run the suite (on every core)
	$(PYTHON) -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS)

smoke-extras:  ## each README extra in a throwaway venv of its own, running the README's commands for it
	bash .ci/smoke_extras.sh

lint:  ## ruff check and format check
	ruff check sb3_bcq tests benchmarks
	ruff format --check sb3_bcq tests benchmarks

format:  ## ruff format and fix
	ruff format sb3_bcq tests benchmarks
	ruff check --fix sb3_bcq tests benchmarks

clean-venv:  ## remove .venv/
	rm -rf $(VENV)
