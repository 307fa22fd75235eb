"""Matcher service: observer/*/roi -> match_roi -> observer/<id>/matches.

``python -m services.matcher.service [--config ZENOH.json5] [--template FILE] [--no-heading-prior]``.
Matching runs on one thread behind a small queue so Zenoh's callback thread never blocks;
when matching falls behind, the oldest waiting ROIs are dropped and counted (``dropped``).
Counters in the heartbeat: ``match_<status>`` per result, ``match_partial`` for an ``ok``
result with fewer LEDs than the template has.
"""

from __future__ import annotations

import argparse
import logging

from schemas import keys
from schemas.led_template import LedTemplate, TemplateError, load_template
from schemas.messages import RoiResult
from services.matcher.match import MatchConfig, match_roi
from services.runtime.bus import Bus
from services.runtime.service import run_main
from services.runtime.worker import DropOldestWorker, Subscription, run_worker_service

log = logging.getLogger("lmuav.matcher")


class MatchHandler:
    """Matches one ROI and publishes the result (run by a DropOldestWorker)."""

    def __init__(self, bus: Bus, template: LedTemplate, config: MatchConfig) -> None:
        self.bus, self.template, self.config = bus, template, config

    def __call__(self, key: str, roi: RoiResult) -> None:
        observer = key.split("/")[1]
        matches = match_roi(roi, self.template, config=self.config)
        self.bus.count(f"match_{matches.status}")
        if matches.status == "ok" and any(s is None for s in matches.spot_of_led):
            self.bus.count("match_partial")
        if matches.status == "error":
            log.warning("%s (%s): %s", roi.frame, roi.vehicle, matches.reason)
        self.bus.publish(keys.matches(observer), matches)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.matcher.service", description=__doc__)
    parser.add_argument("--config", help="Zenoh client config (JSON5); default: loopback router")
    parser.add_argument("--template", help="LED template file (default: the project's lmuav-x4-19)")
    parser.add_argument("--name", default="matcher", help="service name in heartbeats")
    parser.add_argument("--no-heading-prior", action="store_true", help="ignore the telemetry heading")
    parser.add_argument(
        "--tau", type=float, default=MatchConfig.tau_deg, help="angular threshold of Eq. 8, degrees"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s matcher %(levelname)s %(message)s")
    try:
        template = load_template(args.template)
    except TemplateError as exc:
        log.error("%s", exc)
        return 2
    config = MatchConfig(heading_prior=not args.no_heading_prior, tau_deg=args.tau)
    def build(bus: Bus) -> tuple[DropOldestWorker[RoiResult], list[Subscription]]:
        worker: DropOldestWorker[RoiResult] = DropOldestWorker(bus, MatchHandler(bus, template, config), "matcher-worker")
        return worker, [("observer/*/roi", worker.offer, RoiResult)]

    return run_worker_service(args.name, "observer", args.config, build)

if __name__ == "__main__":
    run_main(main)
