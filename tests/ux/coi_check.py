"""Run inside .venv-coi (gymnasium 0.29, numpy<2, the real cernml-coi): CERN's checker on the bridge,
then a GeOFF-style optimisation loop (scipy COBYLA on compute_single_objective) and a policy rollout."""

from __future__ import annotations

import json
import warnings

import numpy as np
import scipy.optimize
from cernml import coi

from machine_interface.coi_bridge import CoiOptEnv
from machine_interface.config import FermiSimConfig, make_env
from machine_interface.fermi_sim import FermiSimOptions

warnings.simplefilter("ignore")  # the checker warns about optional render modes
env = CoiOptEnv(make_env(FermiSimConfig(name="fermi-sim", sim=FermiSimOptions(seed=0))))
optimum = env.base.window.to_state(env.base.machine.inner.optimum_raw)
start = np.clip(optimum + np.array([0.15, -0.1, 0.12, -0.08]), 0, 1).tolist()
env.reset(options={"state": start})
coi.check(env, warn=True)
# The checker samples from the spaces without a seed and leaves the machine wherever it ended:
# start the optimisation from the same setting every time, so the run is reproducible.
env.reset(seed=0, options={"state": start})
x0 = env.get_initial_params()
assert env.optimization_space.contains(x0)
initial = env.compute_single_objective(x0)
result = scipy.optimize.minimize(env.compute_single_objective, x0, method="COBYLA",
                                 options={"rhobeg": 0.05, "maxiter": 60})
obs, _ = env.reset(options={"from_current": True})
print(json.dumps({"check": "passed", "single_optimizable": isinstance(env, coi.SingleOptimizable),
                  "opt_env": isinstance(env, coi.OptEnv) if hasattr(coi, "OptEnv") else None,
                  "gymnasium": __import__("gymnasium").__version__, "numpy": np.__version__,
                  "initial_objective": initial, "final_objective": float(result.fun),
                  "obs_in_space": bool(env.observation_space.contains(obs)), "evaluations": env.evaluations}))
