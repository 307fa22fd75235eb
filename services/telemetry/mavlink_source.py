"""Flight controller over MAVLink (pymavlink): GPS_RAW_INT gives the antenna position, fix type (RTK fixed /
float included) and ellipsoidal height; ATTITUDE the heading, pitch and roll; GLOBAL_POSITION_INT the velocity.
"""

from __future__ import annotations

import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")  # alt_ellipsoid and h_acc are MAVLink 2 extension fields
from pymavlink import mavutil  # noqa: E402

from schemas.messages import FixQuality  # noqa: E402
from services.runtime.net import mavlink_url_problem  # noqa: E402
from services.telemetry.led_driver import port_problem  # noqa: E402
from services.telemetry.sources import PositionSample, Source, SourceError, register_source, split_baud  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # pymavlink was imported before MAVLINK20 was set
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("ardupilotmega")

FIX_TYPES = {
    0: FixQuality.none,  # no GPS
    1: FixQuality.none,  # no fix
    2: FixQuality.fix_2d,
    3: FixQuality.fix_3d,
    4: FixQuality.dgps,
    5: FixQuality.rtk_float,
    6: FixQuality.rtk_fixed,
    7: FixQuality.fix_3d,  # static
    8: FixQuality.dgps,  # PPP
}
STREAMS = {24: "GPS_RAW_INT", 30: "ATTITUDE", 33: "GLOBAL_POSITION_INT"}
STREAM_HZ = 10.0
ATTITUDE_MAX_AGE_S = 0.5


@register_source("mavlink")
class MavlinkSource(Source):
    def __init__(self, spec: str, arg: str, geoid_separation_m: float | None = None, **_: object) -> None:
        super().__init__(spec)
        device, baud = split_baud(arg, 57600)
        problem = mavlink_url_problem(device)
        if problem:
            raise SourceError(f"{spec}: {problem}")
        self.geoid_separation_m = geoid_separation_m
        try:
            self.conn = mavutil.mavlink_connection(
                device, baud=baud, source_system=250, source_component=mavutil.mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                autoreconnect=True,
            )
        except Exception as exc:  # pymavlink raises OSError, SerialException, ValueError... with the cause
            raise SourceError(f"{spec}: cannot open MAVLink connection: {port_problem(exc)}") from exc
        self._attitude: tuple[float, float, float, float] | None = None  # yaw, pitch, roll, monotonic time
        self._speed: float | None = None
        self._streams_requested = False
        self._next_heartbeat = 0.0

    def poll(self) -> list[PositionSample]:
        self._heartbeat()
        out = []
        for _ in range(200):  # bounded: a flood must not starve the publisher
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception as exc:  # a vanished serial device or socket error
                self.fault("read_errors", f"MAVLink read failed: {exc}")
                break
            if msg is None:
                break
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.fault("bad_data", "undecodable MAVLink bytes")
            elif kind == "HEARTBEAT" and not self._streams_requested and msg.get_srcSystem() != 250:
                self._request_streams(msg.get_srcSystem(), msg.get_srcComponent())
            elif kind == "ATTITUDE":
                self._attitude = (
                    math.degrees(msg.yaw) % 360.0, math.degrees(msg.pitch), math.degrees(msg.roll), time.monotonic()
                )
            elif kind == "GLOBAL_POSITION_INT":
                self._speed = math.sqrt(msg.vx**2 + msg.vy**2 + msg.vz**2) / 100.0
            elif kind == "GPS_RAW_INT":
                out.append(self._sample(msg))
        return out

    def _sample(self, msg) -> PositionSample:
        fix = FIX_TYPES.get(msg.fix_type, FixQuality.none)
        t = msg.time_usec / 1e6 if msg.time_usec > 1e15 else time.time()
        lon = lat = h = None
        if fix != FixQuality.none:
            self.forget("no_fix")
            lon, lat = msg.lon / 1e7, msg.lat / 1e7
            alt_ellipsoid = getattr(msg, "alt_ellipsoid", 0)
            if alt_ellipsoid:
                h = alt_ellipsoid / 1000.0
            elif self.geoid_separation_m is not None:
                h = msg.alt / 1000.0 + self.geoid_separation_m
            else:
                self.fault(
                    "no_ellipsoid_height",
                    "GPS_RAW_INT has no alt_ellipsoid (MAVLink 1 or old firmware); the code needs ellipsoidal "
                    "height, so no code is shown. Give --geoid-separation-m to use MSL + separation",
                )
                lon = lat = None
        else:
            self.note_once("no_fix", f"GPS_RAW_INT fix_type {msg.fix_type} (no fix): LEDs show NO FIX")
        attitude = self._attitude
        if attitude is not None and time.monotonic() - attitude[3] > ATTITUDE_MAX_AGE_S:
            attitude = None
        h_acc = getattr(msg, "h_acc", 0)
        v_acc = getattr(msg, "v_acc", 0)
        return PositionSample(
            t=t, lon=lon, lat=lat, h=h, fix=fix, source=self.spec,
            yaw=attitude[0] if attitude else None,
            pitch=attitude[1] if attitude else None,
            roll=attitude[2] if attitude else None,
            h_acc_m=h_acc / 1000.0 if h_acc else None,
            v_acc_m=v_acc / 1000.0 if v_acc else None,
            speed_mps=self._speed if self._speed is not None else (msg.vel / 100.0 if msg.vel != 65535 else None),
            satellites=msg.satellites_visible if msg.satellites_visible != 255 else None,
        )

    def _heartbeat(self) -> None:
        """Announce ourselves once a second, so a flight controller reached by udpout/tcp streams to us."""
        now = time.monotonic()
        if now < self._next_heartbeat:
            return
        self._next_heartbeat = now + 1.0
        try:
            self.conn.mav.heartbeat_send(
                mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
            )
        except Exception as exc:
            self.fault("write_errors", f"MAVLink heartbeat not sent: {exc}")

    def _request_streams(self, system: int, component: int) -> None:
        """Ask for the three messages at STREAM_HZ (MAV_CMD_SET_MESSAGE_INTERVAL)."""
        self._streams_requested = True
        for msg_id in STREAMS:
            try:
                self.conn.mav.command_long_send(
                    system, component, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                    msg_id, 1e6 / STREAM_HZ, 0, 0, 0, 0, 0,
                )
            except Exception as exc:
                self.fault("write_errors", f"MAVLink stream request not sent: {exc}")

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # already gone
            self.counters["mavlink_close_errors"] += 1
