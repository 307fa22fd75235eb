"""`lmuav code`: encode a position into the LED sequence, or decode a sequence with a prior (the paper's Table 4)."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from lmuav.errors import UserError
from schemas.optical_code import (
    COLOUR_NAMES,
    CodeConfig,
    CodeError,
    encode_details,
    group_sequence,
    half_cycle_tolerance_m,
    parse_sequence,
    recover_position,
    split_sequence,
)

app = typer.Typer(
    help="The LMUAV optical code: position <-> 19-LED colour sequence. "
    "Put `--` before a negative first coordinate (`lmuav code encode -- -70.1 40.2 30`).",
    no_args_is_help=True,
)
console = Console()

_STYLE = {"0": "bold white", "1": "bold red", "2": "bold green", "3": "bold blue"}

Digits = Annotated[str, typer.Option(help="Digits of lon,lat,h (the paper: 5,6,7)")]
Json = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of tables")]


def _config(digits: str) -> CodeConfig:
    try:
        parts = tuple(int(p) for p in digits.split(","))
    except ValueError as exc:
        raise UserError(f"--digits {digits!r}: expected three integers like 5,6,7") from exc
    if len(parts) != 3:
        raise UserError(f"--digits {digits!r}: expected three integers like 5,6,7")
    try:
        return CodeConfig(digits=parts)  # type: ignore[arg-type]
    except CodeError as exc:
        raise UserError(f"--digits: {exc}") from exc


def _coloured(sequence: str, config: CodeConfig) -> Text:
    text = Text()
    for i, group in enumerate(split_sequence(sequence, config)):
        if i:
            text.append(" ")
        for c in group:
            text.append(c, style=_STYLE[c])
    return text


def _colour_row(sequence: str) -> Text:
    text = Text()
    for i, c in enumerate(sequence):
        text.append(("" if i == 0 else " ") + COLOUR_NAMES[int(c)][0].upper(), style=_STYLE[c])
    return text


@app.command()
def encode(
    lon: Annotated[float, typer.Argument(help="Longitude, degrees (WGS84)")],
    lat: Annotated[float, typer.Argument(help="Latitude, degrees (WGS84)")],
    h: Annotated[float, typer.Argument(help="Ellipsoidal height, metres")],
    digits: Digits = "5,6,7",
    as_json: Json = False,
) -> None:
    """The sequence the LEDs show for a position, with L, L' and q per component."""
    config = _config(digits)
    try:
        enc = encode_details(lon, lat, h, config)
    except CodeError as exc:
        raise UserError(str(exc)) from exc
    groups = split_sequence(enc.sequence, config)
    if as_json:
        print(json.dumps({
            "sequence": enc.sequence, "grouped": group_sequence(enc.sequence, config),
            "L": enc.integer, "L_low": enc.low, "q": enc.quotient, "groups": groups,
        }))
        return
    table = Table(title=f"Encoding of {lon}° {lat}° {h} m", show_header=True)
    table.add_column("")
    for name in ("λ (lon)", "ϕ (lat)", "h"):
        table.add_column(name, justify="right")
    table.add_row("L = round(value / resolution)", *map(str, enc.integer))
    table.add_row("N = 4^n", *(f"4^{n} = {m}" for n, m in zip(config.digits, config.moduli, strict=True)))
    table.add_row("L' = L mod N", *map(str, enc.low))
    table.add_row("q = floor(L / N)", *map(str, enc.quotient))
    table.add_row("S = Q(L', n)", *groups[1:])
    console.print(table)
    console.print(Text("Complete encoding sequence  ") + _coloured(enc.sequence, config))
    console.print(Text("Check digit p               ") + Text(groups[0], style=_STYLE[groups[0]]))
    console.print(Text("LED colours (index 0..18)   ") + _colour_row(enc.sequence))


@app.command()
def decode(
    sequence: Annotated[list[str], typer.Argument(help="19 digits, check digit first; spaces allowed")],
    prior: Annotated[
        tuple[float, float, float], typer.Option(help="Coarse position from the link: LON LAT H")
    ],
    digits: Digits = "5,6,7",
    as_json: Json = False,
) -> None:
    """Check a sequence and recover the full position from the prior, printed like the paper's Table 4."""
    config = _config(digits)
    try:
        seq = parse_sequence("".join(sequence), config)
        rec = recover_position(seq, *prior, config=config)
        tolerance = half_cycle_tolerance_m(prior[1], config)
    except CodeError as exc:
        raise UserError(str(exc)) from exc
    if as_json:
        print(json.dumps({
            "sequence": seq, "grouped": group_sequence(seq, config), "check_ok": rec.check_ok,
            "prior": list(prior), "L_low": rec.low, "q": rec.quotient, "L": rec.integer,
            "lon": rec.lon, "lat": rec.lat, "h": rec.h, "half_cycle_m": tolerance,
        }))
        return
    table = Table(title="Coordinate recovery", show_header=False)
    table.add_column("")
    table.add_column("")
    table.add_row("Complete encoding sequence", _coloured(seq, config))
    table.add_row("p_dec = p_obs", Text(str(rec.check_ok), style="bold green" if rec.check_ok else "bold red"))
    table.add_row("Prior position information", f"{prior[0]}° {prior[1]}° {prior[2]}m")
    for name, group in zip(("S_λ", "S_ϕ", "S_h"), rec.groups[1:], strict=True):
        table.add_row(name, group)
    for name, value in zip(("L'_λ", "L'_ϕ", "L'_h"), rec.low, strict=True):
        table.add_row(name, str(value))
    for name, value in zip(("q_λ", "q_ϕ", "q_h"), rec.quotient, strict=True):
        table.add_row(name, str(value))
    table.add_row("Recovered coordinates", f"{rec.lon}° {rec.lat}° {rec.h}m")
    table.add_row(
        "Prior must be within", f"±{tolerance[0]:.2f} m (lon)  ±{tolerance[1]:.2f} m (lat)  ±{tolerance[2]:.2f} m (h)"
    )
    console.print(table)
    if not rec.check_ok:
        console.print("[bold red]check digit mismatch:[/] the sequence was misread; do not use this position")
        raise typer.Exit(1)
