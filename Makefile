# vipra-jax: every target runs inside .venv (make setup creates it).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
# MJX on CPU deadlocks for batches of >= 128 worlds without this (docs/sources.md §5).
export XLA_FLAGS ?= --xla_cpu_enable_concurrency_optimized_scheduler=false
# JAX's persistent compilation cache: the MJX step and the models compile once per shape across processes (tests,
# stages, the two repro builds). Compiled code is the same either way (the tiny collect gives the same payload
# digests with and without the cache); `make clean` empties it. Every program is kept, however quickly it compiled
# (JAX's default keeps those over 1 s): eager ops and parameter initialisers, compiled by each process on its own
# otherwise, come from the cache in the other test worker, the subprocess tests and repro's second build.
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.xla_cache
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS ?= 0

PRESET ?= tiny
SEED   ?= 0
ARGS   ?=
# The run-time weights' directory (LPIPS, MiniLM: vipra_jax/weights.py fetches them there, sha256-pinned).
VIPRA_CACHE ?= $(HOME)/.cache/vipra-jax
# Chromium for the report's browser test (tests/test_report_html.py): Debian's package.
CHROMIUM ?= chromium

.DEFAULT_GOAL := help
.PHONY: help setup demo cpu-science test test-fast browser repro lint clean data latent latent-analysis tokenizer pretrain finetune eval report ablations bench serve preset-check

help: ## this list (the default goal): every target and what it does
	@echo "make TARGET [PRESET=tiny|cpu|small|paper] [SEED=0] [ARGS='--section.key value ...']"
	@grep -E '^[a-z][a-z-]*:.*## ' $(MAKEFILE_LIST) | sed -E 's/^([a-z-]+):[^#]*## (.*)$$/\1\t\2/' \
		| awk -F '\t' '{ printf "  %-16s %s\n", $$1, $$2 }'

# One line, and the closest preset, for a PRESET that is not one (config.preset names the presets, not the closest).
preset-check:
	@$(PY) -c 'import difflib, sys; from vipra_jax.presets import PRESETS; p = sys.argv[1]; names = ", ".join(sorted(PRESETS)); close = difflib.get_close_matches(p, sorted(PRESETS), 1); hint = f" (did you mean {close[0]}?)" if close else ""; p in PRESETS or sys.exit(f"make: PRESET={p} is not a preset{hint}; expected one of {names}")' '$(PRESET)'

setup: ## create .venv and install the package with dev tools
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[dev]'
	# the LPIPS and MiniLM weights, sha256-pinned, into $$VIPRA_CACHE now (the code fetches them on first use anyway)
	$(PY) -m vipra_jax.models.lpips fetch
	$(PY) -m vipra_jax.models.text fetch
	@echo "setup: done. The commands are in .venv/bin: run them as .venv/bin/vipra ..., or first: source .venv/bin/activate"

demo: preset-check ## the whole pipeline on PRESET (tiny: CPU, <= 10 min): collect -> ... -> eval, ViPRA-FM vs Scratch-FM vs Baseline-FM report
	$(PY) -m stages.pipeline demo --preset $(PRESET) --seed $(SEED) $(ARGS)

test: ## the test suite (tiny configs, CPU; two pytest-xdist workers sharing one tiny chain, the heaviest groups first; the 20 slowest listed)
	$(PY) -m pytest -q -n 2 --dist loadgroup --no-loadscope-reorder --durations=20

test-fast: ## the unit and small integration tests for the edit loop: no tiny chain, no MJX programs (~4 min on 2 cores)
	$(PY) -m pytest -q -n 2 --dist loadgroup -m "not slow and not heavy" --durations=10

browser: ## Debian's headless Chromium, for the report's browser test (tests/test_report_html.py; apt-get, as root)
	@command -v $(CHROMIUM) >/dev/null || { apt-get update -q && apt-get install -y -q chromium; }
	@$(CHROMIUM) --version

lint: ## ruff
	$(VENV)/bin/ruff check vipra_jax stages tests evals benchmarks
	$(VENV)/bin/ruff format --check vipra_jax stages tests evals benchmarks

data: preset-check ## collect: the videos and demos artifacts (MJX Bridge suite, scripted expert) for PRESET
	$(PY) -m stages.collect --preset $(PRESET) --seed $(SEED) $(ARGS)

latent: preset-check ## latent: train the latent action model on the videos, then label videos and demos (needs make data)
	$(PY) -m stages.latent --preset $(PRESET) --seed $(SEED) $(ARGS)

tokenizer: preset-check ## tokenizer: train the image tokenizer (FSQ autoencoder) on the videos, then tokenise videos and demos (needs make data)
	$(PY) -m stages.tokenizer --preset $(PRESET) --seed $(SEED) $(ARGS)

pretrain: preset-check ## pretrain: the multimodal video model on image tokens + latent labels (needs make latent tokenizer)
	$(PY) -m stages.pretrain --preset $(PRESET) --seed $(SEED) $(ARGS)

finetune: preset-check ## finetune: the policy on the demos (ARGS="--finetune.model.head ar" for ViPRA-AR, "--finetune.init scratch" for Scratch, "--finetune.init visuomotor" for the pixel baseline)
	$(PY) -m stages.finetune --preset $(PRESET) --seed $(SEED) $(ARGS)

eval: preset-check ## closed-loop Bridge evaluation of this config's policy (builds whatever it needs upstream)
	$(PY) -m stages.pipeline eval --preset $(PRESET) --seed $(SEED) $(ARGS)

report: preset-check ## Table 1: ViPRA-FM/AR and Scratch-FM/AR evaluated and tabulated, with the action-smoothness figure
	$(PY) -m stages.pipeline report --preset $(PRESET) --seed $(SEED) $(ARGS)

ablations: preset-check ## the ablation table (-AC, -SP2, -LA, +SP3, Scratch), reusing every artifact that already exists
	$(PY) -m stages.pipeline ablations --preset $(PRESET) --seed $(SEED) $(ARGS)

cpu-science: ## the cpu preset's chain (native physics; ViPRA-FM vs Scratch-FM, 96 episodes per task and variant; ~1 h, background)
	$(PY) -m stages.pipeline demo --preset cpu --seed $(SEED) $(ARGS)

repro: ## reproducibility: the tiny pipeline built twice into fresh stores, every payload hash compared
	$(PY) -m stages.pipeline repro --preset tiny --seed $(SEED) $(ARGS)

latent-analysis: ## code usage by motion direction, latent transfer, action probe vs random init (needs make latent)
	$(PY) -m evals.latent_analysis $(ARGS)

bench: ## simulation throughput on this machine (see benchmarks/RESULTS.md for GPU runs)
	$(PY) benchmarks/sim_throughput.py --physics-worlds 1 8 --render-worlds 8 --env-worlds 8 --sizes 64 --repeats 2 $(ARGS)

clean: ## empty the local artifact store (keeps artifacts/README.md), reports/ and the caches in the checkout; says what it leaves
	find artifacts -mindepth 1 -not -name README.md -not -name .vipra-store -exec rm -rf {} + 2>/dev/null || true
	rm -rf .pytest_cache .ruff_cache .hypothesis .xla_cache reports
	@# Caches outside the checkout may be shared (one compile cache for several checkouts; the LPIPS weights that
	@# every run needs): named, not removed.
	@case "$(abspath $(JAX_COMPILATION_CACHE_DIR))" in "$(CURDIR)"/*) ;; *) \
		echo "clean: left JAX's compile cache $(JAX_COMPILATION_CACHE_DIR) (JAX_COMPILATION_CACHE_DIR, outside the checkout; rm -rf it to empty it)";; esac
	@test ! -d "$(VIPRA_CACHE)" || echo "clean: left the LPIPS and MiniLM weights in $(VIPRA_CACHE) (VIPRA_CACHE; fetched again on first use if removed)"
	@test -z "$$VIPRA_ARTIFACTS" || echo "clean: left the artifact store $$VIPRA_ARTIFACTS (VIPRA_ARTIFACTS; vipra artifacts gc prunes it)"

serve: ## serve a finetune artifact over openpi's websocket protocol: make serve POLICY=<id> [ARGS="--host 0.0.0.0"]
	@test -n "$(POLICY)" || { echo "make serve: POLICY=<finetune id prefix> is required (vipra artifacts ls --stage finetune)" >&2; exit 2; }
	$(VENV)/bin/vipra serve --policy $(POLICY) $(ARGS)
