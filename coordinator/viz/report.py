"""The ``run/info`` document of a recording: the scenario, the design and the run's metadata as Markdown."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from poscon.shared.model.gains import Design
    from poscon.shared.model.scenario import Scenario


def info_markdown(sc: "Scenario", design: "Design | None", meta: dict[str, Any]) -> str:
    """One page: scenario, N, mu, controller, graphs, steps, gains, then every metadata entry
    (a ``poscon check`` report as its verdict and failed checks, other dicts as JSON)."""
    mu = design.mu if design is not None else sc.mu
    lines = [
        f"# {sc.name}",
        "",
        sc.description or "",
        "",
        f"- followers: N = {sc.N} (ids {', '.join(map(str, sc.ids))}), leader n0 = {sc.leader.n}, q = {sc.leader.q}",
        f"- controller: {design.controller if design is not None else sc.controller} feedback",
        f"- mu = {mu:.6g}" if isinstance(mu, (int, float)) else f"- mu = {mu}",
        f"- graphs: {', '.join(g.name for g in sc.graphs)}; switching {sc.switching.kind}, "
        f"dwell {sc.switching.dwell}, order {', '.join(sc.switching.order)}",
        f"- steps: {meta.get('steps', sc.steps)}",
    ]
    if design is not None:
        src = sorted({g.source for g in design.followers.values()})
        lines.append(f"- gains: {', '.join(src)} (method {design.method})")
    for key, val in meta.items():
        if key == "steps":
            continue
        if isinstance(val, dict) and isinstance(val.get("checks"), list):  # CheckReport.to_json()
            lines += checks_markdown(val)
        elif isinstance(val, (dict, list, tuple)):
            lines += [f"- {key}:", "", "```json", json.dumps(val, indent=2, default=str), "```", ""]
        else:
            lines.append(f"- {key}: {val}")
    return "\n".join(lines) + "\n"


def checks_markdown(report: dict[str, Any]) -> list[str]:
    """``poscon check``'s JSON report as a few lines: the verdict, then every failed check."""
    checks = [c for c in report["checks"] if isinstance(c, dict)]
    failed = [c for c in checks if not c.get("passed", True)]
    ok = report.get("ok", not failed)
    lines = [f"- checks: {'OK' if ok else 'FAILED'}, {len(checks) - len(failed)} of {len(checks)} passed"
             + ("; not passed (informational ones say so):" if failed else "")]
    for c in failed:
        who = "" if c.get("agent") is None else (" leader" if c["agent"] == 0 else f" follower {c['agent']}")
        where = f" graph {c['graph']}" if c.get("graph") else ""
        val = "" if c.get("value") is None else f" (value {c['value']:.6g})"
        lines.append(f"    - {c.get('id')}{who}{where}{val}: {c.get('detail', '')}")
    return lines
