# Set-up and checks for a fresh machine. `make demo` and `make test` are the README's two commands.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
# torch==2.13.0 first: on a CPU machine it is the local CPU build; a bare `torch` would pull CUDA.
TORCH_PIN ?= torch==2.13.0

.PHONY: demo test install install-dev viewer browser blender lint clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q $(TORCH_PIN)
	$(PIP) install -q -e .
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed pyproject.toml
	$(PIP) install -q -e '.[dev]'
	touch $@

install: $(VENV)/.installed
install-dev: $(VENV)/.installed-dev

# three.js and the glTF validator come from the npm registry and are served locally.
viewer/node_modules/.installed: viewer/package.json viewer/package-lock.json
	cd viewer && npm ci --no-audit --no-fund --loglevel=error
	touch $@
viewer: viewer/node_modules/.installed

# Headless Chromium for the viewer's end-to-end test (Debian's package; needs root or sudo).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else echo "chromium missing: run 'sudo apt-get install chromium' for the viewer test"; fi; }

# Blender for the FBX/Alembic exports and the Blender import tests: its own venv in the user's
# cache folder (bpy 5.0 needs numpy<2); skipped when it is there and works.
blender: $(VENV)/.installed
	$(VENV)/bin/textmesh4d blender install

# the demo ends with `textmesh4d view RUN/animation.glb`, which serves the viewer's packages
demo: install viewer
	$(VENV)/bin/textmesh4d demo

test: install-dev viewer browser blender
	$(PY) -m pytest -n 2 --dist loadgroup -q

lint: install-dev
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/ruff format --check src tests benchmarks

clean:
	rm -rf $(VENV) viewer/node_modules .pytest_cache
