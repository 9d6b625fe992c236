"""The committed HJ kernels of test_hj_kernel.py (test/data/hj_kernel_21.npz) and of the safe-sets and
coverage commands' test (test/data/hj_kernel_15.npz), and their fresh-solve checks.

The analytic property tests need the 21^4 kernel solved over 6 s (~50-70 s on the 2-core VM); the suite
reads it from test/data instead of solving it every run. What ties the file to the code is a fresh solve
in every run: the same grid over the first half second (``FIRST_SPEC``, ~5 s) must reproduce the values
stored at ``SAMPLE_NODES`` random grid nodes and the convergence record written with the file. Both
files come from ``compute`` of this checkout; rewrite them with

    .venv/bin/python test/experiments/hj_reference_data.py

whenever the solver setup changes (a changed solve fails the fresh check; a new ``FORMAT_VERSION`` makes
``hk.load`` reject the old kernel file).

The commands' test (test_safe_sets.py) runs ``plcbf-eval safe-sets`` and ``coverage`` with ``--hj-points 15``
on the default domain and horizon (``SAFE_SETS_SPEC``: 8 s, ~9 s of CPU to solve); it puts
test/data/hj_kernel_15.npz in the commands' kernel cache, which ``hk.load_or_compute`` reads back after its
checks against the spec. The same grid solved over its first half second (``SAFE_SETS_FIRST_SPEC``) is checked
against test/data/hj_kernel_15_first_half_second.npz in every run.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from plcbf_ros.experiments.safe_sets import hj_kernel as hk

DATA = Path(__file__).resolve().parents[1] / "data"
KERNEL_FILE = DATA / "hj_kernel_21.npz"
FIRST_FILE = DATA / "hj_kernel_21_first_half_second.npz"

GRID = dict(a_max=0.5, radius=1.5, points=(21, 21, 21, 21), lower=(-5.0, -3.0, -2.5, -2.5),
            upper=(3.0, 3.0, 2.5, 2.5))
SPEC = hk.KernelSpec(**GRID, horizon=6.0, time_samples=7)          # the kernel of the property tests
FIRST_SPEC = hk.KernelSpec(**GRID, horizon=0.5, time_samples=3)    # the same solve, t in [-0.5, 0]
SAMPLE_NODES = 5000

# the kernel that `plcbf-eval safe-sets/coverage --hj-points 15 --params config/double_integrator.yaml` ask for
# (a_max = the model's input bound, R = the 1 m obstacle + the 0.55 m robot radius, hj_kernel's default domain)
SAFE_SETS_KERNEL_FILE = DATA / "hj_kernel_15.npz"
SAFE_SETS_FIRST_FILE = DATA / "hj_kernel_15_first_half_second.npz"
SAFE_SETS_SPEC = hk.KernelSpec(a_max=0.5, radius=1.55, points=(15, 15, 15, 15))
SAFE_SETS_FIRST_SPEC = dataclasses.replace(SAFE_SETS_SPEC, horizon=0.5, time_samples=3)


def sample_index(spec=FIRST_SPEC, n=SAMPLE_NODES, seed=0):
    """``n`` distinct grid nodes (seeded) as a tuple of index arrays into values of shape spec.points."""
    flat = np.random.default_rng(seed).choice(int(np.prod(spec.points)), size=n, replace=False)
    return np.unravel_index(np.sort(flat), spec.points)


def load_first(first_file=FIRST_FILE, first_spec=FIRST_SPEC):
    """(values at sample_index(first_spec), convergence record) of a committed first-half-second solve."""
    with np.load(first_file, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"][()]))
        values = z["values"]
    if meta["key"] != first_spec.key() or meta["sample_nodes"] != SAMPLE_NODES:
        raise ValueError(f"{first_file} was written for another spec: rewrite it (see {__file__})")
    return values, meta["convergence"]


def _write_pair(first_spec, first_file, spec, kernel_file):
    first = hk.compute(first_spec)
    np.savez_compressed(first_file, values=first.values[sample_index(first_spec)],
                        meta=np.array(json.dumps({"key": first_spec.key(), "spec": first_spec.as_dict(),
                                                  "sample_nodes": SAMPLE_NODES,
                                                  "convergence": first.convergence})))
    kernel = hk.compute(spec)
    hk.save(kernel, kernel_file)
    with np.load(kernel_file, allow_pickle=False) as z:       # the same keys, compressed (~355 KB, not 780)
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(kernel_file, **arrays)
    hk.load(kernel_file, spec)
    print(f"wrote {first_file} ({first.run_time_s:.1f} s solve) and {kernel_file} ({kernel.run_time_s:.1f} s solve)")


def write():
    """Solve both pairs of specs with this checkout's ``compute`` and write the four files (compressed npz)."""
    from plcbf_ros.precision import enable_x64

    enable_x64()                 # as in the suite (test/conftest.py): the solve must stay float32 anyway
    _write_pair(FIRST_SPEC, FIRST_FILE, SPEC, KERNEL_FILE)
    _write_pair(SAFE_SETS_FIRST_SPEC, SAFE_SETS_FIRST_FILE, SAFE_SETS_SPEC, SAFE_SETS_KERNEL_FILE)


if __name__ == "__main__":
    write()
