# Two commands on a fresh machine: `make demo` and `make test` (both create/refresh .venv).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench table1 table1-vref table2 fig1 hj-study venv clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install -qq --no-deps -e . 2>/dev/null || $(PY) -m pip install --quiet --no-deps -e .
	@touch $(STAMP)

SCENARIO ?= highway

# `make demo` runs the ROS closed loop of the highway scenario (simulator + MPCC + filter);
# `make demo SCENARIO=double_integrator` the double integrator, `make demo SCENARIO=quadrotor` the
# warehouse quadrotor (17.5 s: the paper's 350-step episode).
DEMO_DURATION = $(if $(filter highway,$(SCENARIO)),14,$(if $(filter quadrotor,$(SCENARIO)),17.5,40))

demo: $(STAMP)
	$(PY) -m plcbf_ros.launch $(SCENARIO) --duration $(DEMO_DURATION)

test: $(STAMP)
	$(PY) -m pytest -q -n auto --dist loadscope --durations=15 test

bench: $(STAMP)
	$(PY) bench/filter_step.py --scenario double_integrator
	$(PY) bench/filter_step.py --scenario highway
	$(PY) bench/filter_step.py --scenario quadrotor --policies 1,5,65,257,1025 --steps 1000
	$(PY) bench/methods_step.py --scenario highway
	$(PY) bench/methods_step.py --scenario quadrotor
	$(PY) bench/mpcc_step.py
	$(PY) bench/ros_latency.py

table1: $(STAMP)
	$(PY) -m plcbf_ros.experiments highway --trials 50 --vref-offline --out out/table1
	$(PY) -m plcbf_ros.experiments highway --trials 50 --workers 2 --out out/table1 --plot

# The closed-loop v_ref^max column of Table I (bisection over full closed loops on layouts 0-9; ~35 min on 2 cores)
table1-vref: $(STAMP)
	$(PY) -m plcbf_ros.experiments highway --trials 10 --workers 2 --sweep-vref --out out/table1

# Table II: the baselines (MPS, gatekeeper, Backup CBF, PCBF with retrace; MI-MPC over 64 headings + nominal),
# PL-CBF with P = 4..64 headings (+ the research code's +stop library at P = 64), 100 warehouse trials each,
# into out/table2 (results.md, results.json, trials.json, quadrotor_fig3.png).
table2: $(STAMP)
	$(PY) -m plcbf_ros.experiments quadrotor --trials 100 --workers 2 --policies 4,8,16,32,64 --stop-variant 64 \
		--baselines mps,gatekeeper,backup_cbf,pcbf,mi_mpc --out out/table2 --plot

# Fig. 1: every filter's closed loops from the double-integrator slice (vx, vy) = (2, 0) against the HJ
# viability kernel, and the library coverage (the paper's library vs + brake-and-swerve), into docs/results/
# (fig1.*, coverage.*, the kernel slice they share). The 4-D kernel is computed once into out/hj_kernel.
fig1: $(STAMP)
	$(PY) -m plcbf_ros.experiments safe-sets --out docs/results
	$(PY) -m plcbf_ros.experiments coverage --out docs/results \
		--libraries config/double_integrator_library.yaml config/double_integrator_library_plus.yaml

# The HJ kernel's grid-refinement study (docs/results/hj_grid_study.md; 51^4 takes ~10 min per radius on an idle VM)
hj-study: $(STAMP)
	$(PY) -m plcbf_ros.experiments.safe_sets.hj_kernel --points 31,41,51,61 --radius 1.55,1.5 --min-points 51 --out docs/results

clean:
	rm -rf $(VENV) build *.egg-info
