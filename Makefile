# heracles-jax. Every target bootstraps .venv when it is missing, so `make test` works on a fresh clone.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# ONNX export: installed without its declared deps (orbax-checkpoint<0.11.37 conflicts with our pin; the
# export needs only the [deploy] extra). `pip check` reports that declared conflict; it is expected.
JAX2ONNX ?= jax2onnx==0.17.1

.PHONY: install test lint bench train-tracker train-generator eval data

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# a venv made with mujoco 3.x: its single package owns mujoco/, which mujoco 4's mujoco-core shares
	@$(PY) -c "import importlib.metadata as m; raise SystemExit(int(m.version('mujoco').split('.')[0]) >= 4)" \
	  2>/dev/null && $(PY) -m pip uninstall -q -y mujoco || true
	$(PY) -m pip install -q -e '.[dev,deploy,viz]'
	$(PY) -m pip install -q --no-deps '$(JAX2ONNX)'
	@touch $(STAMP)

install: $(STAMP)

# Two pytest-xdist workers (this project's machines have 2 cores), whole files per worker so that module
# fixtures (compiled MJX programs) are built once: TEST_WORKERS=0 runs the suite in one process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15

lint: $(STAMP)
	$(PY) -m ruff check .

bench: $(STAMP)
	$(PY) -m train.bench $(ARGS)

# Pass extra flags with ARGS, e.g. make train-tracker ARGS="--preset gpu --motions data_cache/train_real.npz"
train-tracker: $(STAMP)
	$(PY) -m train.tracker $(ARGS)

train-generator: $(STAMP)
	$(PY) -m train.generator $(ARGS)

eval: $(STAMP)
	$(PY) -m eval.sim2sim $(ARGS)

# The real-data corpora of the README's results: the held-out clips (never trained on) and the training
# corpus of every other clip, bones_seed_g1 then lafan1_g1, files in name order: the clip order the shipped
# learner state was trained in (a corpus built in another order is put back in that order by --continue).
MOTIONS ?= ../shared/motions
HELDOUT := lafan1_g1/walk1_subject2 lafan1_g1/dance2_subject4 lafan1_g1/fallAndGetUp2_subject3 \
  lafan1_g1/run2_subject4 lafan1_g1/fight1_subject3 lafan1_g1/jumps1_subject2 \
  bones_seed_g1/walk_forward_loop_002__A024 bones_seed_g1/flip_090_002__A304
data: $(STAMP)
	@test -d $(MOTIONS)/lafan1_g1 -a -d $(MOTIONS)/bones_seed_g1 || \
	  { echo "make data: no lafan1_g1/ and bones_seed_g1/ in MOTIONS=$(MOTIONS)"; exit 1; }
	$(PY) -m heracles_jax.motion build $(addprefix $(MOTIONS)/,$(addsuffix .csv,$(HELDOUT))) --out data_cache/test_real.npz
	$(PY) -m heracles_jax.motion build $(TRAIN_FILES) --out data_cache/train_real.npz
	@if [ -n "$(MIRROR)" ]; then $(PY) -m heracles_jax.motion build $(TRAIN_FILES) --mirror $(call quote,$(MIRROR)) \
	  --out data_cache/train_real_mirror.npz; fi
	@if [ -n "$(FLOOR)" ]; then $(PY) -m heracles_jax.motion build $(TRAIN_FILES) $(if $(MIRROR),--mirror $(call quote,$(MIRROR))) \
	  --floor $(call quote,$(FLOOR)) --out data_cache/train_real_floor.npz; fi

# MIRROR='fallAndGetUp*' (clip-name patterns): also data_cache/train_real_mirror.npz, the training corpus plus
# those clips mirrored left-right (continue the shipped learner on it with --grow-corpus)
MIRROR ?=
# FLOOR='*' (clip-name patterns): also data_cache/train_real_floor.npz, the training corpus (with MIRROR's copies)
# whose frames that sink below the floor are lifted onto it (heracles_jax.motion.floor); the held-out set stays
FLOOR ?=
# clip-name patterns reach the program unexpanded by the shell ('*' would list this folder)
quote = $(foreach p,$(1),'$(p)')
TRAIN_FILES = $(filter-out $(addprefix $(MOTIONS)/,$(addsuffix .csv,$(HELDOUT))), \
  $(sort $(wildcard $(MOTIONS)/bones_seed_g1/*.csv)) $(sort $(wildcard $(MOTIONS)/lafan1_g1/*.csv)))
