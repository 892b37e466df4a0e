"""A Zenoh router of its own (``topology.router = "process"``), the part of ``zenohd`` a run needs:

    python -m poscon.coordinator.launch.router --listen tcp/10.0.0.1:7447 [runtime flags]

One session in router mode (a Python session can route: field notes), ``listening ENDPOINTS`` on
stdout once it listens (as bound: port 0 resolved), then routing until SIGINT or SIGTERM; the
session is closed on the way out. Its Zenoh threads: ``process.ROUTER_RUNTIME``.
"""

from __future__ import annotations

import argparse
import sys
import threading
from typing import Sequence

from poscon.shared.cli.args import add_runtime_args, runtime_options
from poscon.shared.cli.exits import EXIT_OK, run_main


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="poscon router", description="A Zenoh router for the agents of a run.")
    add_runtime_args(p)  # the flags every runtime program takes; the mode is always router
    args = p.parse_args(argv)
    import dataclasses

    from poscon.shared.transport.process import SignalStop, prepare_runtime_process
    from poscon.shared.transport.zenoh_bus import open_bus

    opts = dataclasses.replace(runtime_options(args), mode="router")
    prepare_runtime_process(opts)
    stop = threading.Event()
    with SignalStop(stop):
        with open_bus(opts, locators=True) as bus:
            # where it really listens (a port 0 resolved): what the clock and the agents connect to
            print(f"listening {' '.join(bus.locators() or opts.listen)}", flush=True)
            stop.wait()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(run_main(main, None, "poscon router"))
