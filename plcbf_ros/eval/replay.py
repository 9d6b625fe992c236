"""`plcbf-replay <run.mcap>`: re-run the core filter over a recorded episode and compare commands.

Walks the bag in log-time order keeping the latest state, obstacles, friction, plan and path (as the
node's input supervision would), runs SafetyFilter.step on every nominal command, and compares
with the command the node reported for that same nominal in its /diagnostics (status ok; fallbacks
depend on the node's input timing, not on the filter). The filter is a pure function of its
inputs, so a replay reproduces the node unless the bag's message order differs from what the node
saw (recorder and node receive independently). Prints a summary and one JSON line.

The filter's parameters: those ``plcbf-launch`` recorded in the bag (MCAP metadata record
``plcbf_ros.run``: scenario, params file, and the node's parameters with the library inlined), or
``--params FILE``. A bag that does not fit the parameters is a one-line error (exit code 2).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

RUN_METADATA = "plcbf_ros.run"     # the MCAP metadata record plcbf-launch writes


class ReplayError(ValueError):
    """The bag and the parameters do not fit (or one of them cannot be read); a one-line message."""


def run_metadata(scenario: str, params_file, seed: int) -> dict:
    """What plcbf-launch records about a run: enough to rebuild its filter without the files."""
    from ..core.config import load_library_entries, load_yaml, node_parameters, resolve_path

    params = dict(node_parameters(load_yaml(params_file, key=str(params_file)), "safety_filter", str(params_file)))
    if "library_file" in params and "library" not in params:     # inline it: the bag stands on its own
        base = params.get("config_dir") or params_file.parent
        params["library"] = load_library_entries(resolve_path(params.pop("library_file"), base))
    return {"scenario": scenario, "params_file": str(params_file), "seed": str(int(seed)),
            "model": str(params.get("model", "")), "filter_parameters": json.dumps(params)}


def _filter_for(bag_path, params_path):
    """(filter, where its parameters came from)."""
    from ..core.config import NODE_ONLY_KEYS, build_filter, load_filter, load_yaml, node_parameters, resolve_path
    from ..ros.bag import read_metadata

    meta = read_metadata(bag_path).get(RUN_METADATA)
    if params_path is None:
        if meta is None or "filter_parameters" not in meta:
            raise ReplayError(f"{bag_path} records no filter parameters (not written by plcbf-launch, or by an "
                              "older one): give them with --params FILE")
        return (build_filter(json.loads(meta["filter_parameters"]), extra_keys=NODE_ONLY_KEYS),
                f"recorded in the bag (scenario {meta.get('scenario')}, {meta.get('params_file')})")
    path = resolve_path(str(params_path), key="--params")
    model = node_parameters(load_yaml(path, key=str(path)), "safety_filter", str(path)).get("model")
    if meta is not None and meta.get("model") and model != meta["model"]:
        raise ReplayError(f"--params {params_path} is for model '{model}', but the bag was recorded with model "
                          f"'{meta['model']}' (scenario {meta.get('scenario')}, {meta.get('params_file')}); "
                          "leave --params out to use the recorded parameters")
    return load_filter(path), str(path)


def replay(bag_path, params_path=None, tol: float = 1e-9) -> dict:
    """``params_path`` None: the parameters recorded in the bag."""
    from ..core.snapshot import make_snapshot
    from ..ros import conversions as conv
    from ..ros.bag import read_bag

    filt, source = _filter_for(bag_path, params_path)
    x = obstacles = plan = path = None
    mu = 1.0
    replayed = {}         # nominal command (exact floats) -> replayed filtered command
    recorded = []         # (nominal, cmd) pairs from the node's diagnostics
    for topic, _type, _t, msg in read_bag(bag_path, topics=["/state", "/obstacles", "/friction", "/nominal_plan",
                                                            "/nominal_path", "/nominal_cmd", "/diagnostics"]):
        try:
            x, obstacles, mu, plan, path = _take(topic, msg, filt, conv, (x, obstacles, mu, plan, path))
        except conv.MessageError as exc:
            raise ReplayError(f"the bag's {topic} does not fit the filter's model '{filt.spec.model.name}' "
                              f"(parameters {source}): {exc}") from None
        if topic == "/nominal_cmd" and x is not None and obstacles is not None:
            u_nom = conv.command_from_msg(msg, filt.m)
            snap = make_snapshot(obstacles, mu, filt.spec.max_obstacles,
                                 reference_position=x[list(filt.spec.model.position_indices)])
            replayed[tuple(float(v) for v in u_nom)] = filt.step(x, snap, u_nom, plan, path)[0]
        elif topic == "/diagnostics":
            for st in msg.status:
                vals = {kv.key: kv.value for kv in st.values}
                if "nominal" in vals and "cmd" in vals and vals.get("status_code") == "0":
                    recorded.append((tuple(float(v) for v in vals["nominal"].split(",")),
                                     np.array([float(v) for v in vals["cmd"].split(",")])))
    compared = matched = 0
    worst = 0.0
    skipped = 0
    for u_nom, u_node in recorded:       # the node's OK commands (fallbacks depend on its input timing)
        if u_nom not in replayed:
            skipped += 1
            continue
        err = float(np.max(np.abs(u_node - replayed[u_nom])))
        compared += 1
        matched += err <= tol
        worst = max(worst, err)
    return {"bag": str(bag_path), "parameters": source, "compared": compared, "matched": matched,
            "unmatched_nominal": skipped, "match_fraction": matched / compared if compared else 0.0, "max_abs_error": worst, "tolerance": tol}


def _take(topic, msg, filt, conv, latest):
    """The latest (state, obstacles, friction, plan, path) after message ``msg`` of ``topic``."""
    x, obstacles, mu, plan, path = latest
    if topic == "/state":
        x = conv.state_from_joint_state(msg, filt.spec.model.state_names)
    elif topic == "/obstacles":
        obstacles = conv.obstacles_from_cloud(msg)
    elif topic == "/friction":
        mu = float(msg.data)
    elif topic == "/nominal_plan":
        plan = conv.plan_from_msg(msg, filt.m)
    elif topic == "/nominal_path":
        path = conv.path_from_msg(msg, len(filt.spec.model.position_indices))
    elif topic == "/nominal_cmd":
        conv.command_from_msg(msg, filt.m)          # a size mismatch is reported here
    return x, obstacles, mu, plan, path


def main(argv=None) -> int:
    from ..precision import configure_cpu_runtime, enable_x64

    ap = argparse.ArgumentParser(
        prog="plcbf-replay", description=__doc__.splitlines()[0],
        epilog="Prints one summary line and one JSON line (bag, parameters, compared, matched, unmatched_nominal, "
               "match_fraction, max_abs_error, tolerance). Exit code 0 when it ran (whatever the match), "
               "2 on an error (unreadable bag, bad parameters, a bag that does not fit them).")
    ap.add_argument("bag", help="an MCAP file written by plcbf-launch (out/<scenario>-<time>/run.mcap)")
    ap.add_argument("--params", default=None, metavar="FILE",
                    help="the safety_filter parameters file to replay with (default: the parameters plcbf-launch "
                         "recorded in the bag; a bare name is also looked up in config/)")
    ap.add_argument("--tol", type=float, default=1e-9,
                    help="largest |u_node - u_replayed| (per input) that counts as identical (default 1e-9)")
    args = ap.parse_args(argv)
    configure_cpu_runtime()
    enable_x64()
    from ..core.config import ConfigError
    from ..ros.bag import BagError

    try:
        res = replay(args.bag, args.params, args.tol)
    except (ReplayError, ConfigError, BagError) as exc:
        print(f"plcbf-replay: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:    # never a traceback: one line naming what failed
        print(f"plcbf-replay: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    print(f"replayed {res['compared']} commands: {res['matched']} identical (|du| <= {args.tol}), "
          f"max |du| {res['max_abs_error']:.3g} ({res['unmatched_nominal']} without a replayable nominal); "
          f"parameters {res['parameters']}")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
