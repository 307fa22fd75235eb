"""`lmuav led`: talk to the LED controller on a serial port, or run its firmware in simavr behind a pty."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from lmuav.errors import UserError
from schemas.led_link import HOST_MODES, Mode
from schemas.optical_code import CodeError, parse_sequence
from services.telemetry.led_driver import LedLink, LedLinkError, Pattern

app = typer.Typer(help="The LED controller: status, show a code or state, simulate the firmware.", no_args_is_help=True)
console = Console()

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
Port = Annotated[str, typer.Argument(help="serial port of the controller, e.g. /dev/ttyUSB0 (or a pty of `lmuav led sim`)")]


def _link(port: str) -> LedLink:
    try:
        return LedLink(port, ack_timeout_s=0.3)
    except LedLinkError as exc:
        raise UserError(str(exc)) from exc


@app.command()
def status(port: Port) -> None:
    """What the controller shows and its frame counters."""
    link = _link(port)
    try:
        st = link.status()
    except LedLinkError as exc:
        raise UserError(str(exc)) from exc
    finally:
        link.close()
    table = Table(title=f"LED controller on {port}")
    for col in ("state", "frames ok", "frames bad", "uptime"):
        table.add_column(col)
    table.add_row(st.state.name.lower(), str(st.frames_ok), str(st.frames_bad), f"{st.uptime_s} s")
    console.print(table)


@app.command()
def show(
    port: Port,
    sequence: Annotated[list[str] | None, typer.Argument(help="19 digits, check digit first (spaces allowed)")] = None,
    mode: Annotated[str, typer.Option(help="code, no_fix, standby or off")] = "code",
    brightness: Annotated[int, typer.Option(min=1, max=255, help="LED brightness, 1-255")] = 64,
) -> None:
    """Show a code (or a state) and wait for the ack. The controller falls back to link-lost after 2 s."""
    names = {m.name.lower(): m for m in HOST_MODES}
    if mode not in names:
        raise UserError(f"--mode {mode!r}: choose one of {', '.join(names)}")
    wanted = names[mode]
    if wanted == Mode.CODE and not sequence:
        raise UserError("give the SEQUENCE to show, or --mode no_fix|standby|off")
    try:
        seq = parse_sequence("".join(sequence or [])) if wanted == Mode.CODE else None
    except CodeError as exc:
        raise UserError(str(exc)) from exc
    link = _link(port)
    try:
        ack = link.show(Pattern(wanted, brightness, seq))
    except LedLinkError as exc:
        raise UserError(str(exc)) from exc
    finally:
        link.close()
    console.print(f"acked: controller shows [bold]{ack.state.name.lower()}[/]")


@app.command()
def sim() -> None:
    """Run the firmware in simavr behind a pseudo-terminal and print every pattern it shows (Ctrl-C stops)."""
    try:
        build = subprocess.run(["make", "-C", str(FIRMWARE), "all", "sim"], capture_output=True, text=True)
    except FileNotFoundError as exc:
        raise UserError("firmware build needs `make` (and gcc-avr, avr-libc, libsimavr-dev)") from exc
    if build.returncode != 0:
        last = " | ".join(build.stderr.strip().splitlines()[-3:])
        raise UserError(f"firmware build failed (needs gcc-avr, avr-libc, libsimavr-dev): {last}")
    proc = subprocess.Popen(
        [str(FIRMWARE / "build" / "ws2812_sim"), str(FIRMWARE / "build" / "lmuav_led.elf"), "--pty"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    try:
        for line in proc.stdout:  # type: ignore[union-attr]
            if line.startswith("pty "):
                path = line.split()[1]
                console.print(f"firmware running on [bold]{path}[/]: use it as --led-port / `lmuav led show {path} ...`")
            elif line.startswith("leds "):
                _, t, _, data, errors = line.split()
                raw = bytes.fromhex(data)
                text = Text(f"{float(t) / 1e6:9.3f} s  ")
                for i in range(0, len(raw), 3):
                    g, r, b = raw[i:i + 3]
                    text.append("●", style=f"rgb({min(255, r * 4)},{min(255, g * 4)},{min(255, b * 4)})" if r or g or b else "grey15")
                if errors != "0":
                    text.append(f"  {errors} WS2812 timing errors", style="bold red")
                console.print(text)
    except KeyboardInterrupt:
        pass
    finally:
        proc.terminate()
        proc.wait(timeout=5)
