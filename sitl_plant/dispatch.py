"""What the plant does with each MAVLink message a vehicle receives (after framing and signature
checks): setpoints, commands, parameters, SET_MODE; everything else is counted and ignored."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sitl_plant.fleet import CommandIn
from sitl_plant.lockstep import TICK_MASK
from swarm.mavlink import codec, px4
from swarm.mavlink.conventions import CMD_DO_SET_MODE

__all__ = ["DispatchMixin"]

_SPEC_SETPOINT = codec.spec("SET_POSITION_TARGET_LOCAL_NED")
_SPEC_COMMAND_LONG = codec.spec("COMMAND_LONG")
_SPEC_COMMAND_INT = codec.spec("COMMAND_INT")
_SPEC_PARAM_READ = codec.spec("PARAM_REQUEST_READ")
_SPEC_PARAM_LIST = codec.spec("PARAM_REQUEST_LIST")
_SPEC_PARAM_SET = codec.spec("PARAM_SET")
_SPEC_SET_MODE = codec.spec("SET_MODE")
_IGNORED_IDS = frozenset((0, 2, 4, 111, 66, 69, 126))  # heartbeat, time, ping, timesync, streams, manual




class DispatchMixin:
    """Message handling of the Plant (its fleet, packers and counters; replies through RadioMixin)."""

    fleet: Any
    counters: Any
    refusals: dict[str, int]
    _lockstep: Any  # sitl_plant.lockstep.LockstepLoop in lockstep, else None
    _packers: list[codec.Packer]
    # RadioMixin's senders
    _send_to: Callable[[int, list[bytes], tuple[str, int]], None]
    _send_heartbeat_now: Callable[[int, int, tuple[str, int]], None]

    def _dispatch(self, i: int, fr: codec.Frame, addr: tuple[str, int], now: int) -> None:
        msgid = fr.msgid
        fleet = self.fleet
        sysid = i + 1
        if msgid == 84:
            f = _SPEC_SETPOINT.unpack(fr.payload)
            lockstep = self._lockstep
            if lockstep is not None:  # sitl_plant.lockstep: the setpoint delivers its tick
                lockstep.on_setpoint(i, f["time_boot_ms"])
                if f["type_mask"] == TICK_MASK:
                    self.counters.bump("lockstep_ticks")
                    return
            why = fleet.handle_setpoint(i, f, now)
            if not why:
                self.counters.bump("setpoints_accepted")
            elif why == "wrong_target":
                self.counters.bump("wrong_target")
            else:
                self.counters.bump("setpoints_refused")
                self.refusals[why] = self.refusals.get(why, 0) + 1
            return
        if msgid in (76, 75):
            is_int = msgid == 75
            f = (_SPEC_COMMAND_INT if is_int else _SPEC_COMMAND_LONG).unpack(fr.payload)
            if f["target_system"] not in (0, sysid) or f["target_component"] not in (0, 1):
                self.counters.bump("wrong_target")
                return
            if is_int:
                params = (f["param1"], f["param2"], f["param3"], f["param4"], float(f["x"]), float(f["y"]), f["z"])
            else:
                params = tuple(f[f"param{k}"] for k in range(1, 8))
            cmd = CommandIn(
                command=f["command"],
                params=params,  # type: ignore[arg-type]
                target_system=f["target_system"],
                target_component=f["target_component"],
                source_system=fr.sysid,
                source_component=fr.compid,
                is_int=is_int,
            )
            was = (bool(fleet.armed[i]), int(fleet.mode[i]), int(fleet.ap_mode[i]))
            result, reply = fleet.handle_command(i, cmd, now)
            self.counters.bump("commands")
            if result != 0:
                self.counters.bump("commands_refused")
            pk = self._packers[i]
            out = [
                pk.message(
                    "COMMAND_ACK",
                    now,
                    command=cmd.command,
                    result=result,
                    target_system=fr.sysid,
                    target_component=fr.compid,
                )
            ]
            out += [pk.message(name, now, **values) for name, values in reply.messages]
            self._send_to(i, out, addr)
            if (bool(fleet.armed[i]), int(fleet.mode[i]), int(fleet.ap_mode[i])) != was:
                self._send_heartbeat_now(i, now, addr)
            return
        if msgid == 20:
            f = _SPEC_PARAM_READ.unpack(fr.payload)
            if f["target_system"] != sysid:
                self.counters.bump("wrong_target")
                return
            if f["param_index"] >= 0:
                msg = fleet.param_by_index(i, f["param_index"])
            else:
                msg = fleet.param_value(i, f["param_id"])
            if msg is None:
                self.counters.bump("unknown_param")
                return
            self._send_to(i, [self._packers[i].message(msg[0], now, **msg[1])], addr)
            return
        if msgid == 21:
            f = _SPEC_PARAM_LIST.unpack(fr.payload)
            if f["target_system"] not in (0, sysid):
                self.counters.bump("wrong_target")
                return
            pk = self._packers[i]
            out = []
            for name in fleet.params_table[i]:
                msg = fleet.param_value(i, name)
                if msg is not None:
                    out.append(pk.message(msg[0], now, **msg[1]))
            self._send_to(i, out, addr)
            return
        if msgid == 23:
            f = _SPEC_PARAM_SET.unpack(fr.payload)
            if f["target_system"] != sysid:
                self.counters.bump("wrong_target")
                return
            msg = fleet.param_set(i, f["param_id"], f["param_value"])
            if msg is None:
                self.counters.bump("unknown_param")
                return
            self._send_to(i, [self._packers[i].message(msg[0], now, **msg[1])], addr)
            return
        if msgid == 11:
            f = _SPEC_SET_MODE.unpack(fr.payload)
            if f["target_system"] != sysid:
                self.counters.bump("wrong_target")
                return
            custom = f["custom_mode"]
            was = (int(fleet.mode[i]), int(fleet.ap_mode[i]))
            # DO_SET_MODE's params: ArduPilot takes the mode number, PX4 its (main, sub) pair.
            mode_params = (float(custom), 0.0) if fleet.ardupilot[i] else px4.main_sub(custom)
            result, _ = fleet.handle_command(
                i,
                CommandIn(
                    command=CMD_DO_SET_MODE,
                    params=(float(f["base_mode"]), float(mode_params[0]), float(mode_params[1]), 0.0, 0.0, 0.0, 0.0),
                    target_system=sysid,
                    target_component=1,
                    source_system=fr.sysid,
                    source_component=fr.compid,
                ),
                now,
            )
            self.counters.bump("commands")
            if result != 0:
                self.counters.bump("commands_refused")
            if (int(fleet.mode[i]), int(fleet.ap_mode[i])) != was:
                self._send_heartbeat_now(i, now, addr)
            return
        if msgid in _IGNORED_IDS:
            return
        self.counters.bump("ignored_messages")
