"""poscon.shared: what agents and coordinator both use.

Layering (enforced by tests/test_layering.py):
- pure core: ``errors``, ``scenario``, ``graphs``, ``laws``, ``positive``, ``regulator``, ``stepsize``,
  ``copositive``, ``checks``, ``design``, ``simulator``, ``record`` -- numpy/scipy only, no sockets,
  no zenoh, msgpack or rerun. (``lmi`` and the P0 search import cvxpy lazily, inside functions.)
- wire protocol: ``protocol.keys``, ``protocol.messages``, ``protocol.codec`` (the only msgpack user).
- ``transport``: the one module that imports zenoh.
"""
