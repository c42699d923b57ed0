# pointgrasp: `make demo`, `make test`, `make bench`. Each sets up .venv first when
# it is missing or older than pyproject.toml, installing the Debian packages that a
# fresh machine lacks (Open3D needs libusb, libGL, libEGL, libX11 and libgomp; MuJoCo's
# headless rendering needs Mesa's EGL and its CPU renderer, llvmpipe). Where the firmware
# bundle is (../shared/firmware, or $POINTGRASP_FIRMWARE), also its compilers and libsimavr,
# and `make test` first builds the real firmware (`make firmware`, cached) for its tests.

PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
BIN := $(VENV)/bin
SAMPLE := data/sample
DEBIAN_PACKAGES := python3 python3-venv python3-pip libusb-1.0-0 libgl1 libegl1 libx11-6 \
	libgomp1 libudev1 libegl-mesa0 libgl1-mesa-dri libgbm1 libopenni2-0
REALDATA := ../shared/realdata
FIRMWARE := $(or $(POINTGRASP_FIRMWARE),../shared/firmware)
FIRMWARE_PACKAGES := gcc-avr avr-libc binutils-avr arduino-core-avr libsimavr-dev \
	libsimavrparts1 gcc make
ifneq ($(wildcard $(FIRMWARE)/build.sh),)
DEBIAN_PACKAGES += $(FIRMWARE_PACKAGES)
endif

.PHONY: demo test bench lint firmware system-packages clean

demo: $(STAMP)
	$(BIN)/pointgrasp run --rig sim --seed 0 --out out/demo --overwrite
	@echo "the run folder (frames, overlays, calibration, log) is out/demo/"

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	@if [ -f $(FIRMWARE)/build.sh ]; then $(MAKE) --no-print-directory firmware; fi
	$(BIN)/python -m pytest

# Marlin with the project's own settings for VICRA (ADVANCED_OK on and off), and open-dobot, built into the cache
# (~/.cache/pointgrasp/firmware) that the tests use; rebuilt only when either changes.
firmware: $(STAMP) system-packages
	@mkdir -p out/firmware
	$(BIN)/pointgrasp marlin-config --rig vicra > out/firmware/vicra-marlin.txt
	$(BIN)/pointgrasp marlin-config --rig vicra --no-advanced-ok > out/firmware/vicra-marlin-ok.txt
	$(BIN)/python -m drivers.sim.boards out/firmware/vicra-marlin.txt out/firmware/vicra-marlin-ok.txt

bench: $(STAMP) $(SAMPLE)/truth.json
	@if [ -d $(REALDATA)/realsense-tabletop ]; then \
		data="$(REALDATA)/realsense-tabletop $(REALDATA)/osd-tabletop"; \
	else \
		echo "$(REALDATA) is absent: benchmarking on the generated sample"; data=$(SAMPLE); \
	fi; \
	$(BIN)/pointgrasp bench $$data && $(BIN)/pointgrasp bench --batch --repeat 8 $$data && \
	$(BIN)/pointgrasp bench --sim

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports

$(SAMPLE)/truth.json: $(STAMP)
	$(BIN)/pointgrasp synth $(SAMPLE) --frames 4 --objects 5 --seed 0

# Installs only what is missing; needs root or sudo on a machine that lacks something.
system-packages:
	@command -v dpkg-query >/dev/null || exit 0; \
	missing=$$(for p in $(DEBIAN_PACKAGES); do \
		dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || echo $$p; \
	done); \
	if [ -n "$$missing" ]; then \
		echo "installing Debian packages:" $$missing; \
		if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
		$$SUDO apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi

$(STAMP): pyproject.toml
	@command -v dpkg-query >/dev/null && $(MAKE) --no-print-directory system-packages || true
	@if ! $(BIN)/python -c "" 2>/dev/null; then rm -rf $(VENV); $(PYTHON) -m venv $(VENV); fi
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

clean:
	rm -rf $(VENV) $(SAMPLE) out .pytest_cache .ruff_cache
