# endoar — two set-up commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= out/demo

.PHONY: venv test bench demo clean

$(STAMP): pyproject.toml
	@# Mesa's software EGL for the headless GL renderer (the renderer falls back to ray casting without it)
	@# and Debian's Chromium for the browser-UI test (Playwright drives /usr/bin/chromium; no browser download)
	-@if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = "0" ]; then \
		pkgs=""; ldconfig -p | grep -q libEGL_mesa || pkgs="libegl1 libegl-mesa0 libgl1-mesa-dri"; \
		[ -x /usr/bin/chromium ] || pkgs="$$pkgs chromium"; \
		if [ -n "$$pkgs" ]; then (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$pkgs) >/dev/null 2>&1 \
		|| echo "warning: could not install $$pkgs; rendering uses ray casting, the browser test skips"; fi; fi
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[all,dev]"
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	@# one BLAS thread per pytest worker: two workers on two cores, no oversubscription (the OS-ELM's small
	@# matrix products slow down 10-25x when each worker also spawns a BLAS thread per core)
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q -n 2

bench: $(STAMP)
	$(PY) -m pip install --quiet --no-deps scikit-surgerycore scikit-surgerycalibration pyoselm || echo "peers not installable; benchmarking without them"
	$(PY) bench/run_all.py --out out/bench

demo: $(STAMP)
	$(VENV)/bin/endoar demo --out $(OUT)
	@echo "report: $(OUT)/report.html"

clean:
	rm -rf $(VENV) out .pytest_cache
