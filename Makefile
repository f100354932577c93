# The two commands of the README (make demo, make test). Each sets up what it needs on a fresh machine first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= out/demo

.PHONY: demo test setup bench clean lock

$(STAMP): pyproject.toml requirements.lock scripts/setup_env.sh
	bash scripts/setup_env.sh $(VENV)
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PY) scripts/demo.py --out $(OUT)

test: $(STAMP)
	$(PY) -m pytest -q --durations=15 tests

bench: $(STAMP)
	for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

# Re-resolve requirements.lock from pyproject.toml with pip-tools (pip's own resolver, so the CPU
# torch wheel resolves as pip install would resolve it), in a throw-away venv.
LOCK_VENV ?= /tmp/ssp-sim2grasp-lock
lock:
	[ -x $(LOCK_VENV)/bin/pip-compile ] || (python3.11 -m venv $(LOCK_VENV) && $(LOCK_VENV)/bin/pip install -q pip-tools)
	CUSTOM_COMPILE_COMMAND="make lock" $(LOCK_VENV)/bin/pip-compile -q pyproject.toml --extra test \
		--strip-extras --allow-unsafe --no-emit-index-url --no-emit-find-links -o requirements.lock
	@grep -q '^torch==.*+cpu' requirements.lock || { echo "requirements.lock: torch is not a CPU build" >&2; exit 1; }
	@! grep -q '^nvidia-' requirements.lock || { echo "requirements.lock: CUDA packages resolved" >&2; exit 1; }

clean:
	rm -rf out .pytest_cache
