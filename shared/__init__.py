"""poscon.shared: what agents and coordinator both use.

Sub-packages, lowest first (ARCHITECTURE.md; import-linter enforces the order, tests/test_layering.py):
- ``errors``, ``atomic``, ``timesource``: the exception tree, atomic file writes, injectable time;
- ``model``: the scenario records, TOML load and dump, seeded choices, graphs, gains (design.json);
- ``theory``: tolerances, positivity LPs, regulator equations, mu, Lyapunov, Algorithm 1, checks,
  design, generated scenarios (scipy; cvxpy only inside the functions that solve LMIs);
- ``record``: the row layout, derived quantities, trajectory, summary, run directory;
- ``sim``: the update laws (once) and the in-process simulator;
- ``wire``: keys, messages, codec (the only msgpack user);
- ``transport``: the Bus interface, the Zenoh bus (the only zenoh user), the memory bus, options,
  the GIL-state pin, process setup;
- ``cli``: the argparse helpers and exit codes every program shares.
The pure core (model, theory, record, sim) opens no sockets and imports no zenoh, msgpack or rerun.
"""
