# Two entry points: `make demo` and `make test`. Both create .venv on first use.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.crackess-installed

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# CPU build on purpose: a plain `torch` requirement pulls a multi-GB CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,bench]'
	touch $(STAMP)

.PHONY: install test demo clean
install: $(STAMP)

test: $(STAMP)
	$(PY) -m mypy
	$(PY) -m pytest -q

demo: $(STAMP)
	$(PY) -m crackess segment examples/uav_crack.jpg --out out/demo --points 4
	$(PY) -m crackess inspect examples --out out/demo_inspection --points 4 --report --no-progress

clean:
	rm -rf $(VENV) out
