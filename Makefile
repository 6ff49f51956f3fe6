# gripforce: everything a new machine needs goes through `make install`.
# Quick start: `make demo` (the whole pipeline on the virtual rig) and `make test`.

VENV      ?= .venv
PYTHON    ?= python3
PY        := $(VENV)/bin/python
PIP       := $(VENV)/bin/pip
# Debian packages: the AVR toolchain + Arduino core and simavr (firmware-in-the-loop),
# avrdude (offline `rig flash`), OpenSCAD + Xvfb (CAD), ffmpeg (H.264 of synthetic videos).
APT_PKGS  := gcc-avr avr-libc binutils-avr arduino-core-avr simavr libsimavr-dev libelf-dev \
             pkgconf avrdude openscad xvfb xauth ffmpeg

.PHONY: install system-deps firmware cad test check lint demo clean

install: system-deps $(VENV)/.installed

system-deps:
	@scripts/ensure-apt.sh $(APT_PKGS)

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -e '.[dev]'
	touch $@

firmware: install
	$(MAKE) -C firmware all
	$(MAKE) -C firmware/sim all

cad: install
	$(MAKE) -C cad all

lint: install
	$(VENV)/bin/ruff check .

test: install firmware lint
	$(PY) -m pytest

# The fast lane for the edit-test loop: ruff and every test not marked slow, firmware or cad.
# `make test` (what CI runs) stays the whole suite.
check: install lint
	$(PY) -m pytest -q -m "not slow and not firmware and not cad"

demo: install
	$(VENV)/bin/rig demo

clean:
	rm -rf build firmware/build firmware/sim/build cad/build .pytest_cache
