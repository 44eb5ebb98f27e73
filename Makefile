# BRIDGeR pipeline. `make demo` and `make test` install what they need on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
BRIDGER := $(VENV)/bin/bridger
STAMP  := $(VENV)/.installed
OUT    ?= runs/demo
EXECUTOR ?= local

export MUJOCO_GL ?= egl
export RERUN_ANALYTICS ?= false

.PHONY: install demo demo-toy test test-fast bench paper-toy clean

install: $(STAMP)

# torch first, pinned: a bare torch requirement would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,ray]'
	touch $(STAMP)

# The main job on its embedded default (stages/demo.py), nothing downloaded: scripted-expert
# demos on AdroitHandDoor-v1 -> CVAE -> BRIDGeR (from the CVAE with N(0, 1) spread) and DDIM
# (x0-prediction), same network, training seeds 0, 1, 2 each -> evaluate K = 1, 2, 5, 10 ->
# report, and a Rerun recording of two episodes. About 21 minutes on 2 CPU cores (two stages
# at a time); each stage is skipped when its manifest is current.
demo: $(STAMP)
	$(BRIDGER) demo --out $(OUT) --executor $(EXECUTOR)

# The 2D synthetic study's quick preset (~3 minutes).
demo-toy: $(STAMP)
	$(BRIDGER) toy --out runs/toy

paper-toy: $(STAMP)
	$(BRIDGER) toy --out runs/paper-toy --preset paper

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) -m bench --out runs/bench

clean:
	rm -rf $(VENV) *.egg-info

.PHONY: demo-door paper-door-human paper-adroit-expert paper-grasp paper-datasize paper-kitchen paper-cleaning
demo-door: demo

# The paper's Table I setting: the 25 DAPG human door demos; BRIDGeR (CVAE, heuristic,
# Gaussian; power and linear), residual and DDIM at K = 5, 20, 80, the paper's numbers beside
# ours. BUDGET=default (the default: sized to finish overnight on 2 CPU cores) | paper (the
# paper's network widths and steps: days on a CPU, hours on a GPU) | tiny (a minute).
DEMOS  ?= ../shared/data/adroit/door-v0_demos.pickle
BUDGET ?= default
paper-door-human: $(STAMP)
	$(BRIDGER) demo --setting door-human --demos $(DEMOS) --budget $(BUDGET) --out runs/paper-door-human-$(BUDGET) --executor $(EXECUTOR)

# Door, hammer, pen and relocate from DAPG expert rollouts (25 per task, the policy's own
# action noise): BRIDGeR (CVAE power and linear, heuristic on door/hammer, Gaussian),
# residual and DDIM at K = 5, 20, 80. BUDGET as above.
POLICIES ?= ../shared/data/adroit/dapg_policies
# The paper's data-size figure: door, BRIDGeR (CVAE, heuristic), residual, DDIM on 1,250 /
# 2,500 / 5,000 windows of the human demos, K = 80 (stages/datasize.py).
paper-datasize: $(STAMP)
	$(BRIDGER) datasize --demos $(DEMOS) --budget $(BUDGET) --out runs/paper-datasize-$(BUDGET) --executor $(EXECUTOR)

# Table I's Kitchen row on the scripted Franka Kitchen expert's demonstrations: BRIDGeR (CVAE
# Power3 and Linear, Gaussian), residual (CVAE), DDIM; sub-tasks completed at K = 5, 20, 80.
paper-kitchen: $(STAMP)
	$(BRIDGER) demo --setting kitchen --budget $(BUDGET) --out runs/paper-kitchen-$(BUDGET) --executor $(EXECUTOR)

# The paper's cleaning experiment (§VI, Table IV) on the simulated wiping task: 60 episodes of the
# scripted wiping expert with the top camera's 48 x 48 frames; BRIDGeR (CVAE, heuristic, Gaussian),
# residual (CVAE) and DDIM, all seeing the camera, at K = 5, 20, 80; cleaned fraction and success.
paper-cleaning: $(STAMP)
	$(BRIDGER) demo --setting wipe --budget $(BUDGET) --out runs/paper-cleaning-$(BUDGET) --executor $(EXECUTOR)

paper-adroit-expert: $(STAMP)
	$(BRIDGER) demo --setting adroit-expert --policies $(POLICIES) --budget $(BUDGET) --out runs/paper-adroit-expert-$(BUDGET) --executor $(EXECUTOR)

# The 6-DoF grasp study (Tables II, VI, VII): procedural objects labelled by the MuJoCo grasp
# test -> PointNet CVAE -> BRIDGeR (CVAE, heuristic, Gaussian; Power3, Linear), DDIM and
# residual and SE(3)-DiF, each on three training seeds (default budget) -> success and EMD at
# each K -> report. GRASP_BUDGET=default | tiny.
GRASP_BUDGET ?= default
paper-grasp: $(STAMP)
	$(BRIDGER) grasp-study --budget $(GRASP_BUDGET) --out runs/paper-grasp-$(GRASP_BUDGET) --executor $(EXECUTOR)
