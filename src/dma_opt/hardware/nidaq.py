r"""The NI-DAQmx backend: one digital output line per motor unit, mapped by a wiring file.

Wiring file (TOML)::

    device = "Dev1"              # for the hardware watchdog (optional)
    watchdog_timeout = 0.1       # s: the DAQ's watchdog drives every line low (optional)

    [[line]]                     # one table per motor unit, every motor unit exactly once
    chain = "A"                  # "A" or "B"
    unit = 0
    motor_unit = 0
    line = "Dev1/port0/line0"

    [position]                   # optional: an analogue position sensor, for the closed loop
    channel = "Dev1/ai0"
    metres_per_volt = 0.01
    offset = 0.080               # m at 0 V

:func:`parse_wiring` refuses unknown keys, a line used twice, a motor unit mapped twice or left
unmapped, and a motor unit the actuator does not have, naming the file and the entry.

:class:`NidaqBackend` writes on demand (closed loop: one ``Task.write`` of all lines per step)
and plays open-loop schedules hardware-timed (:meth:`NidaqBackend.play_buffered`: the sample
clock at ``1 / control_period``, one sample per step and a final all-off sample, written before
the task starts).  With ``watchdog_timeout`` a DAQmx watchdog task drives every line low if the
host stops resetting it (:meth:`NidaqBackend.heartbeat`).  A DAQ without a watchdog holds its
lines when the host dies: use a device with one, or an external hardware watchdog.
"""

from __future__ import annotations

import contextlib
import math
import time
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dma_opt.errors import require
from dma_opt.hardware.backends import Ack, DeviceInfo, actuator_shape, check_masks, healthy_mask
from dma_opt.hardware.errors import EmergencyStopLatched, LinkError, WiringError
from dma_opt.model.chain import Chain

__all__ = ["NidaqBackend", "PositionChannel", "Wiring", "parse_wiring"]

_TOP = {"device", "watchdog_timeout", "line", "position"}
_LINE = {"chain", "unit", "motor_unit", "line"}
_POS = {"channel", "metres_per_volt", "offset"}


@dataclass(frozen=True)
class PositionChannel:
    """An analogue position sensor: ``x = offset + metres_per_volt * V``.

    Attributes
    ----------
    channel : str
        DAQmx physical channel (``Dev1/ai0``).
    metres_per_volt : float
        Scale in m/V.
    offset : float
        Position at 0 V in m.
    """

    channel: str
    metres_per_volt: float
    offset: float


@dataclass(frozen=True)
class Wiring:
    """A validated wiring: ``lines[b]`` drives bit ``b`` of the (C, P, N) state (row-major).

    Attributes
    ----------
    lines : tuple of (int, int, int, str)
        ``(chain, unit, motor_unit, physical line)`` for every motor unit, in bit order.
    device : str or None
        Device name for the watchdog.
    watchdog_timeout : float or None
        Hardware watchdog in s.
    position : PositionChannel or None
        The position sensor.
    source : str
        The file it came from.
    """

    lines: tuple[tuple[int, int, int, str], ...]
    device: str | None
    watchdog_timeout: float | None
    position: PositionChannel | None
    source: str = "<wiring>"


def parse_wiring(text: str, chains: Chain | Sequence[Chain], source: str = "<wiring>") -> Wiring:
    """Parse and check a wiring file against the actuator.

    Parameters
    ----------
    text : str
        The TOML text.
    chains : Chain or sequence of Chain
        The actuator: every motor unit it has must be mapped exactly once.
    source : str
        The file name, for messages.

    Returns
    -------
    Wiring

    Raises
    ------
    WiringError
        Malformed, unknown key, a line or motor unit used twice, a motor unit unmapped or
        not in the actuator.
    """
    chs = (chains,) if isinstance(chains, Chain) else tuple(chains)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise WiringError(f"{source}: not valid TOML: {exc}") from None
    for k in data:
        if k not in _TOP:
            raise WiringError(f"{source}: unknown key '{k}'; known keys: {', '.join(sorted(_TOP))}")
    rows = data.get("line", [])
    if not isinstance(rows, list) or not rows:
        raise WiringError(f"{source}: needs [[line]] tables, one per motor unit")
    by_mu: dict[tuple[int, int, int], str] = {}
    by_line: dict[str, tuple[int, int, int]] = {}
    for n, r in enumerate(rows):
        where = f"{source}: [[line]] {n + 1}"
        if not isinstance(r, dict):
            raise WiringError(f"{where} must be a table")
        for k in r:
            if k not in _LINE:
                raise WiringError(f"{where}: unknown key '{k}'; known keys: "
                                  f"{', '.join(sorted(_LINE))}")
        missing = _LINE - set(r)
        if missing:
            raise WiringError(f"{where}: missing {', '.join(sorted(missing))}")
        cname, i, j, line = r["chain"], r["unit"], r["motor_unit"], r["line"]
        if cname not in ("A", "B")[: len(chs)]:
            raise WiringError(f"{where}: chain must be {' or '.join(repr(c) for c in 'AB'[:len(chs)])}"
                              f" but is {cname!r}")
        c = "AB".index(cname)
        if not (isinstance(i, int) and 0 <= i < chs[c].n_units):
            raise WiringError(f"{where}: unit = {i!r} but chain {cname} has units 0.."
                              f"{chs[c].n_units - 1}")
        if not (isinstance(j, int) and 0 <= j < chs[c].units[i].n_motor_units):
            raise WiringError(f"{where}: motor_unit = {j!r} but unit {i} has motor units 0.."
                              f"{chs[c].units[i].n_motor_units - 1}")
        if not isinstance(line, str) or "/" not in line:
            raise WiringError(f"{where}: line must be a DAQmx line such as 'Dev1/port0/line0' "
                              f"but is {line!r}")
        key = (c, i, j)
        if key in by_mu:
            raise WiringError(f"{where}: chain {cname} unit {i} motor unit {j} is already mapped "
                              f"to {by_mu[key]!r}")
        if line in by_line:
            c2, i2, j2 = by_line[line]
            raise WiringError(f"{where}: line {line!r} already drives chain {'AB'[c2]} unit {i2} "
                              f"motor unit {j2}; two motor units cannot share a line")
        by_mu[key] = line
        by_line[line] = key
    for c, ch in enumerate(chs):
        for i, u in enumerate(ch.units):
            for j in range(u.n_motor_units):
                if (c, i, j) not in by_mu:
                    raise WiringError(f"{source}: chain {'AB'[c]} unit {i} motor unit {j} is not "
                                      "mapped to a line (every motor unit needs one, failed ones "
                                      "too, so that they are held off)")
    _, P, N = actuator_shape(chs)
    order = sorted(by_mu, key=lambda k: (k[0] * P + k[1]) * N + k[2])
    pos = None
    if "position" in data:
        p = data["position"]
        if not isinstance(p, dict):
            raise WiringError(f"{source}: [position] must be a table")
        for k in p:
            if k not in _POS:
                raise WiringError(f"{source}: unknown key 'position.{k}'; known keys: "
                                  f"{', '.join(sorted(_POS))}")
        try:
            pos = PositionChannel(str(p["channel"]), float(p["metres_per_volt"]),
                                  float(p.get("offset", 0.0)))
        except KeyError as exc:
            raise WiringError(f"{source}: [position] needs {exc}") from None
    wd = data.get("watchdog_timeout")
    if wd is not None and not (isinstance(wd, (int, float)) and math.isfinite(wd) and wd > 0):
        raise WiringError(f"{source}: watchdog_timeout must be > 0 (s) but is {wd!r}")
    dev = data.get("device")
    if wd is not None and not dev:
        raise WiringError(f"{source}: watchdog_timeout needs device = \"Dev1\" (the device name)")
    return Wiring(tuple((k[0], k[1], k[2], by_mu[k]) for k in order), dev,
                  None if wd is None else float(wd), pos, source)


class NidaqBackend:
    """Digital output lines of an NI DAQ (nidaqmx), one per motor unit (module docstring).

    Parameters
    ----------
    wiring : Wiring
        From :func:`parse_wiring`.
    chains : Chain or sequence of Chain
        The actuator.
    """

    def __init__(self, wiring: Wiring, chains: Chain | Sequence[Chain]) -> None:
        self.wiring = wiring
        self.chains = (chains,) if isinstance(chains, Chain) else tuple(chains)
        self.shape = actuator_shape(self.chains)
        self.name = f"nidaq:{wiring.source}"
        self._bits = [(c * self.shape[1] + i) * self.shape[2] + j for c, i, j, _ in wiring.lines]
        self._healthy = healthy_mask(self.chains, self.shape)
        self._do: Any = None
        self._ai: Any = None
        self._wd: Any = None
        self._t0 = time.perf_counter()
        self.estop_latched = False

    def _lib(self) -> Any:
        return require("nidaqmx", "hardware", "the nidaq backend")

    def open(self) -> DeviceInfo:
        """Create the output task (every line low), the position and the watchdog tasks.

        Raises
        ------
        LinkError
            DAQmx refuses a line or channel (missing device, line in use).
        """
        nidaqmx = self._lib()
        from nidaqmx.constants import LineGrouping

        try:
            self._do = nidaqmx.Task()
            for _, _, _, line in self.wiring.lines:
                self._do.do_channels.add_do_chan(line, line_grouping=LineGrouping.CHAN_PER_LINE)
            self._do.write([False] * len(self.wiring.lines), auto_start=True)
            if self.wiring.position is not None:
                self._ai = nidaqmx.Task()
                self._ai.ai_channels.add_ai_voltage_chan(self.wiring.position.channel)
            if self.wiring.watchdog_timeout is not None:
                from nidaqmx.constants import Level
                from nidaqmx.system.watchdog import DOExpirationState, WatchdogTask

                self._wd = WatchdogTask(self.wiring.device, timeout=self.wiring.watchdog_timeout)
                self._wd.cfg_watchdog_do_expir_states(
                    [DOExpirationState(physical_channel=line, expiration_state=Level.LOW)
                     for *_, line in self.wiring.lines])
                self._wd.start()
        except Exception as exc:  # noqa: BLE001 - DaqError and friends
            self.close()
            raise LinkError(f"{self.name}: DAQmx refused the wiring: {exc}") from None
        self._t0 = time.perf_counter()
        return DeviceInfo(self.name, self.shape, self.wiring.watchdog_timeout,
                          ~self._healthy & False)

    def _data(self, masks: np.ndarray) -> list[bool]:
        flat = np.asarray(masks, dtype=bool).reshape(-1)
        return [bool(flat[b]) for b in self._bits]

    def _check(self, step: int, masks: np.ndarray) -> np.ndarray:
        if self.estop_latched:
            raise EmergencyStopLatched(f"{self.name}: emergency stop latched; call reset() first")
        return check_masks(step, masks, self._healthy)

    def write(self, step: int, t: float, masks: np.ndarray) -> Ack:
        """On-demand write of every line.

        Parameters
        ----------
        step : int
            Step index.
        t : float
            Planned time in s.
        masks : ndarray of bool, shape (C, P, N)
            The solenoid state.
        """
        m = self._check(step, masks)
        if self._do is None:
            raise LinkError(f"{self.name}: not open")
        sent = time.perf_counter()
        try:
            self._do.write(self._data(m), auto_start=True)
        except Exception as exc:  # noqa: BLE001
            raise LinkError(f"{self.name}: write failed: {exc}") from None
        now = time.perf_counter()
        return Ack(device_time=now - self._t0, position=self._read_position(), sent=sent,
                   received=now)

    def _read_position(self) -> float:
        if self._ai is None:
            return math.nan
        p = self.wiring.position
        v = float(self._ai.read())
        return p.offset + p.metres_per_volt * v  # type: ignore[union-attr]

    def measure(self, t: float) -> Ack:
        """Read the position sensor (NaN without one).

        Parameters
        ----------
        t : float
            Planned time (unused: the DAQ reads now).
        """
        now = time.perf_counter()
        return Ack(device_time=now - self._t0, position=self._read_position(), sent=now,
                   received=time.perf_counter())

    def heartbeat(self) -> Ack:
        """Reset the hardware watchdog (if configured)."""
        if self._wd is not None:
            self._wd.reset_timer()
        now = time.perf_counter()
        return Ack(device_time=now - self._t0, position=math.nan, sent=now, received=now)

    def play_buffered(self, schedule: Any, timeout: float | None = None) -> float:
        """Play a schedule hardware-timed; returns the wall time it took (s).

        The sample clock runs at ``1 / control_period``; sample ``n`` is the state of the step
        whose tick is ``n`` (steps held through gaps), plus one final all-off sample.

        Parameters
        ----------
        schedule : Schedule
            The (validated) schedule.
        timeout : float, optional
            Seconds to wait for the task (default its length + 5 s).
        """
        from nidaqmx.constants import AcquisitionType

        ticks = np.round((schedule.times - schedule.times[0]) / schedule.control_period
                         ).astype(int)
        n = int(ticks[-1]) + 2
        data = np.zeros((len(self._bits), n), dtype=bool)
        for k in range(schedule.n_steps):
            m = self._check(k, schedule.masks[k])
            end = int(ticks[k + 1]) if k + 1 < schedule.n_steps else n - 1
            data[:, ticks[k]:end] = np.array(self._data(m))[:, None]
        self._do.timing.cfg_samp_clk_timing(1.0 / schedule.control_period,
                                            sample_mode=AcquisitionType.FINITE,
                                            samps_per_chan=n)
        self._do.write(data.tolist(), auto_start=False)
        t0 = time.perf_counter()
        self._do.start()
        self._do.wait_until_done(timeout=timeout if timeout is not None else
                                 n * schedule.control_period + 5.0)
        self._do.stop()
        return time.perf_counter() - t0

    def all_off(self) -> None:
        """Every line low (on demand; a running buffered task is stopped first)."""
        if self._do is None:
            return
        with contextlib.suppress(Exception):  # not running
            self._do.stop()
        with contextlib.suppress(Exception):  # back from a buffered playback
            self._do.timing.samp_timing_type = self._lib().constants.SampleTimingType.ON_DEMAND
        self._do.write([False] * len(self.wiring.lines), auto_start=True)

    def emergency_stop(self) -> None:
        """Every line low, latched on the host."""
        self.estop_latched = True
        self.all_off()

    def reset(self) -> None:
        """Unlatch the host's emergency stop."""
        self.estop_latched = False

    def close(self) -> None:
        """Close the tasks (the output task after driving every line low)."""
        for name in ("_wd", "_ai", "_do"):
            task = getattr(self, name)
            if task is not None:
                with contextlib.suppress(Exception):
                    task.close()
                setattr(self, name, None)
