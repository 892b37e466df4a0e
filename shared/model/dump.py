"""Writing a scenario back as TOML (``loads_scenario(dumps_scenario(sc))`` gives ``sc`` again,
its ``[[fault]]`` tables included).

The run record keeps a copy with every seeded random choice written out (``resolve_random``), so a
run directory replays without the seed's generator (a fault plan's draws come from the seed, which
is written).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from poscon.shared.model.faults import Crash, FaultPlan, Freeze, LinkFault
from poscon.shared.model.scenario import Scenario
from poscon.shared.model.seeded import initial_states, switching_signal


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, np.ndarray):
        return _fmt(v.tolist())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v)} to TOML")


def dumps_scenario(sc: Scenario, resolve_random: bool = False, steps: int | None = None,
                   seed: int | None = None) -> str:
    """The scenario as TOML. With ``resolve_random``, initial states and sigma are written out."""
    lines = [f"name = {_fmt(sc.name)}"]
    if sc.description:
        lines.append(f"description = {_fmt(sc.description)}")
    lines += [
        f"steps = {_fmt(steps if steps is not None else sc.steps)}",
        f"controller = {_fmt(sc.controller)}",
        f"mu = {_fmt(sc.mu)}",
        f"seed = {_fmt(seed if seed is not None else sc.seed)}",
        "",
        "[initial]",
        f"range = {_fmt(list(sc.initial_range))}",
        "",
    ]
    x0, xs = initial_states(sc, seed) if resolve_random else (sc.leader.x, {f.id: f.x for f in sc.followers})
    lines += ["[leader]", f"A = {_fmt(sc.leader.A)}", f"C = {_fmt(sc.leader.C)}"]
    if x0 is not None:
        lines.append(f"x = {_fmt(x0)}")
    for f in sc.followers:
        lines += ["", "[[follower]]", f"id = {f.id}", f"A = {_fmt(f.A)}", f"B = {_fmt(f.B)}", f"C = {_fmt(f.C)}"]
        if f.K1 is not None:
            lines.append(f"K1 = {_fmt(f.K1)}")
        if f.K3 is not None:
            lines.append(f"K3 = {_fmt(f.K3)}")
        if xs[f.id] is not None:
            lines.append(f"x = {_fmt(xs[f.id])}")
    for g in sc.graphs:
        arcs = set(g.arcs)
        edges = sorted((i, j) for i, j in arcs if i < j and (j, i) in arcs)
        single = sorted((i, j) for i, j in arcs if (j, i) not in arcs)
        lines += ["", "[[graph]]", f"name = {_fmt(g.name)}", f"edges = {_fmt([list(e) for e in edges])}"]
        if single:
            lines.append(f"arcs = {_fmt([list(a) for a in single])}")
        lines.append(f"leader = {_fmt(list(g.leader))}")
    sw = sc.switching
    lines += ["", "[switching]"]
    if resolve_random and sw.kind == "random":
        sig = switching_signal(sc, steps, seed)
        lines += ['kind = "sequence"', "dwell = 1", f"sequence = {_fmt([sc.graphs[p].name for p in sig])}"]
    elif sw.kind == "sequence":
        lines += ['kind = "sequence"', f"dwell = {sw.dwell}", f"sequence = {_fmt(list(sw.order))}"]
    else:
        lines += [f"kind = {_fmt(sw.kind)}", f"dwell = {sw.dwell}", f"order = {_fmt(list(sw.order))}"]
    if sc.faults is not None:
        for table in fault_tables(sc.faults):
            lines += ["", "[[fault]]", *(f"{key} = {_fmt(v)}" for key, v in table.items())]
    return "\n".join(lines) + "\n"


def fault_tables(plan: FaultPlan) -> list[dict[str, Any]]:
    """The plan as the ``[[fault]]`` tables ``faults.parse_faults`` reads (it gives the plan back)."""
    out: list[dict[str, Any]] = []
    for f in plan.faults:
        t: dict[str, Any] = {"kind": f.kind}
        if isinstance(f, LinkFault):
            t["links"] = "all" if f.links is None else [list(a) for a in f.links]
            t["both"] = f.both
            t["from"] = f.start
            if f.stop is not None:
                t["to"] = f.stop
            t.update({k: getattr(f, k) for k in _PARAMETERS[f.kind]})
        elif isinstance(f, Crash):
            t.update(agent=f.agent, step=f.step)
            if f.restart_after is not None:
                t["restart_after"] = f.restart_after
        elif isinstance(f, Freeze):
            t.update(agent=f.agent, step=f.step, seconds=f.seconds)
        out.append(t)
    return out


_PARAMETERS = {"drop": (), "bernoulli": ("p",), "gilbert": ("p_enter", "p_exit", "loss", "loss_good"),
               "delay": ("d",)}
"""The kind-specific fields of each link fault, as the plan's keys."""
