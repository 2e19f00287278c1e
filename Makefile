# SeeTree appliance. `make demo` and `make test` create the virtual environment when missing.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup test demo soak eval eval-untuned bench clean model

setup: $(STAMP)

# Reinstall when the dependency list changes.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# Two pytest-xdist workers, one test file each at a time (a file's module fixtures run once).
# Run one after another, the tests keep the two cores only 47 % busy: most of the slow ones are
# real-time drives of the simulated sensors. PYTEST_WORKERS=0 runs them in one process.
PYTEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -rx --durations=15 -n $(PYTEST_WORKERS) --dist loadfile

# The whole appliance (seetree run) on simulated devices: ~3¼ minutes of driving in real time
# (the end of a row, a headland turn, the next row), outputs on localhost (NMEA :10110,
# status http://127.0.0.1:8080/api/status), recordings and logs under out/.
demo: $(STAMP)
	@mkdir -p out
	$(BIN)/seetree run --config seetree_appliance/data/configs/laptop-sim.toml --print-interval 2 \
	    --summary-json out/demo_summary.json

# The 20-minute soak (docs/performance.md): the appliance on a ~23-minute simulated drive (five
# whole rows with headland turns), then resident memory, queues and latency from its log.
soak: $(STAMP)
	@mkdir -p out/soak
	rm -f out/soak/logs/seetree.log*
	$(BIN)/seetree run --config seetree_appliance/data/configs/laptop-soak.toml --print-interval 30 \
	    --summary-json out/soak/summary.json
	$(BIN)/seetree soak-report out/soak/logs/seetree.log --plot out/soak/soak.png --json out/soak/report.json

# The paper's full protocol on the demo map (long: see docs/evaluation.md).
eval: $(STAMP)
	$(BIN)/seetree eval --map maps/demo_orchard.geojson --seed 0 --json out/eval_demo.json --markdown out/eval_demo.md --plot out/eval_demo_plots --trials-csv out/eval_demo_trials.csv

# The same on the orchard nobody tuned on (docs/evaluation.md).
eval-untuned: $(STAMP)
	$(BIN)/seetree eval --map maps/untuned_orchard.geojson --seed 7 --json out/eval_untuned.json --markdown out/eval_untuned.md --plot out/eval_untuned_plots --trials-csv out/eval_untuned_trials.csv

bench: $(STAMP)
	$(BIN)/seetree bench filter --particles 180000 --steps 200 --json out/bench_180k.json

# The project's own trunk/post segmenter (models/MODEL_CARD.md, docs/perception.md). Installs the
# `train` extra (torch, CPU) into .venv when torch is missing: torch is for training only and never
# a runtime dependency; the appliance runs the exported ONNX file with onnxruntime. Renders the
# training frames (seeds 100-104, demo map) under /tmp/seg_train, trains with fixed seeds and
# writes models/trunks.onnx. About 40 min on a 2-core machine.
model: $(STAMP)
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install --quiet -e '.[test,train]'
	$(BIN)/python tools/train_segmenter.py --out models/trunks.onnx

clean:
	rm -rf $(VENV) build *.egg-info

# Hardware design files (docs/hardware.md): BOM.md, POWER.md, CAMERA_GEOMETRY.md, WIRING.md and
# wiring.svg from their CSV/TOML sources, then every hardware/cad/*.scad to out/hardware/stl/
# with Debian's openscad (apt-get install -y openscad).
HW_STL := out/hardware/stl
.PHONY: hardware
hardware: $(STAMP)
	$(BIN)/python hardware/tools/render_bom.py
	$(BIN)/python hardware/tools/power_budget.py
	$(BIN)/python hardware/tools/wiring_diagram.py
	$(BIN)/python hardware/tools/camera_geometry.py
	@command -v openscad >/dev/null || { echo "make hardware: openscad is missing (apt-get install -y openscad)"; exit 1; }
	mkdir -p $(HW_STL)
	set -e; for f in hardware/cad/*.scad; do \
	    echo "openscad $$f -> $(HW_STL)/$$(basename $$f .scad).stl"; \
	    openscad --hardwarnings -q -o $(HW_STL)/$$(basename $$f .scad).stl $$f; \
	done

# --- On the Jetson: run, install, deploy, flash (docs/systemd.md) -------------------------------
# `make run` is `make demo` on the real devices, in the foreground (stop the service first).
# `make install` (as root, on the Jetson) puts a virtual environment with the package in
# $(PREFIX)/.venv, the map/model files and the docs beside it, and the systemd unit, udev rules,
# sysusers and tmpfiles entries in their directories; then creates the user, reloads udev and
# systemd and enables the service. DESTDIR stages everything under another root instead (tests:
# `make -n install DESTDIR=/tmp/x`); then nothing is applied to the running system. The venv is
# built in place, so a staged one only runs from where it was built.
# `make deploy HOST=user@jetson` copies this tree to the Jetson, runs `sudo make install` there and
# restarts the service. `make flash` writes the GNSS receiver's settings (the service must be stopped).
CONFIG       ?= /etc/seetree/seetree.toml
PREFIX       ?= /opt/seetree
DESTDIR      ?=
UNITDIR      ?= /etc/systemd/system
UDEVRULESDIR ?= /etc/udev/rules.d
SYSUSERSDIR  ?= /usr/lib/sysusers.d
TMPFILESDIR  ?= /usr/lib/tmpfiles.d
# --system-site-packages: JetPack's TensorRT, CUDA onnxruntime and pyrealsense2 builds are system packages.
VENV_FLAGS   ?= --system-site-packages
PIP_FLAGS    ?=
HOST         ?=
REMOTE_DIR   ?= seetree-src
GNSS_PORT    ?= /dev/seetree-gnss
SEETREE      ?= $(BIN)/seetree
PY_INSTALL   := $(DESTDIR)$(PREFIX)/.venv/bin/python

# TensorRT caches its engines beside the model (models/trt_cache), but /opt is read-only to the
# service (ProtectSystem=strict): the link sends the cache to /var/cache/seetree (CacheDirectory=).

.PHONY: run install deploy flash

run: $(STAMP)
	$(BIN)/seetree run --config $(CONFIG)

install:
	install -d $(DESTDIR)$(PREFIX)/docs $(DESTDIR)$(PREFIX)/maps $(DESTDIR)$(PREFIX)/models \
	    $(DESTDIR)$(UNITDIR) $(DESTDIR)$(UDEVRULESDIR) $(DESTDIR)$(SYSUSERSDIR) $(DESTDIR)$(TMPFILESDIR) \
	    $(DESTDIR)$(dir $(CONFIG))
	test -x $(PY_INSTALL) || $(PYTHON) -m venv $(VENV_FLAGS) $(DESTDIR)$(PREFIX)/.venv
	$(PY_INSTALL) -m pip install --quiet $(PIP_FLAGS) .
	install -m 0644 maps/*.geojson $(DESTDIR)$(PREFIX)/maps/
	for f in models/*.onnx models/*.md; do [ ! -e "$$f" ] || install -m 0644 "$$f" $(DESTDIR)$(PREFIX)/models/; done
	ln -sfn /var/cache/seetree/trt_cache $(DESTDIR)$(PREFIX)/models/trt_cache
	install -m 0644 docs/systemd.md docs/hardware.md $(DESTDIR)$(PREFIX)/docs/
	install -m 0644 systemd/seetree.service $(DESTDIR)$(UNITDIR)/seetree.service
	install -m 0644 systemd/99-seetree.rules $(DESTDIR)$(UDEVRULESDIR)/99-seetree.rules
	install -m 0644 systemd/seetree.sysusers $(DESTDIR)$(SYSUSERSDIR)/seetree.conf
	install -m 0644 systemd/seetree.tmpfiles $(DESTDIR)$(TMPFILESDIR)/seetree.conf
	test -e $(DESTDIR)$(CONFIG) || install -m 0644 seetree_appliance/data/configs/jetson.toml $(DESTDIR)$(CONFIG)
	if [ -z "$(DESTDIR)" ]; then \
	    systemd-sysusers $(SYSUSERSDIR)/seetree.conf && \
	    systemd-tmpfiles --create $(TMPFILESDIR)/seetree.conf && \
	    udevadm control --reload && udevadm trigger --action=add --subsystem-match=tty \
	        --subsystem-match=usb --subsystem-match=i2c-dev --subsystem-match=video4linux && \
	    systemctl daemon-reload && systemctl enable seetree.service; \
	fi

deploy:
	$(if $(HOST),,$(error make deploy: say where, e.g. make deploy HOST=seetree@jetson.local))
	rsync -az --delete --exclude .git --exclude .venv --exclude out --exclude '*.egg-info' \
	    --exclude __pycache__ --exclude trt_cache ./ $(HOST):$(REMOTE_DIR)/
	ssh $(HOST) 'cd $(REMOTE_DIR) && sudo make install && sudo systemctl restart seetree.service && \
	    systemctl --no-pager --lines=5 status seetree.service'

flash: $(if $(filter $(BIN)/seetree,$(SEETREE)),$(STAMP))
	@if systemctl is-active --quiet seetree.service 2>/dev/null; then \
	    echo "make flash: the seetree service holds the GNSS port: sudo systemctl stop seetree first"; exit 1; fi
	$(SEETREE) flash gnss --port $(GNSS_PORT)
