"""Benchmark of one filter step (warm-up excluded), ending with one JSON line.

    .venv/bin/python bench/filter_step.py --scenario double_integrator [--steps 2000]
    .venv/bin/python bench/filter_step.py --scenario quadrotor --policies 1,5,65,257,1025 [--steps 1000]

Times SafetyFilter.step (NumPy in, NumPy out, result ready) over states sampled from a filtered
closed-loop episode, for the closed-form QP (the default, ``p50_ms``), the persistent-OSQP backend
(``qpsolvers_osqp_p50_ms``: the same step, QP through one OSQP object updated each call) and
``qpsolvers.solve_qp(solver='osqp')`` (rebuilt every call), and reports compile time apart from
p50/p99 step time, with the machine.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


from plcbf_ros.precision import configure_cpu_runtime, enable_x64  # noqa: E402


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import jax

    return {"cpu": cpu, "cores": os.cpu_count(), "jax": jax.__version__, "device": str(jax.devices()[0]),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def scenario_inputs(name: str, overrides: dict):
    """(filter factory, list of (x, snapshot, u_nom, plan)) for a scenario."""
    from plcbf_ros.config import load_filter
    from plcbf_ros.core.snapshot import make_snapshot

    if name == "double_integrator":
        from plcbf_ros.scenarios.closed_loop import run_episode
        from plcbf_ros.scenarios.double_integrator import DoubleIntegratorWorld, GoToGoalPlanner

        def factory(**extra):
            return load_filter(Path(__file__).resolve().parents[1] / "config" / "double_integrator.yaml",
                               overrides={**overrides, **extra})

        world, planner = DoubleIntegratorWorld(), GoToGoalPlanner()
        ep = run_episode(world, planner, factory(), steps=400)
        f = factory()
        inputs = [(x, make_snapshot(world.visible_obstacles(x, 0.0), 1.0, f.spec.max_obstacles), planner.command(x), None)
                  for x in ep.states[:-1]]
        return factory, inputs
    if name == "highway":
        from plcbf_ros.scenarios.closed_loop import run_episode
        from plcbf_ros.scenarios.highway import HighwayWorld
        from plcbf_ros.scenarios.mpcc import MPCCPlanner

        def factory(**extra):
            return load_filter(Path(__file__).resolve().parents[1] / "config" / "highway.yaml",
                               overrides={**overrides, **extra})

        world = HighwayWorld()
        f = factory()
        planner = MPCCPlanner(v_ref=10.0)
        inputs = []

        def record(k, x, info):
            snap = make_snapshot(world.visible_obstacles(x), world.friction(x), f.spec.max_obstacles)
            inputs.append((np.array(x), snap, np.asarray(info.u_nom), None if planner.plan is None else planner.plan.copy()))

        run_episode(world, planner, f, steps=280, on_step=record)
        return factory, inputs
    if name == "quadrotor":
        from plcbf_ros.scenarios.closed_loop import run_episode
        from plcbf_ros.scenarios.quadrotor import WarehouseWorld, WaypointPlanner

        def factory(**extra):      # the P sweep is over the paper's configuration (P - 1 headings + nominal, 4 s)
            return load_filter(Path(__file__).resolve().parents[1] / "config" / "quadrotor_paper.yaml",
                               overrides={"library_file": "quadrotor_library.yaml", **overrides, **extra})

        world = WarehouseWorld.sampled(np.random.default_rng([0, 0]))
        f = factory(library_count=16)
        planner = WaypointPlanner()
        inputs = []

        def record(k, x, info):
            snap = make_snapshot(world.visible_obstacles(x, k * world.dt), 1.0, f.spec.max_obstacles,
                                 reference_position=x[0:2])
            inputs.append((np.array(x), snap, np.asarray(info.u_nom), None, planner.path.copy()))

        run_episode(world, planner, f, steps=350, on_step=record)
        return factory, inputs
    raise SystemExit(f"unknown scenario '{name}' (known: double_integrator, highway, quadrotor)")


def time_steps(filt, inputs, n_steps: int):
    t0 = time.perf_counter()
    filt.step(*inputs[0])
    compile_s = time.perf_counter() - t0
    for k in range(20):
        filt.step(*inputs[k % len(inputs)])
    ms = np.empty(n_steps)
    for k in range(n_steps):
        args = inputs[k % len(inputs)]
        t = time.perf_counter()
        filt.step(*args)
        ms[k] = (time.perf_counter() - t) * 1e3
    return compile_s, ms


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def quadrotor_main(args, factory, inputs) -> int:
    """One JSON line per library size P (P counts the nominal: P - 1 headings + nominal; P = 1 is the
    nominal alone), with ratio_to_single = p50(P) / p50(1) measured in this process."""
    sizes = [int(v) for v in args.policies.split(",")]
    single = None
    if args.library:        # a library file as shipped, against the paper's library of the nearest size
        return quadrotor_library_main(args, factory, inputs)
    for P in sorted(set(sizes) | {1}):
        if P == 1:
            filt = factory(library=[{"name": "nominal", "type": "waypoint"}])
        else:
            filt = factory(library_count=P - 1)
        compile_s, ms = time_steps(filt, inputs, args.steps)
        p50 = float(np.percentile(ms, 50))
        if P == 1:
            single = p50
        if P not in sizes:
            continue
        res = {"scenario": "quadrotor", "policies": len(filt.policy_names), "horizon_steps": filt.spec.horizon_steps,
               "integrator": filt.spec.integrator, "cbf_condition": filt.spec.cbf_condition,
               "max_obstacles": filt.spec.max_obstacles, "steps_timed": int(len(ms)), "compile_s": round(compile_s, 3),
               "p50_ms": round(p50, 4), "p99_ms": round(float(np.percentile(ms, 99)), 4),
               "mean_ms": round(float(np.mean(ms)), 4), "ratio_to_single": round(p50 / single, 3),
               "single_p50_ms": round(single, 4), "peak_rss_mb": round(peak_rss_mb(), 1), "machine": machine()}
        print(f"quadrotor: P={res['policies']} p50 {res['p50_ms']} ms p99 {res['p99_ms']} ms "
              f"x{res['ratio_to_single']} of P=1, compile {compile_s:.1f} s, peak RSS {res['peak_rss_mb']} MB",
              file=sys.stderr)
        print(json.dumps(res), flush=True)
        del filt
    return 0


def quadrotor_library_main(args, factory, inputs) -> int:
    """One JSON line: p50 of the library file ``args.library`` (its own counts) and of the paper's
    library with the same number of policies (P - 1 headings + nominal), timed alternately twice in
    this process (the best of two each), and their ratio."""
    lib = factory(library_file=args.library, library_count=0)
    P = len(lib.policy_names)
    paper = factory(library_count=P - 1)
    best = {"library": np.inf, "paper": np.inf}
    compile_s = {}
    for _ in range(2):
        for key, filt in (("paper", paper), ("library", lib)):
            c, ms = time_steps(filt, inputs, args.steps)
            compile_s.setdefault(key, round(c, 3))
            best[key] = min(best[key], float(np.percentile(ms, 50)))
    res = {"scenario": "quadrotor", "library": args.library, "policies": P, "p50_ms": round(best["library"], 4),
           "paper_p50_ms": round(best["paper"], 4), "ratio_to_paper": round(best["library"] / best["paper"], 3),
           "compile_s": compile_s, "steps_timed": args.steps, "machine": machine()}
    print(f"quadrotor: {args.library} P={P} p50 {res['p50_ms']} ms, paper library P={P} {res['paper_p50_ms']} ms, "
          f"ratio {res['ratio_to_paper']}", file=sys.stderr)
    print(json.dumps(res), flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="double_integrator")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--unroll", type=int, default=None, help="override lax.scan unroll")
    ap.add_argument("--policies", default="1,5,65,257,1025",
                    help="quadrotor: library sizes P including the nominal (P - 1 headings + nominal)")
    ap.add_argument("--max-obstacles", type=int, default=None, help="override max_obstacles")
    ap.add_argument("--library", default=None,
                    help="quadrotor: time this library file (e.g. quadrotor_recommended_library.yaml) against the "
                         "paper's library of the same size; highway: time it (e.g. highway_library_rich.yaml) "
                         "on the same states after the shipped library (library_p50_ms, library_over_shipped_p50)")
    ap.add_argument("--integrator", default=None, help="override the config's integrator (euler, rk2, rk4)")
    ap.add_argument("--cbf-condition", default=None, help="override the config's cbf_condition (continuous, sampled)")
    ap.add_argument("--tangent-layout", default=None,
                    help="override tangent_layout (auto, rows, vmap, reverse, forward)")
    args = ap.parse_args(argv)
    configure_cpu_runtime()      # as the nodes do (single-threaded XLA CPU kernels unless XLA_FLAGS is set)
    enable_x64()
    overrides = {} if args.unroll is None else {"unroll": args.unroll}
    if args.integrator is not None:
        overrides["integrator"] = args.integrator
    if args.cbf_condition is not None:
        overrides["cbf_condition"] = args.cbf_condition
    if args.max_obstacles is not None:
        overrides["max_obstacles"] = args.max_obstacles
    if args.tangent_layout is not None:
        overrides["tangent_layout"] = args.tangent_layout
    factory, inputs = scenario_inputs(args.scenario, overrides)
    if args.scenario == "quadrotor":
        return quadrotor_main(args, factory, inputs)
    filt = factory()
    compile_s, ms = time_steps(filt, inputs, args.steps)
    _, ms_osqp = time_steps(factory(qp_backend="osqp"), inputs, max(args.steps // 2, 200))
    _, ms_qps = time_steps(factory(qp_backend="qpsolvers", qp_solver="osqp"), inputs, max(args.steps // 4, 200))
    res = {
        "scenario": args.scenario,
        "policies": len(filt.policy_names),
        "horizon_steps": filt.spec.horizon_steps,
        "integrator": filt.spec.integrator,
        "cbf_condition": filt.spec.cbf_condition,
        "unroll": filt.spec.unroll,
        "steps_timed": int(len(ms)),
        "compile_s": round(compile_s, 3),
        "p50_ms": round(float(np.percentile(ms, 50)), 4),
        "p99_ms": round(float(np.percentile(ms, 99)), 4),
        "mean_ms": round(float(np.mean(ms)), 4),
        "qpsolvers_osqp_p50_ms": round(float(np.percentile(ms_osqp, 50)), 4),
        "qpsolvers_osqp_p99_ms": round(float(np.percentile(ms_osqp, 99)), 4),
        "qpsolvers_solve_qp_osqp_p50_ms": round(float(np.percentile(ms_qps, 50)), 4),
        "osqp_over_closed_form_p50": round(float(np.percentile(ms_osqp, 50) / np.percentile(ms, 50)), 3),
        "machine": machine(),
    }
    if args.library and args.scenario == "highway":
        # interleaved rounds (shipped, library, shipped, ...) on the same states, so that a load shared with
        # other jobs falls on both alike; the ratio is the median over rounds of the p50s' ratio
        lib = factory(library_file=args.library)
        lib_compile_s, _ = time_steps(lib, inputs, 20)
        rounds, per = 5, max(args.steps // 5, 50)
        p50 = {"shipped": [], "library": []}
        ms_lib = []
        for _ in range(rounds):
            p50["shipped"].append(float(np.percentile(time_steps(filt, inputs, per)[1], 50)))
            m = time_steps(lib, inputs, per)[1]
            ms_lib.append(m)
            p50["library"].append(float(np.percentile(m, 50)))
        ms_lib = np.concatenate(ms_lib)
        ratio = float(np.median(np.array(p50["library"]) / np.array(p50["shipped"])))
        res.update(library=args.library, library_policies=len(lib.policy_names), library_compile_s=round(lib_compile_s, 3),
                   library_p50_ms=round(float(np.percentile(ms_lib, 50)), 4),
                   library_p99_ms=round(float(np.percentile(ms_lib, 99)), 4),
                   library_interleaved_p50_ms=[round(v, 4) for v in p50["library"]],
                   shipped_interleaved_p50_ms=[round(v, 4) for v in p50["shipped"]],
                   library_over_shipped_p50=round(ratio, 3))
        print(f"highway {args.library}: {res['library_policies']} policies, p50 {res['library_p50_ms']} ms "
              f"(x{res['library_over_shipped_p50']} the shipped library's)")
    print(f"{args.scenario}: {res['policies']} policies x {res['horizon_steps']} steps ({res['integrator']}), "
          f"compile {compile_s:.2f} s; closed-form QP p50 {res['p50_ms']} ms p99 {res['p99_ms']} ms; "
          f"persistent OSQP p50 {res['qpsolvers_osqp_p50_ms']} ms (x{res['osqp_over_closed_form_p50']}); "
          f"qpsolvers.solve_qp(osqp) p50 {res['qpsolvers_solve_qp_osqp_p50_ms']} ms")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
