"""Colour service: observer/*/matches -> decode_matches -> observer/<id>/decode.

``python -m services.colour.service [--config ZENOH.json5] [--template FILE] [--error-model FILE]``. Work runs on one
thread behind a small queue, so Zenoh's callback thread never blocks; when decoding falls
behind, the oldest waiting matches are dropped and counted.
"""

from __future__ import annotations

import argparse
import logging

from schemas import keys
from schemas.led_template import LedTemplate, TemplateError, load_template
from schemas.messages import NodeMatches
from services.colour.decode import DecodeConfig, decode_matches
from services.colour.reliability import SymbolErrorModel
from services.runtime.bus import Bus
from services.runtime.service import run_main
from services.runtime.worker import DropOldestWorker, Subscription, run_worker_service

log = logging.getLogger("lmuav.colour")


class DecodeHandler:
    """Decodes one set of matches and publishes the result (run by a DropOldestWorker)."""

    def __init__(self, bus: Bus, template: LedTemplate, config: DecodeConfig | None = None) -> None:
        self.bus, self.template, self.config = bus, template, config or DecodeConfig()

    def __call__(self, key: str, matches: NodeMatches) -> None:
        observer = key.split("/")[1]
        result = decode_matches(matches, self.template, config=self.config)
        self.bus.count(f"decode_{result.status}")
        if result.accepted:
            self.bus.count("decode_accepted")
        if result.status == "error":
            log.warning("%s (%s): %s", result.frame, result.vehicle, result.reason)
        self.bus.publish(keys.decode(observer), result)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.colour.service", description=__doc__)
    parser.add_argument("--config", help="Zenoh client config (JSON5); default: loopback router")
    parser.add_argument("--template", help="LED template file (default: the project's lmuav-x4-19)")
    parser.add_argument("--name", default="colour", help="service name in heartbeats")
    parser.add_argument("--error-model", help="symbol error model JSON (python -m benchmarks fit_symbol_errors); default: built in")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s colour %(levelname)s %(message)s")
    try:
        template = load_template(args.template)
    except TemplateError as exc:
        log.error("%s", exc)
        return 2
    # A bad model file is a UserError: run_main prints it as one line and exits 2.
    config = DecodeConfig(error_model=SymbolErrorModel.from_json(args.error_model)) if args.error_model else DecodeConfig()

    def build(bus: Bus) -> tuple[DropOldestWorker[NodeMatches], list[Subscription]]:
        worker: DropOldestWorker[NodeMatches] = DropOldestWorker(bus, DecodeHandler(bus, template, config), "colour-worker")
        return worker, [("observer/*/matches", worker.offer, NodeMatches)]

    return run_worker_service(args.name, "observer", args.config, build)

if __name__ == "__main__":
    run_main(main)
