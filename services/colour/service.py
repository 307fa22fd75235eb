"""Colour service: observer/*/matches -> decode_matches -> observer/<id>/decode.

``python -m services.colour.service [--config ZENOH.json5] [--template FILE] [--error-model FILE] [--no-fit-attitude]``.
Work runs on one thread behind a small queue, so Zenoh's callback thread never blocks; when decoding falls
behind, the oldest waiting matches are dropped and counted.

Per observer, the service learns the flight's attitude bias as ``lmuav decode``'s second pass does
(``lmuav.pipeline.attitude_decode_config``), online (``FlightAttitude``): once enough accepted photos place their code cycle
beyond doubt, later frames are decoded with the bias taken off, and the earlier frames whose result the fit changes are
published again (the GCP store keeps a photo's latest decode).
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass

from lmuav.pipeline import ChainConfig, attitude_decode_config, redecode
from lmuav.placement import PlacementConfig
from schemas import keys
from schemas.led_template import LedTemplate, TemplateError, load_template
from schemas.messages import DecodeResult, NodeMatches
from schemas.optical_code import DEFAULT_CODE, CodeConfig
from services.colour.decode import DecodeConfig, decode_matches
from services.runtime.bus import Bus
from services.runtime.service import run_main
from services.runtime.worker import DropOldestWorker, Subscription, run_worker_service

log = logging.getLogger("lmuav.colour")


@dataclass(frozen=True)
class OnlineAttitudeConfig:
    refit_growth: float = 1.5
    """The bias is fitted again, and the kept frames decoded again, each time the flight's accepted photos have grown
    by this factor since the last fit (from ``ChainConfig.min_sure_photos``): a handful of refits per flight, the
    colour work about twice that of one pass."""
    max_kept_frames: int = 2000
    """Decoded frames kept (with their matches) for decoding again; older ones keep the result they were given."""


class FlightAttitude:
    """One observer's flight decoded with its attitude bias learnt as the photos come (``lmuav decode``'s second
    pass, online). Knows nothing of the bus."""

    def __init__(
        self,
        template: LedTemplate,
        chain: ChainConfig | None = None,
        code: CodeConfig = DEFAULT_CODE,
        online: OnlineAttitudeConfig = OnlineAttitudeConfig(),
    ) -> None:
        """``chain``: its decode config (the bias unknown), ``min_sure_photos`` and ``attitude_floor_deg``."""
        self.template, self.chain, self.code, self.online = template, chain or ChainConfig(), code, online
        self.flight_gap_s = PlacementConfig().flight_gap_s
        self._start_flight()

    def _start_flight(self) -> None:
        self.decode_config = self.chain.decode
        self.kept: list[tuple[DecodeResult, NodeMatches]] = []
        self.accepted = 0
        self.next_fit = self.chain.min_sure_photos
        self.last_t: float | None = None

    def decode(self, matches: NodeMatches) -> list[DecodeResult]:
        """The frame's result, then the earlier frames' results that a new fit of the bias changed."""
        t = matches.roi.t
        if self.last_t is not None and abs(t - self.last_t) > self.flight_gap_s:  # another flight: another bias
            self._start_flight()
        self.last_t = t
        result = decode_matches(matches, self.template, code=self.code, config=self.decode_config)
        if result.status != "decoded":
            return [result]
        self.kept.append((result, matches))
        if len(self.kept) > self.online.max_kept_frames:
            self.kept.pop(0)
        self.accepted += result.accepted
        if self.accepted < self.next_fit:
            return [result]
        self.next_fit = math.ceil(self.accepted * self.online.refit_growth)
        return [result, *self._refit()]

    def _refit(self) -> list[DecodeResult]:
        decode = attitude_decode_config([r for r, _ in self.kept], self.chain)
        if decode is None:
            return []
        # one fit serves the frames to come and the kept ones
        self.decode_config = decode
        again = redecode(self.kept, self.template, self.code, decode)  # type: ignore[arg-type]
        changed = [new for (old, _), new in zip(self.kept, again, strict=True) if _outcome(new) != _outcome(old)]
        self.kept = [(new, matches) for new, (_, matches) in zip(again, self.kept, strict=True)]
        self.accepted = sum(r.accepted for r in again)
        return changed


def _outcome(result: DecodeResult) -> tuple:
    """What a decode result decides (a revision that changes only its projection residual or cycle posterior, or its
    code error by less than 1e-4, is not sent again: every frame's would, at every refit; the gates read the code error
    at 0.001 and above)."""
    code_error = None if result.code_error is None else round(result.code_error, 4)
    return result.status, result.sequence, result.accepted, result.check_ok, result.lon, result.lat, result.h, code_error


class DecodeHandler:
    """Decodes one set of matches and publishes the result, and revised ones (run by a DropOldestWorker)."""

    def __init__(
        self, bus: Bus, template: LedTemplate, config: DecodeConfig | None = None, fit_attitude: bool = True
    ) -> None:
        self.bus, self.template, self.config = bus, template, config or DecodeConfig()
        self.fit_attitude = fit_attitude
        self.flights: dict[str, FlightAttitude] = {}

    def __call__(self, key: str, matches: NodeMatches) -> None:
        observer = key.split("/")[1]
        if self.fit_attitude:
            flight = self.flights.setdefault(observer, FlightAttitude(self.template, ChainConfig(decode=self.config)))
            result, *revised = flight.decode(matches)
        else:
            result, revised = decode_matches(matches, self.template, config=self.config), []
        self.bus.count(f"decode_{result.status}")
        if result.accepted:
            self.bus.count("decode_accepted")
        if result.status == "error":
            log.warning("%s (%s): %s", result.frame, result.vehicle, result.reason)
        self.bus.publish(keys.decode(observer), result)
        for again in revised:
            self.bus.count("decode_revised")
            self.bus.publish(keys.decode(observer), again)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.colour.service", description=__doc__)
    parser.add_argument("--config", help="Zenoh client config (JSON5); default: loopback router")
    parser.add_argument("--template", help="LED template file (default: the project's lmuav-x4-19)")
    parser.add_argument("--name", default="colour", help="service name in heartbeats")
    parser.add_argument("--error-model", help="symbol error model JSON (python -m benchmarks fit_symbol_errors); default: built in")
    parser.add_argument("--no-fit-attitude", action="store_true",
                        help="decode every frame with the attitude bias unknown (no online fit, no revised results)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s colour %(levelname)s %(message)s")
    try:
        template = load_template(args.template)
    except TemplateError as exc:
        log.error("%s", exc)
        return 2
    # A bad model file is a UserError: run_main prints it as one line and exits 2.
    config = DecodeConfig.with_error_model_file(args.error_model)

    def build(bus: Bus) -> tuple[DropOldestWorker[NodeMatches], list[Subscription]]:
        worker: DropOldestWorker[NodeMatches] = DropOldestWorker(bus, DecodeHandler(bus, template, config, not args.no_fit_attitude), "colour-worker")
        return worker, [("observer/*/matches", worker.offer, NodeMatches)]

    return run_worker_service(args.name, "observer", args.config, build)

if __name__ == "__main__":
    run_main(main)
