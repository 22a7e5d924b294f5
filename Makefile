# The two commands of the README: `make demo` and `make test`. Each creates or reuses .venv,
# installs the package with its dependencies and the system libraries open3d needs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint syslibs install clean

demo: $(STAMP)
	$(BIN)/dozervision demo --out out/demo

# the suite in TEST_WORKERS processes (pytest-xdist); TEST_WORKERS=0: in this process alone
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/ruff check dozervision tests benchmarks
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS)

bench: $(STAMP)
	$(BIN)/python benchmarks/run.py

lint: $(STAMP)
	$(BIN)/ruff check dozervision tests benchmarks

install: $(STAMP)

# open3d needs libGL and libusb at import time; install them only when missing.
syslibs:
	@missing=""; \
	for lib in libGL.so.1:libgl1 libusb-1.0.so.0:libusb-1.0-0; do \
	  so=$${lib%%:*}; pkg=$${lib##*:}; \
	  ldconfig -p 2>/dev/null | grep -q "$$so" || missing="$$missing $$pkg"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system libraries:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml | syslibs
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

clean:
	rm -rf $(VENV) out .cache
