# The two commands a user needs: `make demo` and `make test`. Both set everything up.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEB_PACKAGES := gcc-avr avr-libc binutils-avr simavr libsimavr-dev libelf-dev pkg-config proj-data libturbojpeg0 gcc libjpeg62-turbo-dev
JPEG_REGION := services/frames/_jpeg_region.so

.PHONY: setup demo test lint bench debs

setup: $(STAMP) $(JPEG_REGION)

debs:
	@missing=""; for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory debs
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

# the ROI's partial JPEG decoding (services/frames/jpeg_region.py); without it regions are cut losslessly
$(JPEG_REGION): services/frames/jpeg_region.c
	@$(MAKE) --no-print-directory debs
	cc -O2 -Wall -shared -fPIC -o $@ $< -ljpeg

demo: setup
	$(VENV)/bin/lmuav demo

test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest -q

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(VENV)/bin/python -m benchmarks
