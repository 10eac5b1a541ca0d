# Two entry points: `make demo` and `make test`. Both create .venv on first use and install the exact
# versions in requirements-lock.txt, so a release made tomorrow cannot change what they run.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.crackess-installed
LOCK   := requirements-lock.txt
# CPU build on purpose: a plain `torch` requirement pulls a multi-GB CUDA build.
TORCH  := torch==2.13.0

# the newest toolchain, in its own environment: `make test-latest`, then `make lock` to adopt it
LATEST_VENV := .venv-latest
LATEST_PY   := $(LATEST_VENV)/bin/python
LATEST_STAMP := $(LATEST_VENV)/.crackess-installed

$(STAMP): pyproject.toml $(LOCK)
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet -c $(LOCK) pip setuptools
	$(PY) -m pip install --quiet -c $(LOCK) $(TORCH)
	# no build isolation: the build backend is the locked setuptools above, not whatever is newest today
	$(PY) -m pip install --quiet -c $(LOCK) --no-build-isolation -e '.[dev,bench]'
	touch $(STAMP)

$(LATEST_STAMP): pyproject.toml
	python3 -m venv $(LATEST_VENV)
	$(LATEST_PY) -m pip install --quiet --upgrade pip setuptools
	$(LATEST_PY) -m pip install --quiet $(TORCH)
	# everything else at its newest; torch stays pinned (an unpinned upgrade pulls a CUDA build)
	echo "$(TORCH)" > $(LATEST_VENV)/torch-pin.txt
	$(LATEST_PY) -m pip install --quiet --upgrade --upgrade-strategy eager -c $(LATEST_VENV)/torch-pin.txt \
	    -e '.[dev,bench]'
	touch $(LATEST_STAMP)

.PHONY: install test test-fast test-newest-torch demo docs-images test-latest lock clean device-pack device-clean
install: $(STAMP)

# two pytest workers (pytest-xdist), each test file on one of them so that a file's exported graphs and
# pipelines are built once, one torch thread each (tests/conftest.py): about 4.5 min on a 2-core machine,
# 7.5 min in one process; `make test-fast` 1.5 min
PYTEST_PAR := -n 2 --dist loadfile

test: $(STAMP)
	$(PY) -m mypy
	$(PY) -m pytest -q $(PYTEST_PAR)

# the suite without the tests marked slow (exports, full frames, training steps): for the edit-test loop
test-fast: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_PAR) -m "not slow"

demo: $(STAMP)
	$(PY) -m crackess segment examples/uav_crack.jpg --out out/demo --points 4
	$(PY) -m crackess inspect examples --out out/demo_inspection --points 4 --report --no-progress

# the pictures in docs/img/ (tests never write there); needs Debian's chromium and ../shared/data
docs-images: demo
	$(PY) docs/img/report_images.py --inspection out/demo_inspection --out docs/img
	$(PY) docs/img/cmrm_maps.py
	$(PY) docs/img/detector_boxes.py

# the frames benchmarks/device_check.sh reads, into .device/ (git-ignored; copy it along to the GPU machine)
device-pack: $(STAMP)
	$(PY) -m benchmarks.device_pack --out .device

device-clean:
	rm -rf .device

# the same suite on the newest releases of every dependency (torch stays the CPU build)
test-latest:
	rm -rf $(LATEST_VENV)
	$(MAKE) $(LATEST_STAMP)
	$(LATEST_PY) -m mypy
	$(LATEST_PY) -m pytest -q $(PYTEST_PAR)

# the suite on the newest torch the index serves, which is what a plain `pip install crackess` gets: the
# CUDA build, about 6 GB installed, runs on a CPU. Its own venv and its own constraint (a pip configuration
# that caps torch is overridden for this venv only). Not part of CI; run it before each lock refresh.
NEWEST_VENV := .venv-newest-torch
test-newest-torch:
	rm -rf $(NEWEST_VENV)
	python3 -m venv $(NEWEST_VENV)
	echo "" > $(NEWEST_VENV)/no-constraints.txt
	PIP_CONSTRAINT=$(NEWEST_VENV)/no-constraints.txt $(NEWEST_VENV)/bin/python -m pip install --quiet --upgrade \
	    pip setuptools torch
	PIP_CONSTRAINT=$(NEWEST_VENV)/no-constraints.txt $(NEWEST_VENV)/bin/python -m pip install --quiet \
	    -e '.[dev,bench]'
	$(NEWEST_VENV)/bin/python -c "import torch; print('torch', torch.__version__)"
	$(NEWEST_VENV)/bin/python -m mypy
	$(NEWEST_VENV)/bin/python -m pytest -q $(PYTEST_PAR)

# adopt what test-latest installed as the new lock (run after a green `make test-latest`)
lock: $(LATEST_STAMP)
	{ echo "# Exact versions that \`make test\` and \`make demo\` install (pip -c). Refresh: \`make test-latest && make lock\` (docs/toolchain.md)."; \
	  $(LATEST_PY) -m pip freeze --all --exclude-editable | sed 's/^\(torch==[^+]*\)+.*/\1/' | sort -f; } > $(LOCK)

clean:
	rm -rf $(VENV) $(LATEST_VENV) out
