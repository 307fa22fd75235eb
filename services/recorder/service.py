"""``python -m services.recorder.service``: record everything on the bus (``**``) to MCAP files."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from services.recorder.recorder import Recorder
from services.runtime.bus import Bus, load_config
from services.runtime.service import ServiceRunner, run_main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.recorder.service", description=__doc__)
    parser.add_argument("--config", help="Zenoh client config (JSON5); default: loopback router")
    parser.add_argument("--out-dir", default="recordings", help="folder for the MCAP files (default: ./recordings)")
    parser.add_argument("--prefix", default="lmuav", help="file name prefix")
    parser.add_argument("--max-mb", type=float, default=1024.0, help="start a new file past this size (MB)")
    parser.add_argument("--flush-s", type=float, default=0.5, help="close the chunk and fsync this often (s)")
    parser.add_argument("--key", action="append", help="key expression to record (repeatable; default: **)")
    parser.add_argument("--exclude", action="append", default=[], help="key expression not to record (repeatable)")
    parser.add_argument("--name", default="recorder", help="service name in heartbeats")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s recorder %(levelname)s %(message)s")

    if not args.max_mb > 0 or not args.flush_s > 0:
        parser.error(f"--max-mb {args.max_mb} and --flush-s {args.flush_s} must be positive")
    config = load_config(args.config)  # a bad config leaves no empty recordings/ folder behind
    out_dir = Path(args.out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"error: --out-dir {out_dir}: cannot create it ({exc.strerror})", file=sys.stderr)
        return 2
    if not os.access(out_dir, os.W_OK):
        print(f"error: --out-dir {out_dir}: not writable", file=sys.stderr)
        return 2
    bus = Bus(config, name=args.name)
    recorder = Recorder(
        args.out_dir, prefix=args.prefix, max_bytes=int(args.max_mb * 1e6), flush_s=args.flush_s, exclude=args.exclude
    )
    runner = ServiceRunner(args.name, "ground", bus)
    runner.extra_counters = recorder.snapshot
    runner.install_signal_handlers()
    for key in args.key or ["**"]:
        bus.subscribe_raw(key, recorder.offer)
    try:
        runner.run()
    finally:
        bus.close()
        recorder.close()
    return 0


if __name__ == "__main__":
    run_main(main)
