"""Emulators of the URScript programs clients upload to the simulated controller.

A real controller interprets URScript; the simulator recognises a program by its first lines
and runs a Python emulator of it, one step per controller tick:

* ``# lifd_servo v1`` (first non-blank line) -> `LifdServo`, our servo program (docs/rtde.md §8);
* ``def rtde_control():`` -> `UrRtdeControl`, the register handshake of ur_rtde's script
  (docs/rtde.md §7A: enough for servoJ, servoL, servoStop, moveJ, stopScript);
* anything else -> `OneTick`: logged, ``runtime_state`` 2 for one tick, then 1.

The lifd_servo protocol (register base ``b``, default 24)
----------------------------------------------------------
Inputs, written every tick by the client:

* ``input_int_register_b``: sequence number (+1 per tick; the watchdog variable);
* ``input_int_register_b+1``: mode, 0 hold, 1 servoj, 2 stop;
* ``input_double_register_b..b+5``: target q [rad]; ``b+6`` t [s] (<= 0: one tick);
  ``b+7`` lookahead [s]; ``b+8`` gain; ``b+9`` stop deceleration [rad/s²].

Outputs:

* ``output_int_register_b``: state, 0 not running, 1 ready, 2 servoing, 3 stopping, or an
  error: -1 step too fast (``max |Δq| / t`` above ``max_speed``; target ignored), -2 target
  not finite (ignored), -3 unknown mode;
* ``output_int_register_b+1``: the last sequence number consumed (echo);
* ``output_double_register_b``: controller time of that consumption [s].

A command takes effect only with a new sequence number. The first line may carry options,
``# lifd_servo v1 base=24 max_speed=20``; the watchdog is read from the script's
``rtde_set_watchdog("input_int_register_<b>", f_min, "stop"|"pause"|"ignore")`` call: when the
sequence number has not changed for more than ``1 / f_min`` seconds the action is taken
("stop" ends the program and brakes the arm).
"""

from __future__ import annotations

import math
import re

from lifd.sim.controller import Controller, Program
from lifd.sim.robot import SERVO_GAIN_RANGE, SERVO_LOOKAHEAD_RANGE


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


# --- anything else --------------------------------------------------------------------------------


class OneTick:
    """A program the simulator does not emulate: PLAYING for one tick, then stopped."""

    def __init__(self) -> None:
        self._ticks = 0

    def start(self, ctl: Controller) -> None:
        """Nothing to set up."""

    def tick(self, ctl: Controller) -> bool:
        """Alive on its first tick only."""
        self._ticks += 1
        return self._ticks < 2

    def halt(self, ctl: Controller) -> None:
        """Nothing to clear."""


# --- ur_rtde's rtde_control script ---------------------------------------------------------------

UR_RTDE_READY = 1
UR_RTDE_DONE = 2
UR_RTDE_BUSY = 0
SERVOJ, SERVOL, MOVEJ, SERVO_STOP, STOP_SCRIPT = 11, 24, 1, 16, 255
REALTIME_COMMANDS = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58})
"""ur_rtde 1.6.5 commands the script applies without the done handshake (servoJ, servoL, ...)."""


class UrRtdeControl:
    """ur_rtde's control script, as seen through its registers.

    Command register ``input_int_register_<off>``; state in ``output_int_register_<off>``:
    1 ready, 2 done, 0 busy. Realtime commands (servoJ 11, servoL 24, ...) are applied while
    the state stays 1; others run (moveJ 1, servoStop 16; the rest are acknowledged without
    effect), then report 2 until the client clears the command to 0; 255 ends the script.

    Args:
        offset: register offset (0, or 24 with ur_rtde's upper-range flag).
    """

    def __init__(self, offset: int = 0) -> None:
        self.offset = offset
        self.state = UR_RTDE_READY
        self._last_servo: tuple[float, ...] | None = None
        self._warned: set[int] = set()

    @classmethod
    def from_script(cls, text: str) -> UrRtdeControl:
        """Read the register offset ur_rtde injected into its script (0 when absent)."""
        m = re.search(r"reg_offset_int\s*=\s*(?:#[^\n]*\n\s*)?(\d+)", text)
        return cls(int(m.group(1)) if m else 0)

    def start(self, ctl: Controller) -> None:
        """Report ready."""
        self.state = UR_RTDE_READY
        ctl.out_int[self.offset] = UR_RTDE_READY

    def halt(self, ctl: Controller) -> None:
        """Clear the state register."""
        ctl.out_int[self.offset] = 0

    def tick(self, ctl: Controller) -> bool:
        """Follow the command register."""
        off = self.offset
        cmd = ctl.inputs.in_int[off]
        if cmd == STOP_SCRIPT:
            return False
        if self.state == UR_RTDE_DONE:
            if cmd == 0:
                self.state = UR_RTDE_READY
        elif self.state == UR_RTDE_BUSY:
            if not ctl.motion.busy:
                self.state = UR_RTDE_DONE
        elif cmd == 0:
            self._last_servo = None
        elif cmd in (SERVOJ, SERVOL):
            if not self._servo(ctl, cmd):
                return False
        elif cmd in REALTIME_COMMANDS:
            self._warn(ctl, cmd, "realtime command not emulated")
        else:
            self._last_servo = None
            self.state = self._run_once(ctl, cmd)
        ctl.out_int[off] = self.state
        return True

    def _servo(self, ctl: Controller, cmd: int) -> bool:
        d = ctl.inputs.in_double
        off = self.offset
        values = (float(cmd), *d[off : off + 6], d[off + 8], d[off + 9], d[off + 10])
        if values == self._last_servo:
            return True
        self._last_servo = values
        target = list(values[1:7])
        if not all(math.isfinite(v) for v in values):
            self._warn(ctl, -cmd, "servo target not finite: ignored")
            return True
        if cmd == SERVOL:
            q = ctl.kinematics.inverse(target, ctl.motion.filter.target)
            if q is None:
                ctl.message(f"servoL: no inverse kinematics solution for {target}")
                return False
            target = q
        t = values[7] if values[7] > 0 else ctl.tick_dt
        ctl.motion.servo(target, t, values[8], values[9])
        return True

    def _run_once(self, ctl: Controller, cmd: int) -> int:
        d = ctl.inputs.in_double
        off = self.offset
        if cmd == MOVEJ:
            q = list(d[off : off + 6])
            ctl.motion.move(q, d[off + 6], d[off + 7])
            asynchronous = ctl.inputs.in_int[off + 1] == 1
            return UR_RTDE_DONE if asynchronous else UR_RTDE_BUSY
        if cmd == SERVO_STOP:
            ctl.motion.stop(d[off] if d[off] > 0 else 10.0)
            return UR_RTDE_BUSY
        self._warn(ctl, cmd, "command acknowledged without effect")
        return UR_RTDE_DONE

    def _warn(self, ctl: Controller, cmd: int, text: str) -> None:
        if cmd not in self._warned:
            self._warned.add(cmd)
            ctl.message(f"rtde_control: command {abs(cmd)}: {text}")


# --- our lifd_servo program -----------------------------------------------------------------------

LIFD_HEADER = "# lifd_servo v1"
LIFD_READY, LIFD_SERVOING, LIFD_STOPPING = 1, 2, 3
LIFD_ERR_STEP, LIFD_ERR_NONFINITE, LIFD_ERR_MODE = -1, -2, -3


class LifdServo:
    """Our servo program (module docstring): registers ``base..``, sequence echo, watchdog.

    Args:
        base: first register of the protocol.
        max_speed: largest accepted ``max |Δq| / t`` [rad/s].
        watchdog_hz: f_min of the watchdog; None disables it.
        watchdog_action: ``"stop"``, ``"pause"`` or ``"ignore"``.
    """

    def __init__(
        self,
        base: int = 24,
        max_speed: float = 20.0,
        watchdog_hz: float | None = None,
        watchdog_action: str = "stop",
    ) -> None:
        if not 0 <= base <= 38:
            raise ValueError(f"register base {base} leaves no room for 10 registers")
        self.base = base
        self.max_speed = max_speed
        self.watchdog_hz = watchdog_hz
        self.watchdog_action = watchdog_action
        self.state = LIFD_READY
        self.last_seq: int | None = None
        self._last_change = 0.0
        self.watchdog_fired = False

    @classmethod
    def from_script(cls, text: str) -> LifdServo:
        """Options from the header line and the ``rtde_set_watchdog`` call."""
        first = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
        opts = dict(re.findall(r"(\w+)=([-+0-9.eE]+)", first[len(LIFD_HEADER) :]))
        base = int(opts.get("base", 24))
        m = re.search(
            r'rtde_set_watchdog\(\s*"input_int_register_(\d+)"\s*,\s*([-+0-9.eE]+)\s*,'
            r'\s*"(\w+)"\s*\)',
            text,
        )
        hz = float(m.group(2)) if m and int(m.group(1)) == base else None
        action = m.group(3).lower() if m else "stop"
        return cls(base, float(opts.get("max_speed", 20.0)), hz, action)

    def start(self, ctl: Controller) -> None:
        """Report ready; the watchdog counts from now."""
        self.state = LIFD_READY
        self.last_seq = None
        self._last_change = ctl.now
        ctl.out_int[self.base] = LIFD_READY

    def halt(self, ctl: Controller) -> None:
        """State 0: not running."""
        ctl.out_int[self.base] = 0

    def tick(self, ctl: Controller) -> bool:
        """Consume a new sequence number's command; run the watchdog."""
        b, now = self.base, ctl.now
        ins = ctl.inputs
        seq = ins.in_int[b]
        fresh = seq != self.last_seq
        if fresh:
            self.last_seq = seq
            self._last_change = now
            ctl.out_int[b + 1] = seq
            ctl.out_double[b] = now
        elif self._watchdog_expired(now):
            self.watchdog_fired = True
            ctl.message(
                f"RTDE watchdog: input_int_register_{b} not updated for "
                f"{now - self._last_change:.3f} s: {self.watchdog_action}"
            )
            if self.watchdog_action == "stop":
                return False
            ctl.pause_program()
            return True
        if fresh:
            self._command(ctl, ins.in_int[b + 1], ins.in_double[b : b + 10])
        if self.state == LIFD_STOPPING and not ctl.motion.busy:
            self.state = LIFD_READY
        ctl.out_int[b] = self.state
        return True

    def _watchdog_expired(self, now: float) -> bool:
        if not self.watchdog_hz or self.watchdog_fired or self.watchdog_action == "ignore":
            return False
        return now - self._last_change > 1.0 / self.watchdog_hz + 1e-9

    def _command(self, ctl: Controller, mode: int, d: list[float]) -> None:
        if mode == 0:
            if self.state != LIFD_STOPPING:
                self.state = LIFD_READY
        elif mode == 1:
            q, t, la, gain = d[0:6], d[6], d[7], d[8]
            if not all(math.isfinite(v) for v in (*q, t, la, gain)):
                self.state = LIFD_ERR_NONFINITE
                return
            t = t if t > 0 else ctl.tick_dt
            last = ctl.motion.filter.target
            step = max(abs(a - b) for a, b in zip(q, last, strict=True)) / t
            if step > self.max_speed:
                self.state = LIFD_ERR_STEP
                return
            la = _clamp(la, *SERVO_LOOKAHEAD_RANGE)
            gain = _clamp(gain, *SERVO_GAIN_RANGE)
            ctl.motion.servo(q, t, la, gain)
            self.state = LIFD_SERVOING
        elif mode == 2:
            decel = d[9] if math.isfinite(d[9]) and d[9] > 0 else 4.0
            ctl.motion.stop(decel)
            self.state = LIFD_STOPPING
        else:
            self.state = LIFD_ERR_MODE


# --- script ingest ----------------------------------------------------------------------------

SCRIPT_IDLE_S = 1.0
"""Idle time after which an unterminated program on a script port is taken as complete [s]."""
_BLOCK_OPEN = re.compile(r"^\s*(def|sec|thread)\s+\w+\s*\(.*\)\s*:\s*$|^\s*(if|while|for)\b.*:\s*$")
_BLOCK_END = re.compile(r"^\s*end\b")


def _strip_comment(line: str) -> str:
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return line[:i]
    return line


class ScriptAssembler:
    """Cuts a script-port byte stream into programs.

    A program is a top-level ``def``/``sec`` block through its matching ``end`` (nested
    ``if``/``while``/``for``/``thread`` blocks counted), with any comment lines before it; a
    top-level line outside any block is a one-line program of its own.
    """

    def __init__(self) -> None:
        self._buf = ""
        self._lines: list[str] = []
        self._depth = 0

    @property
    def partial(self) -> bool:
        """True while a block is open or text is buffered."""
        return self._depth > 0 or bool(self._buf.strip()) or bool(self._lines)

    def feed(self, text: str) -> list[str]:
        """Add text; return the programs it completed."""
        self._buf += text
        out: list[str] = []
        while "\n" in self._buf:
            line, self._buf = self._buf.split("\n", 1)
            code = _strip_comment(line).strip()
            self._lines.append(line)
            if not code:
                continue
            if _BLOCK_OPEN.match(code):
                self._depth += 1
            elif _BLOCK_END.match(code):
                self._depth = max(self._depth - 1, 0)
                if self._depth == 0:
                    out.append(self._take())
            elif self._depth == 0:
                out.append(self._take())
        return out

    def flush(self) -> str | None:
        """Whatever is buffered as a program (an unterminated block), or None."""
        if self._buf:
            self._lines.append(self._buf)
            self._buf = ""
        text = self._take()
        self._depth = 0
        return text if text.strip() else None

    def _take(self) -> str:
        text = "\n".join(self._lines) + "\n"
        self._lines = []
        return text


# --- recognition ---------------------------------------------------------------------------------


def program_for_script(text: str) -> tuple[Program, str]:
    """The emulator for an uploaded script and the program's name.

    Recognition is by the first lines only (ur_rtde's script is not valid URScript until its
    injections are resolved, so nothing is parsed strictly).
    """
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    m = re.search(r"^\s*def\s+(\w+)\s*\(\s*\)\s*:", text, re.MULTILINE)
    name = m.group(1) if m else "script"
    if first.startswith(LIFD_HEADER):
        return LifdServo.from_script(text), name
    if name == "rtde_control":
        return UrRtdeControl.from_script(text), name
    return OneTick(), name
