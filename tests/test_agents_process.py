"""The agent programs' shell: what `poscon follower --help` needs stays light."""

from __future__ import annotations

import json
import subprocess
import sys


def test_building_the_agent_parsers_loads_no_numpy():
    code = ("import json, sys; from poscon.agents.process import agent_parser; agent_parser('f', True); "
            "agent_parser('l', False); print(json.dumps(sorted(m.split('.')[0] for m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert not {"numpy", "zenoh", "msgpack"} & set(json.loads(out.stdout))
