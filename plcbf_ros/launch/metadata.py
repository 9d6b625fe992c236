"""The run-metadata contract: what plcbf-launch records in a bag's MCAP metadata so it replays alone.

The record named RUN_METADATA holds the scenario, the params file, the seed, the model and the node's
filter parameters as JSON (a ``library_file`` inlined as ``library``), so plcbf-replay rebuilds the
filter of the run without the files it was started from (plcbf_ros.replay.offline reads it). plcbf-record
writes the same record from a running node's parameter services (plcbf_ros.ros.node_params).
"""
from __future__ import annotations

import json

from ..ros.node_params import RUN_METADATA, inline_library  # noqa: F401  (the record's name, defined below us)


def run_metadata(scenario: str, params_file, seed: int) -> dict:
    """What plcbf-launch records about a run: enough to rebuild its filter without the files."""
    from ..config import ConfigError, load_yaml, node_parameters

    params = dict(node_parameters(load_yaml(params_file, key=str(params_file)), "safety_filter", str(params_file)))
    missing = inline_library(params, params.get("config_dir") or params_file.parent)   # the bag stands on its own
    if missing:
        raise ConfigError(missing)
    return {"scenario": scenario, "params_file": str(params_file), "seed": str(int(seed)),
            "model": str(params.get("model", "")), "filter_parameters": json.dumps(params)}
