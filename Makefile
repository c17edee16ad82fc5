# The commands the README names. PYTHON may point at a virtual environment's interpreter.
PYTHON ?= python3
PIP = $(PYTHON) -m pip
# A plain `torch` requirement resolves to a multi-GB CUDA build when no torch is installed. Without an NVIDIA GPU
# we install the CPU build first: the CPU wheel pip's own configuration offers (--no-index: its find-links, such as
# a wheel on local disk), else the one on PyTorch's CPU wheel index. Then pip adds torch's dependencies.
TORCH_VERSION ?= 2.13.0
TORCH_CPU_INDEX ?= https://download.pytorch.org/whl/cpu

.PHONY: install-torch install install-tests demo test lint format

install-torch:
	@if $(PYTHON) -c "import torch" 2>/dev/null; then \
		echo "torch $$($(PYTHON) -c 'import torch; print(torch.__version__)') is installed"; \
	elif command -v nvidia-smi >/dev/null 2>&1; then \
		$(PIP) install "torch==$(TORCH_VERSION)"; \
	else \
		$(PIP) install --no-deps --no-index "torch==$(TORCH_VERSION)" 2>/dev/null \
			|| $(PIP) install --no-deps --index-url $(TORCH_CPU_INDEX) "torch==$(TORCH_VERSION)"; \
		$(PIP) install "torch==$(TORCH_VERSION)"; \
	fi

install: install-torch
	$(PIP) install -e .

install-tests: install-torch
	$(PIP) install -e ".[tests]"

demo: install
	$(PYTHON) -m sb3_bcq.demo

test: install-tests
	$(PYTHON) -m pytest -q -p no:cacheprovider

lint:
	ruff check sb3_bcq tests benchmarks
	ruff format --check sb3_bcq tests benchmarks

format:
	ruff format sb3_bcq tests benchmarks
	ruff check --fix sb3_bcq tests benchmarks
