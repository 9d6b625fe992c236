"""The run-metadata contract: what plcbf-launch records in a bag's MCAP metadata so it replays alone.

The record named RUN_METADATA holds the scenario, the params file, the seed, the model and the node's
filter parameters as JSON (a ``library_file`` inlined as ``library``), so plcbf-replay rebuilds the
filter of the run without the files it was started from (plcbf_ros.replay.offline reads it).
"""
from __future__ import annotations

import json

RUN_METADATA = "plcbf_ros.run"     # the MCAP metadata record plcbf-launch writes


def run_metadata(scenario: str, params_file, seed: int) -> dict:
    """What plcbf-launch records about a run: enough to rebuild its filter without the files."""
    from ..config import load_library_entries, load_yaml, node_parameters, resolve_path

    params = dict(node_parameters(load_yaml(params_file, key=str(params_file)), "safety_filter", str(params_file)))
    if "library_file" in params and "library" not in params:     # inline it: the bag stands on its own
        base = params.get("config_dir") or params_file.parent
        params["library"] = load_library_entries(resolve_path(params.pop("library_file"), base))
    return {"scenario": scenario, "params_file": str(params_file), "seed": str(int(seed)),
            "model": str(params.get("model", "")), "filter_parameters": json.dumps(params)}
