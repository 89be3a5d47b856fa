"""The mock I/O board's slow I/O on Modbus TCP: PT100 oil temperatures, the prime mover drive (enable, speed
setpoint, status), the board's identity (REFERENCE section 4: the oil temperature is "slow"; thesis 4.4).

The register map is hil/data/modbus.toml (``drivers.slow_io.RegisterMap``; docs/modbus.md is generated from it
by ``register_map_markdown``). Two layers:

* ``SlowIOModule(board)``: the slow-I/O module without transport: a register image per table and the drive's
  logic. ``read`` / ``write`` come from any thread (a write is checked and stored, ``SlowIORefused`` if the
  board refuses it); ``update(now_s)``, called by the plant loop, applies what was written to the board and
  refreshes the input image. Everything under one lock.
* ``ModbusBoardServer(board, host, port, device_id)``: a pymodbus TCP server on that module, its asyncio loop
  in a daemon thread of the plant process. pymodbus 3.16 serves a copy of the data it is given, so the
  registers are not pushed into it: a ``SimDevice`` action copies the module's image into the served registers
  at every request, and hands every write to the module first (its refusal becomes the Modbus exception).

The drive (dhpms.shaft: a speed-controlled electric drive following its reference at max_accel_rad_s2): its
speed reference is the plant input ``shaft_speed_ref``, the one CAN SpeedSetpoint writes (``board.apply`` with
``commands.speed_ref``). Enabled, it commands speed_setpoint when that or the enable is written (a later CAN
setpoint then wins: status bit external_setpoint); disabled or faulted, it holds the reference at 0 at every
update, whoever wrote it, and the shaft coasts down at the rate limit. At power-up it is enabled at the speed the
plant starts with. The communication watchdog (heartbeat_timeout_ms > 0) faults an enabled drive whose
heartbeat register has not changed for that long (plant time, seen at updates).

The PT100 module reports degrees: it linearises the board's RTD converter codes with the drivers' IEC 60751
calibration (one implementation of the formula), from the board's datasheet.
"""

from __future__ import annotations

import asyncio
import copy
import sys
import threading

from drivers.calibration import Calibration
from drivers.slow_io import (BIT_KINDS, ILLEGAL_ADDRESS, ILLEGAL_VALUE, KINDS, WRITABLE, RegisterMap,
                             SlowIORefused)
from plant_rt import layout as L
from plant_rt.sensors import TEMPERATURE_NAMES

STATUS_BITS = ("ready", "enabled", "running", "at_speed", "fault", "external_setpoint")
_INPUTS = {"board_id", "firmware_version", "serial_number", "io_period_us", "uptime_ms", "update_interval_ms",
           "drive_state", "shaft_speed", "speed_reference", "shaft_torque", "watchdog_trips"}
_HOLDING = ("drive_enable", "speed_setpoint", "heartbeat_timeout_ms", "heartbeat")
_COILS = ("fault_reset",)


def _check(regmap: RegisterMap) -> None:
    """The map names exactly what the module serves (a register added to the TOML alone would read 0)."""
    inputs = {r.name for r in regmap.table("input") if r.channel is None}
    problems = []
    if inputs != _INPUTS:
        problems.append(f"input registers {sorted(inputs ^ _INPUTS)}")
    if tuple(r.name for r in regmap.table("holding")) != _HOLDING:
        problems.append(f"holding registers must be {_HOLDING}")
    if tuple(r.name for r in regmap.table("coil")) != _COILS:
        problems.append(f"coils must be {_COILS}")
    if tuple(r.name for r in regmap.table("discrete")) != STATUS_BITS or regmap["drive_state"].bits != STATUS_BITS:
        problems.append(f"discrete inputs and drive_state bits must be {STATUS_BITS}")
    if problems:
        raise ValueError("hil/data/modbus.toml does not match plant_rt/modbus_board.py: " + "; ".join(problems))


class SlowIOModule:
    """Register image and drive logic of the board's slow I/O (no transport); thread-safe."""

    def __init__(self, board, regmap: RegisterMap | None = None):
        if board.sensors is None or board.raw is None:
            raise RuntimeError("the board has no sensor board: build it as MockIOBoard(plant, SensorBoard(P, seed))")
        self.board = board
        self.map = m = regmap if regmap is not None else RegisterMap(board.plant.P["modbus"])
        _check(m)
        self._rtd = Calibration.from_datasheet(board.sensors.datasheet).rtd
        self._temps = [(r, TEMPERATURE_NAMES.index(r.channel)) for r in m.table("input") if r.channel is not None]
        d = m.drive
        self._running_thr = float(d["running_threshold_rad_s"])
        self._at_speed_tol = float(d["at_speed_tolerance_rad_s"])
        ident = m.identity
        major, minor = ident["firmware"]
        self._fixed = {"board_id": int(ident["board_id"]), "firmware_version": int(major) * 256 + int(minor),
                       "serial_number": int(ident["serial_number"]),
                       "io_period_us": round(board.plant.io_period * 1e6)}
        self._lock = threading.Lock()
        self._image = {k: [0] * m.size(k) for k in KINDS}
        self._written: set[str] = set()
        self._fault = False
        self._trips = 0
        self._t_last = self._t_hb = None
        self._interval = 0.0
        ref = float(board.plant.inputs.shaft_speed_ref)
        self._applied = ref                              # the reference this drive last commanded
        sp = m["speed_setpoint"]
        self._set_holding("drive_enable", 1 if ref > 0.0 else 0)
        self._set_holding("speed_setpoint", min(max(ref, sp.minimum), sp.maximum))
        self._set_holding("heartbeat_timeout_ms", d["heartbeat_timeout_ms"])
        self._refresh()

    # ------------------------------------------------------------------ register access (any thread)
    def _span(self, kind: str, address: int, count: int) -> None:
        if kind not in KINDS:
            raise SlowIORefused(ILLEGAL_ADDRESS, f"no register table {kind!r}")
        if count < 1 or address < 0 or address + count > len(self._image[kind]):
            raise SlowIORefused(ILLEGAL_ADDRESS, f"{kind} {address}..{address + count - 1} is outside the map "
                                                 f"(0..{len(self._image[kind]) - 1})")

    def read(self, kind: str, address: int, count: int) -> list[int]:
        """Raw words (bits as 0/1) of ``count`` registers from ``address``."""
        with self._lock:
            self._span(kind, address, count)
            return self._image[kind][address:address + count]

    def image(self, kind: str) -> list[int]:
        """A copy of a whole table."""
        with self._lock:
            return list(self._image[kind])

    def write(self, kind: str, address: int, values) -> None:
        """Check and store a client's write (all or nothing); it acts at the next ``update``."""
        values = [int(v) for v in values]
        with self._lock:
            if kind not in WRITABLE:
                raise SlowIORefused(ILLEGAL_ADDRESS, f"{kind} registers are read-only")
            self._span(kind, address, len(values))
            end = address + len(values)
            hit = [r for r in self.map.table(kind) if r.address < end and r.address + r.size > address]
            for r in hit:
                if r.address < address or r.address + r.size > end:
                    raise SlowIORefused(ILLEGAL_ADDRESS, f"{r.name} takes {r.size} registers from {r.address}: "
                                                         "write all of them")
                words = values[r.address - address:r.address - address + r.size]
                raw = words[0] if kind in BIT_KINDS else r.decode_raw(words)
                if not r.accepts(raw):
                    raise SlowIORefused(ILLEGAL_VALUE, f"{r.name} = {raw * r.scale:g}{' ' + r.unit if r.unit else ''}"
                                                       f" is outside [{r.minimum:g}, {r.maximum:g}]")
                if r.name == "drive_enable" and raw == 1 and self._fault:
                    raise SlowIORefused(ILLEGAL_VALUE, "the drive is faulted: write fault_reset first")
            img = self._image[kind]
            for r in hit:
                new = values[r.address - address:r.address - address + r.size]
                if kind == "coil" and new == [0]:
                    continue                              # a reset request stays until update has done it
                if r.name == "heartbeat" and new == img[r.address:r.address + r.size]:
                    continue                              # the same heartbeat again does not feed the watchdog
                img[r.address:r.address + r.size] = new
                self._written.add(r.name)

    # ------------------------------------------------------------------ the plant loop's side
    def _value(self, name: str):
        r = self.map[name]
        return r.decode(self._image[r.kind][r.address:r.address + r.size])

    def _set_holding(self, name: str, value: float) -> None:
        r = self.map[name]
        self._image[r.kind][r.address:r.address + r.size] = r.encode(value, saturate=True)

    def _command_speed(self, rad_s: float) -> None:
        cmd = copy.deepcopy(self.board.commands)
        cmd.speed_ref = float(rad_s)
        self.board.apply(cmd)
        self._applied = float(rad_s)

    def update(self, now_s: float) -> None:
        """Apply what clients wrote since the last call to the board, run the watchdog, refresh the inputs.

        ``now_s``: the plant's time (lockstep) or any monotonic clock in seconds; the watchdog runs on it.
        """
        with self._lock:
            written, self._written = self._written, set()
            if self._t_last is not None and now_s > self._t_last:
                self._interval = now_s - self._t_last
            self._t_last = now_s
            if "fault_reset" in written:
                self._fault = False
                self._image["coil"][self.map["fault_reset"].address] = 0
            enabled = self._value("drive_enable") == 1
            if self._t_hb is None or written & {"heartbeat", "heartbeat_timeout_ms", "drive_enable"}:
                self._t_hb = now_s
            if written & {"drive_enable", "speed_setpoint"}:
                self._command_speed(self._value("speed_setpoint") if enabled else 0.0)
            timeout = self._value("heartbeat_timeout_ms") * 1e-3
            if enabled and timeout > 0.0 and now_s - self._t_hb > timeout:
                self._fault = True
                self._trips = min(self._trips + 1, 0xFFFF)
                self._set_holding("drive_enable", 0)
                enabled = False
            if not enabled and self.board.plant.inputs.shaft_speed_ref != 0.0:
                self._command_speed(0.0)
            self._refresh()

    def _refresh(self) -> None:
        """The input and discrete images from the board (lock held)."""
        plant, raw = self.board.plant, self.board.raw
        omega = float(plant.s[L.S_OMEGA])
        ref = float(plant.inputs.shaft_speed_ref)
        enabled = self._value("drive_enable") == 1 and not self._fault
        flags = {"ready": not self._fault, "enabled": enabled, "running": abs(omega) > self._running_thr,
                 "at_speed": enabled and abs(omega - ref) <= self._at_speed_tol, "fault": self._fault,
                 "external_setpoint": ref != self._applied}
        values = dict(self._fixed, uptime_ms=raw.t_us // 1000, update_interval_ms=self._interval * 1e3,
                      drive_state=sum(1 << i for i, b in enumerate(STATUS_BITS) if flags[b]),
                      shaft_speed=omega, speed_reference=ref, shaft_torque=float(plant.s[L.S_TORQUE]),
                      watchdog_trips=self._trips)
        celsius = self._rtd.celsius(raw.temperature_code)
        for r, i in self._temps:
            values[r.name] = float(celsius[i])
        img = self._image["input"]
        for r in self.map.table("input"):
            img[r.address:r.address + r.size] = r.encode(values[r.name], saturate=True)
        self._image["discrete"] = [int(flags[r.name]) for r in self.map.table("discrete")]

    @property
    def watchdog_trips(self) -> int:
        return self._trips

    @property
    def fault(self) -> bool:
        return self._fault


# ---- the Modbus TCP server -----------------------------------------------------------------------------------
_FC_KIND = {1: "coil", 5: "coil", 15: "coil", 2: "discrete", 3: "holding", 6: "holding", 16: "holding",
            22: "holding", 23: "holding", 4: "input"}
_SIM_KINDS = ("coil", "discrete", "holding", "input")          # the order of SimDevice's four blocks


class ModbusBoardServer:
    """A Modbus TCP server on the board's ``SlowIOModule``, in a daemon thread of the plant process.

    ``start()`` binds (port 0: a free one) and returns the port; ``update(now_s)`` every 10-100 ms of plant time
    (hil/data/modbus.toml server.update_period_s) from the plant loop; ``stop()`` at the end.
    """

    def __init__(self, board, host: str = "127.0.0.1", port: int = 0, device_id: int = 1,
                 regmap: RegisterMap | None = None):
        self.module = SlowIOModule(board, regmap)
        self.map = self.module.map
        self.host, self.port, self.device_id = host, int(port), int(device_id)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server = None
        self._error: BaseException | None = None

    def update(self, now_s: float) -> None:
        """Take the clients' writes to the board and the board's slow values into the registers."""
        self.module.update(now_s)

    # ------------------------------------------------------------------ server thread
    def _device(self):
        from pymodbus.pdu.device import ModbusDeviceIdentification
        from pymodbus.simulator import DataType, SimData, SimDevice

        def block(kind):
            n = self.map.size(kind)
            if kind in BIT_KINDS:
                return [SimData(0, count=n, values=False, datatype=DataType.BITS)]
            return [SimData(0, count=n, values=0, datatype=DataType.REGISTERS)]

        ident = self.map.identity
        major, minor = ident["firmware"]
        identity = ModbusDeviceIdentification(info_name={
            "VendorName": ident["vendor"], "ProductCode": f"0x{int(ident['board_id']):04X}",
            "MajorMinorRevision": f"{major}.{minor}", "ProductName": ident["product"],
            "ModelName": f"serial {ident['serial_number']}"})
        return SimDevice(self.device_id, simdata=tuple(block(k) for k in _SIM_KINDS), action=self._action,
                         identity=identity), identity

    async def _action(self, function_code, start_address, address, count, registers, set_values):
        """Every request: a write goes to the module first; then the served block is the module's image."""
        from pymodbus.constants import ExcCodes
        from pymodbus.simulator.simutils import SimUtils

        kind = _FC_KIND.get(function_code)
        if kind is None:
            return ExcCodes.ILLEGAL_FUNCTION
        try:
            if set_values is not None:
                self.module.write(kind, address, [int(v) for v in set_values])
        except SlowIORefused as exc:
            return ExcCodes(exc.code)
        image = self.module.image(kind)
        if kind in BIT_KINDS:
            image = SimUtils.bitsToRegisters([bool(b) for b in image] + [False] * (-len(image) % 16))
        registers[:len(image)] = image
        return None

    async def _serve(self, ready: threading.Event) -> None:
        from pymodbus.server import ModbusTcpServer

        try:
            device, identity = self._device()
            self._server = ModbusTcpServer(device, address=(self.host, self.port), identity=identity)
            await self._server.serve_forever(background=True)
            self.port = self._server.transport.sockets[0].getsockname()[1]
        except BaseException as exc:
            self._error = exc
            ready.set()
            return
        ready.set()
        await self._server.serving

    def start(self, timeout: float = 5.0) -> int:
        """Start serving; returns the bound port."""
        if self._thread is not None:
            raise RuntimeError("the Modbus server is already running")
        ready = threading.Event()
        self._loop = loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=loop.run_until_complete, args=(self._serve(ready),),
                                        name="modbus-server", daemon=True)
        self._thread.start()
        if not ready.wait(timeout) or self._error is not None:
            err = self._error
            self.stop()
            raise OSError(f"Modbus TCP server could not listen on {self.host}:{self.port}: "
                          f"{err or 'address in use or not available'}") from err
        return self.port

    def stop(self, timeout: float = 5.0) -> None:
        """Close the listener and every connection; join the thread."""
        if self._thread is None:
            return
        if self._server is not None and self._loop.is_running():
            asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop).result(timeout)
        self._thread.join(timeout)
        if not self._thread.is_alive():
            self._loop.close()
        self._thread = self._server = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
        return False


# ---- documentation ------------------------------------------------------------------------------------------
DOC_BEGIN = "<!-- register map: generated from hil/data/modbus.toml by plant_rt.modbus_board.register_map_markdown() -->"
DOC_END = "<!-- end of the generated register map -->"
_TITLES = {"input": "Input registers (function 4, read)", "holding": "Holding registers (functions 3, 6, 16)",
           "coil": "Coils (functions 1, 5, 15)", "discrete": "Discrete inputs (function 2, read)"}


def register_map_markdown(regmap: RegisterMap | None = None) -> str:
    """The register map as Markdown tables, one per table (docs/modbus.md holds this between DOC_BEGIN/END)."""
    m = regmap if regmap is not None else RegisterMap.load()
    out = []
    for kind in ("input", "holding", "coil", "discrete"):
        out += [f"### {_TITLES[kind]}", "", "| address | name | format | unit | scale | range | what |",
                "|---|---|---|---|---|---|---|"]
        for r in m.table(kind):
            addr = str(r.address) if r.size == 1 else f"{r.address}-{r.address + r.size - 1}"
            rng = "" if r.minimum is None and r.maximum is None else f"{r.minimum:g} .. {r.maximum:g}"
            scale = "" if r.format == "bit" else f"{r.scale:g}"
            what = r.what + (f"; bits: {', '.join(f'{i} {b}' for i, b in enumerate(r.bits))}" if r.bits else "")
            what = what.replace("|", "\\|")
            out.append(f"| {addr} | `{r.name}` | {r.format} | {r.unit} | {scale} | {rng} | {what} |")
        out.append("")
    return "\n".join(out).rstrip("\n") + "\n"


def _write_doc(path: str) -> None:
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    head, rest = text.split(DOC_BEGIN, 1)
    _, tail = rest.split(DOC_END, 1)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(f"{head}{DOC_BEGIN}\n{register_map_markdown()}{DOC_END}{tail}")


if __name__ == "__main__":
    # python -m plant_rt.modbus_board [docs/modbus.md]: print the tables, or rewrite them in that file
    if len(sys.argv) > 1:
        _write_doc(sys.argv[1])
    else:
        print(register_map_markdown(), end="")
