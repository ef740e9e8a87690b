# Two commands on a fresh machine:  `make demo`  (install + the main job)  and  `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
CLI    := $(VENV)/bin/invrender
DEMO   ?= runs/demo

.PHONY: install demo test clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[llvm,test]'
	touch $@

install: $(VENV)/.installed

# The main job on the built-in default scene: self-check, render a 32-view capture of
# scenes/knot.toml with ground truth, validate it, write a contact sheet, fit its geometry
# (neural SDF, 1500 steps) and then its material and light (1000 steps): about 10 minutes on
# 2 cores; evaluate it on the held-out views.
demo: install
	$(CLI) doctor
	$(CLI) synth scenes/knot.toml --out $(DEMO)/knot --overwrite
	$(CLI) inspect $(DEMO)/knot
	$(PY) scripts/contact_sheet.py $(DEMO)/knot --out $(DEMO)/knot.png
	rm -rf $(DEMO)/knot-fit
	$(CLI) fit $(DEMO)/knot --out $(DEMO)/knot-fit --iters 1500
	$(CLI) eval $(DEMO)/knot-fit $(DEMO)/knot

test: install
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) runs .pytest_cache
