"""Collision audit of a simulated closed loop: for each failed trial, was the failure avoidable, and
by whom? Scenario-agnostic core; the scenarios plug in an adapter (quadrotor/audit.py, highway/audit.py).

For a failed trial (the state at filter step k_imp violates the world's failure test: a collision, or
off the road / loss of control where the world has them) the audit reports
  * the hit obstacle and the step k_sense at which it was first sensed (the start of the run of steps,
    ending at impact, in which perception reported it; 0 for an obstacle known from the start);
  * the last certified step k_cert (the last step before impact with some H_T > 0) and the steps
    without a certificate between it and the impact;
  * the trigger step k_trig = k_cert + 1 (the final loss of the certificate; k_imp - 1 when the trial
    collided with a certificate) and whether an obstacle was newly sensed there;
  * the policies the filter selected over the last steps and its best H_T just before the trigger;
  * whether an escape existed: a brute force over the adapter's maneuver family, each maneuver
    integrated with the TRUE model (``adapter.step``) against the TRUE future of the world
    (``adapter.violated``, which knows every obstacle, sensed or not), from k_sense, k_cert and k_trig.

Every check asks the question the filter asks, over the filter's horizon N: a maneuver (or a library
rollout) "is collision-free from step k" when none of the states it reaches at steps k + 1 .. k + N
violates the world's failure test. Reference steps more than one horizon before impact are moved up
to k_imp - N (a window that ends before the impact says nothing about it). Classification:
  unavoidable  no maneuver of the family is collision-free from k_sense nor from k_cert;
  library      an escape existed, but at k_trig no rollout of the filter's library (as predicted by the
               filter at that step) was collision-free under the true future: perfect knowledge would
               not have saved the library;
  filter       the library had a collision-free rollout at k_trig, but the filter did not take it
               (it could not see the obstacle, or its rule for choosing without a certificate erred).

An adapter provides: ``dt``; ``horizon_steps`` (N); ``family`` (a ManeuverFamily);
``step(X (M, n), U (M, m)) -> X'`` (the true model, batched, inputs clipped to the box);
``violated(X (M, n), k) -> (M,) bool`` (the true failure test at step k);
``rollout_violated(rollouts (P, N + 1, d), k) -> (P,) bool`` (the same test on the filter's predicted
rollouts from step k, sample j at step k + j); ``hit_obstacle(x, k) -> (index, label)``;
``sensed(index, x, k) -> bool``; ``sensed_set(x, k) -> frozenset`` (what perception reported at step k).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

CLASSES = ("unavoidable", "library", "filter")


@dataclasses.dataclass
class ManeuverFamily:
    """M maneuvers: ``control(X (M, n), j) -> U (M, m)`` is the input of every maneuver at its j-th step
    (j = 0 at the reference step); ``describe(i)`` names maneuver i (e.g. 'h=90deg s=3 for 1.0 s, then ...')."""

    size: int
    control: Callable
    describe: Callable


def brute_force(adapter, x0, k0: int, steps: int) -> np.ndarray:
    """(M,) True for every maneuver of ``adapter.family`` whose true closed loop from state x0 at step k0
    reaches no failing state at steps k0 + 1 .. k0 + steps."""
    fam = adapter.family
    X = np.repeat(np.asarray(x0, float)[None], fam.size, axis=0)
    ok = np.ones(fam.size, bool)
    for j in range(steps):
        X = adapter.step(X, fam.control(X, j))
        ok &= ~adapter.violated(X, k0 + j + 1)
    return ok


@dataclasses.dataclass
class TrialRecord:
    """What the audit needs of one failed closed loop (T filter steps, the state T violates).

    states (T + 1, n); selected (T,) policy index; H (T, P) H_T per policy; policy_names (P,);
    rollouts: step k -> (P, N + 1, d) the filter's predicted rollouts at step k (at least the steps
    the audit looks at); failure: the world's failure reason."""

    label: str
    states: np.ndarray
    selected: np.ndarray
    H: np.ndarray
    policy_names: tuple
    rollouts: dict
    failure: str


def _runs(names) -> str:
    """'h24 x3 -> h63 x2': the selected policies as runs, oldest first."""
    out, prev, n = [], None, 0
    for s in list(names) + [None]:
        if s == prev:
            n += 1
            continue
        if prev is not None:
            out.append(prev if n == 1 else f"{prev} x{n}")
        prev, n = s, 1
    return " -> ".join(out)


def audit_trial(adapter, rec: TrialRecord, last: int = 10) -> dict:
    """The audit of one failed trial (module docstring): a JSON-ready dict with its class."""
    T = len(rec.selected)
    k_imp = T                                       # the state after filter step T - 1 failed
    N = int(adapter.horizon_steps)
    H = np.asarray(rec.H, float).reshape(T, -1)
    certified = np.any(H > 0.0, axis=1)
    cert_steps = np.flatnonzero(certified)
    k_cert = int(cert_steps[-1]) if len(cert_steps) else -1
    lost_before = T - 1 - k_cert                    # trailing steps without a certificate
    k_trig = k_cert + 1 if lost_before > 0 else T - 1
    idx, hit = adapter.hit_obstacle(rec.states[k_imp], k_imp)
    k_sense = None
    if idx is not None:
        k = T - 1
        while k >= 0 and adapter.sensed(idx, rec.states[k], k):
            k -= 1
        k_sense = k + 1 if k < T - 1 else None      # None: not sensed at the last step before impact
    earliest = max(k_imp - N, 0)
    refs = {"sensed": None if k_sense is None else max(k_sense, earliest), "certified": max(k_cert, earliest),
            "trigger": max(k_trig, earliest)}
    escape = {}
    for name, k in refs.items():
        if k is None:
            escape[name] = None
            continue
        ok = brute_force(adapter, rec.states[k], k, N)
        first = np.flatnonzero(ok)
        escape[name] = {"step": int(k), "escapes": int(ok.sum()), "of": int(ok.size),
                        "example": adapter.family.describe(int(first[0])) if len(first) else None}
    library = {}
    for name in ("certified", "trigger"):
        k = refs[name]
        ro = rec.rollouts.get(k)
        if ro is None:
            raise KeyError(f"{rec.label}: no recorded rollouts at step {k}")
        bad = adapter.rollout_violated(np.asarray(ro, float), k)
        library[name] = {"step": int(k), "collision_free": [rec.policy_names[i] for i in np.flatnonzero(~bad)]}
    new = sorted(adapter.sensed_set(rec.states[k_trig], k_trig) - adapter.sensed_set(rec.states[k_trig - 1], k_trig - 1)) \
        if k_trig > 0 else []
    has_escape = any(e is not None and e["escapes"] > 0 for n, e in escape.items() if n in ("sensed", "certified"))
    if not has_escape:
        cls = "unavoidable"
    elif not library["trigger"]["collision_free"]:
        cls = "library"
    else:
        cls = "filter"
    lo = max(T - last, 0)
    return {
        "trial": rec.label, "failure": rec.failure, "hit": hit, "impact_step": int(k_imp),
        "first_sensed_step": k_sense, "last_certified_step": k_cert, "uncertified_before_impact": int(lost_before),
        "lost_steps": int(np.sum(~certified)), "trigger_step": int(k_trig),
        "newly_sensed_at_trigger": [str(v) for v in new],
        "best_H_before_trigger": float(np.max(H[k_trig - 1])) if k_trig > 0 else None,
        "best_H_at_trigger": float(np.max(H[k_trig])),
        "selected_last": _runs(rec.policy_names[int(i)] for i in rec.selected[lo:]),
        "escape": escape, "library": library, "class": cls,
    }


def _esc(e) -> str:
    return "-" if e is None else f"{e['escapes']}/{e['of']} (step {e['step']})"


def audit_markdown(audits, title: str) -> str:
    """One table row per audited failure, then the class counts."""
    lines = [f"### {title}", "",
             "| Trial | Hit | Impact step | First sensed | Last certified | Uncertified before impact | Trigger "
             "(newly sensed) | Best H_T before / at trigger [m] | Escapes from first sensed | Escapes from last "
             "certified | Escapes at trigger | Library collision-free at trigger | Selected (last steps) | Class |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a in audits:
        lib = a["library"]["trigger"]["collision_free"]
        hb = "-" if a["best_H_before_trigger"] is None else f"{a['best_H_before_trigger']:.2f}"
        lines.append(
            f"| {a['trial']} | {a['hit']} | {a['impact_step']} | {'-' if a['first_sensed_step'] is None else a['first_sensed_step']} | "
            f"{a['last_certified_step']} | {a['uncertified_before_impact']} | {a['trigger_step']} "
            f"({', '.join(a['newly_sensed_at_trigger']) or 'none'}) | {hb} / {a['best_H_at_trigger']:.2f} | "
            f"{_esc(a['escape']['sensed'])} | {_esc(a['escape']['certified'])} | {_esc(a['escape']['trigger'])} | "
            f"{len(lib)}{' (' + ', '.join(lib[:4]) + (', ...' if len(lib) > 4 else '') + ')' if lib else ''} | "
            f"{a['selected_last']} | **{a['class']}** |")
    counts = {c: sum(a["class"] == c for a in audits) for c in CLASSES}
    lines += ["", f"{len(audits)} failure(s): " + ", ".join(f"{c} {n}" for c, n in counts.items()), ""]
    return "\n".join(lines)


def class_counts(audits) -> dict:
    return {c: sum(a["class"] == c for a in audits) for c in CLASSES}
