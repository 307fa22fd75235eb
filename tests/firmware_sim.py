"""Build the LED firmware with make and run it under the simavr harness (firmware/sim/ws2812_sim.c)."""

from __future__ import annotations

import functools
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
ELF = FIRMWARE / "build" / "lmuav_led.elf"
SIM = FIRMWARE / "build" / "ws2812_sim"


@functools.cache
def build() -> str:
    """`make check` in firmware/ (AVR build + size check, host protocol test, simavr harness); its output."""
    proc = subprocess.run(["make", "-C", str(FIRMWARE), "check"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, f"firmware make failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


@dataclass
class LedFrame:
    t_us: float
    grb: list[tuple[int, int, int]]
    timing_errors: int


@dataclass
class SimOutput:
    leds: list[LedFrame] = field(default_factory=list)
    tx: bytes = b""
    end_us: float = 0.0
    wdtcsr: int = 0
    """The watchdog control register at the end of the run."""


def chain_states(frames: list[LedFrame], n_leds: int = 19) -> list[list[tuple[int, int, int]]]:
    """What the WS2812 chain shows after each latch: a transmission cut short (the MCU reset mid-frame) updates
    only the LEDs it reached; the others keep their colours."""
    shown = [(0, 0, 0)] * n_leds
    states = []
    for frame in frames:
        shown = list(frame.grb[:n_leds]) + shown[len(frame.grb):]
        states.append(shown)
    return states


def parse_led_line(line: str) -> LedFrame:
    _, t, n, data, errors = line.split()
    raw = bytes.fromhex(data)
    assert len(raw) == int(n)
    return LedFrame(float(t), [tuple(raw[i:i + 3]) for i in range(0, len(raw), 3)], int(errors))  # type: ignore[misc]


def run_script(steps: list[tuple[str, bytes | float]]) -> SimOutput:
    """Run the firmware in simulated time: ("send", bytes) queues UART input, ("run", ms) advances."""
    build()
    lines = []
    for kind, arg in steps:
        lines.append(f"send {arg.hex()}" if kind == "send" else f"run {arg}")  # type: ignore[union-attr]
    lines.append("quit")
    proc = subprocess.run(
        [str(SIM), str(ELF)], input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    out = SimOutput()
    for line in proc.stdout.splitlines():
        if line.startswith("leds "):
            out.leds.append(parse_led_line(line))
        elif line.startswith("tx "):
            out.tx += bytes.fromhex(line.split()[2])
        elif line.startswith("ok "):
            _, t, wdtcsr = line.split()
            out.end_us, out.wdtcsr = float(t), int(wdtcsr, 16)
    return out


class PtyFirmware:
    """The firmware in real time behind a pseudo-terminal (``ws2812_sim --pty``): what a serial port sees.

    ``leds`` collects every pattern the WS2812 chain received; ``stop()`` is the cable being pulled.
    """

    def __init__(self) -> None:
        import threading

        build()
        self.proc = subprocess.Popen(
            [str(SIM), str(ELF), "--pty"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        line = "start"
        while line and not line.startswith("pty "):  # simavr's loader prints a line before
            line = self.proc.stdout.readline()  # type: ignore[union-attr]
        assert line.startswith("pty "), "ws2812_sim --pty did not report its pty"
        self.path = line.split()[1]
        self.leds: list[LedFrame] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            if line.startswith("leds "):
                self.leds.append(parse_led_line(line))

    def reset(self) -> None:
        """Reset the MCU, as the DTR line does when a host opens an Arduino's port."""
        self.proc.stdin.write("reset\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # type: ignore[union-attr]
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=2)
