# Set-up and entry points. Every target creates .venv at the repository root when missing.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: console test test-fast lint mutants

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, the CPU build: a bare range would pull a multi-GB CUDA build. Where pip finds no local
	# CPU wheel, name the CPU index: make test TORCH_INDEX=https://download.pytorch.org/whl/cpu
	$(PY) -m pip install -q torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(PY) -m pip install -q -e '.[dev,ray,paligemma]'
	touch $(STAMP)

console: $(STAMP)
	$(VENV)/bin/graft console --start

test: $(STAMP)
	MUJOCO_GL=egl $(VENV)/bin/pytest -q

test-fast: $(STAMP)
	MUJOCO_GL=egl $(VENV)/bin/pytest -q -m "not slow and not browser"

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# Mutation testing, not part of CI (docs/mutation.md): mutmut over the learner, the losses, replay and runtime,
# configured in pyproject.toml's [tool.mutmut]; lists the mutants no test killed. A subset:
# make mutants MUTANTS='graft_core.losses*'. Workers: MUTANT_JOBS (default 2).
mutants: $(STAMP)
	$(PY) -c "import mutmut" 2>/dev/null || $(PY) -m pip install -q mutmut
	MUJOCO_GL=egl $(VENV)/bin/mutmut run --max-children $(or $(MUTANT_JOBS),2) $(MUTANTS)
	$(VENV)/bin/mutmut results | grep -E ': (survived|timeout|suspicious|segfault)' || echo "no surviving mutant"
