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

.PHONY: help venv install-torch install install-tests demo test smoke-extras lint type format clean-venv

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

.PHONY: quickstart wheel-smoke docs

quickstart: install  ## run the README's Quick start blocks, as written, in an empty folder (about a minute)
	python3 .ci/readme_quickstart.py --python $(PYTHON)

wheel-smoke:  ## build the sdist and wheel; in a fresh venv with the wheel, the Quick start and a zoo run
	bash .ci/wheel_smoke.sh

# The site: Markdown pages (MyST) and each algorithm's parameters from its docstrings (autodoc imports the package).
# Warnings are errors: a broken link or a docstring that does not parse fails the build.
docs: install-torch  ## install the docs extra, build the documentation site into docs/_build/html
	$(PIP) install -e ".[docs]"
	$(PYTHON) -m sphinx -W --keep-going -b html docs docs/_build/html

# ruff from $(PYTHON)'s environment (the tests extra has it), installed there alone if it is missing.
RUFF = $(PYTHON) -m ruff
LINT_PATHS = sb3_bcq tests benchmarks docs/conf.py .ci/readme_quickstart.py

lint: venv  ## ruff check and format check
	@$(RUFF) --version >/dev/null 2>&1 || $(PIP) install "ruff>=0.6"
	$(RUFF) check $(LINT_PATHS)
	$(RUFF) format --check $(LINT_PATHS)

# mypy with the settings of [tool.mypy] in pyproject.toml (SB3's, and every ignore named by its code). It runs on
# the interpreter's installed packages, so install the test extras first (make install-tests).
type:  ## mypy on sb3_bcq/
	$(PYTHON) -m mypy sb3_bcq

format: venv  ## ruff format and fix
	@$(RUFF) --version >/dev/null 2>&1 || $(PIP) install "ruff>=0.6"
	$(RUFF) format $(LINT_PATHS)
	$(RUFF) check --fix $(LINT_PATHS)

clean-venv:  ## remove .venv/
	rm -rf $(VENV)
