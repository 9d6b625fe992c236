"""How close each filter step is to its floor: the same step with the dynamics replaced by the identity.

    .venv/bin/python bench/floor.py [--scenarios double_integrator,highway,quadrotor] [--steps 1000]

For each scenario, interleaved in one process on the same recorded inputs (bench/filter_step.py's):
  * ``step``      the shipped filter step (SafetyFilter.step: NumPy in, NumPy out);
  * ``identity``  the same spec, library, constraints, horizon and QP, but the model's f and g are zero
                  (x stays where it is: an 'exact' linear model gets A = B = 0), so what remains is JAX
                  dispatch, the scans' per-iteration cost, the policies, constraints, selection and QP;
  * ``dispatch``  a jitted x + 1 on the state with the same NumPy round trip (the cost of one call).
Prints p50 per variant, ``step / identity`` and ``identity / dispatch``, and one JSON line per scenario.
The quadrotor runs with ``--policies`` P (default 65: 64 headings + nominal).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np


from plcbf_ros.precision import configure_cpu_runtime, enable_x64  # noqa: E402


def identity_model(model):
    """The model with x_dot = 0 (f = 0, g = 0; a linear model's A, B = 0 for the exact integrator)."""
    import jax.numpy as jnp

    n, m = model.n, model.m
    linear = None if model.linear is None else (np.zeros((n, n)), np.zeros((n, m)))
    return dataclasses.replace(model, f=lambda x, env: jnp.zeros(n, x.dtype),
                               g=lambda x, env: jnp.zeros((n, m), x.dtype), linear=linear)


def interleaved(calls: dict, inputs, steps: int) -> dict:
    """p50 [ms] of each callable on the same inputs, one call of each per round (after a warm-up)."""
    for fn in calls.values():
        for k in range(20):
            fn(*inputs[k % len(inputs)])
    ms = {name: np.empty(steps) for name in calls}
    for k in range(steps):
        args = inputs[k % len(inputs)]
        for name, fn in calls.items():
            t = time.perf_counter()
            fn(*args)
            ms[name][k] = (time.perf_counter() - t) * 1e3
    return {name: float(np.percentile(v, 50)) for name, v in ms.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="double_integrator,highway,quadrotor")
    ap.add_argument("--steps", type=int, default=1000, help="timed rounds (default 1000)")
    ap.add_argument("--policies", type=int, default=65, help="quadrotor library size incl. the nominal (default 65)")
    args = ap.parse_args(argv)
    configure_cpu_runtime()
    enable_x64()
    import jax

    from filter_step import machine, scenario_inputs
    from plcbf_ros.core import SafetyFilter

    bump = jax.jit(lambda x: x + 1.0)
    for name in args.scenarios.split(","):
        factory, inputs = scenario_inputs(name, {})
        filt = factory(library_count=args.policies - 1) if name == "quadrotor" else factory()
        floor = SafetyFilter(dataclasses.replace(filt.spec, model=identity_model(filt.spec.model)), filt.params)
        p50 = interleaved({"step": filt.step, "identity": floor.step,
                           "dispatch": lambda x, *rest: np.asarray(bump(np.asarray(x, float)))}, inputs, args.steps)
        res = {"scenario": name, "policies": len(filt.policy_names), "horizon_steps": filt.spec.horizon_steps,
               "integrator": filt.spec.integrator, "steps_timed": args.steps,
               **{f"{k}_p50_ms": round(v, 4) for k, v in p50.items()},
               "step_over_identity": round(p50["step"] / p50["identity"], 3),
               "identity_over_dispatch": round(p50["identity"] / p50["dispatch"], 1), "machine": machine()}
        print(f"{name}: P={res['policies']} step {p50['step']:.3f} ms, identity dynamics {p50['identity']:.3f} ms "
              f"(step / identity {res['step_over_identity']}), dispatch {p50['dispatch']:.4f} ms", file=sys.stderr)
        print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
