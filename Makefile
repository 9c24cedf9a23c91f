# The README's two commands: `make demo` and `make test`. Everything else is a step of those.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell sha256sum pyproject.toml | cut -c1-12)
DEMO   := demo
# tfds 4.9.2 (+ the protobuf it reads dataset_info with), importable by PYTHONPATH only: tests read our RLDS with it
TFDS_OLD := $(VENV)/tfds-4.9.2
export TF_CPP_MIN_LOG_LEVEL := 2
export TF_ENABLE_ONEDNN_OPTS := 0

.PHONY: demo test lint system-deps browser-deps venv clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (set PYTHON=...)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "installing pinned dependencies into $(VENV) (a few minutes the first time; log in $(VENV)/pip.log)"
	@# open3d-cpu and the CUDA build `open3d` (pinned before) install the same files: an old venv drops the latter
	@if $(PY) -m pip show -q open3d >/dev/null 2>&1; then $(PY) -m pip uninstall -y -q open3d open3d-cpu; fi
	$(PY) -m pip install --disable-pip-version-check -e '.[dev,verify]' > $(VENV)/pip.log 2>&1 || { tail -40 $(VENV)/pip.log; exit 1; }
	@echo "installing tfds 4.9.2 (the release Octo and OpenVLA pin) beside it, for the RLDS compatibility test"
	rm -rf $(TFDS_OLD) && $(PY) -m pip install --disable-pip-version-check -q --no-deps --target $(TFDS_OLD) \
	  'tensorflow-datasets==4.9.2' 'protobuf==6.31.1' >> $(VENV)/pip.log 2>&1 || { tail -20 $(VENV)/pip.log; exit 1; }
	rm -f $(VENV)/.installed-*; touch $(STAMP)

venv: $(STAMP)

# open3d's shared library needs libusb-1.0 (Debian package libusb-1.0-0).
system-deps:
	@if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null || \
	  { echo "could not install libusb-1.0-0: run 'apt-get install libusb-1.0-0' as root"; exit 1; }; \
	fi

# The review page's test renders it in headless Chromium (Debian package chromium, /usr/bin/chromium).
browser-deps:
	@if [ ! -x /usr/bin/chromium ]; then \
	  echo "installing chromium (the review page's browser test renders review.html with it)"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium) \
	    >/dev/null 2>&1 || { echo "could not install chromium: run 'apt-get install chromium' as root"; exit 1; }; \
	fi

demo: $(STAMP) system-deps
	$(VENV)/bin/databuild simulate --out $(DEMO) --episodes 16 --seed 7 --faults all
	$(VENV)/bin/databuild build --raw $(DEMO)/raw --calib $(DEMO)/calib --out $(DEMO)/out

lint: $(STAMP)
	$(VENV)/bin/ruff check flows tasks tests bench
	$(VENV)/bin/ruff format --check flows tasks tests bench

test: $(STAMP) system-deps browser-deps lint
	$(PY) -m pytest

clean:
	rm -rf $(DEMO) .pytest_cache
