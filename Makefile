# sunlit: `make demo` and `make test` work on a fresh Debian machine (they install everything).
VENV    ?= .venv
PYTHON  ?= python3
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
APT_PACKAGES := libusb-1.0-0 libllvm19 chromium

.PHONY: install system-deps test test-fast demo bench clean fixtures

install: $(STAMP)

# Open3D's import needs libusb; Mitsuba's llvm variant needs libLLVM 19 (the machine's 15 aborts it);
# the viewer's test drives Debian's chromium headless (Playwright, no browser download).
system-deps:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  echo "installing Debian packages:$$missing"; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml | system-deps
	$(MAKE) system-deps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev,fixtures,batch]"
	touch $(STAMP)

test: install
	$(PY) -m pytest -q

test-fast: install
	$(PY) -m pytest -q -m "not slow"

demo: install
	$(VENV)/bin/sunlit demo --out sunlit-demo

bench: install
	$(VENV)/bin/sunlit bench prepare --out benchmarks/results/prepare.json

fixtures: install
	$(PY) tools/render_fixture.py examples/courtyard --pano-height 256 --pano-spp 1024 --frame-spp 256 --frames 36

clean:
	rm -rf sunlit-demo .pytest_cache examples/*/.sunlit
