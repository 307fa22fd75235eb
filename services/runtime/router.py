"""The bus router: a Zenoh session in router mode that every service on a host connects to.

``python -m services.runtime.router [--config ROUTER.json5] [--listen ENDPOINT]``. Without a
config it listens on the loopback endpoint of ``LMUAV_ROUTER`` (default tcp/127.0.0.1:7447).
It publishes its own heartbeat like any other service, so ``lmuav status`` shows it.
"""

from __future__ import annotations

import argparse
import logging

from services.runtime.bus import Bus, load_config, router_config
from services.runtime.service import ServiceRunner, run_main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.runtime.router", description=__doc__)
    parser.add_argument("--config", help="Zenoh router config (JSON5); default: loopback router")
    parser.add_argument("--listen", help="endpoint to listen on when no config is given, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--name", default="router", help="service name in heartbeats")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    config = load_config(args.config) if args.config else router_config(args.listen)
    bus = Bus(config, name=args.name)
    runner = ServiceRunner(args.name, "bus", bus)
    runner.install_signal_handlers()
    try:
        runner.run()
    finally:
        bus.close()
    return 0


if __name__ == "__main__":
    run_main(main)
