"""The board's slow I/O on Modbus TCP: a pymodbus TCP server on the plant's ``SlowIOModule``, its asyncio loop
in a daemon thread of the plant process (register map: ``machine.modbus``; docs/modbus.md).

pymodbus 3.16 serves a copy of the data it is given, so the registers are not pushed into it: a ``SimDevice``
action copies the module's image into the served registers at every request, and hands every write to the
module first (its refusal becomes the Modbus exception).
"""

from __future__ import annotations

import asyncio
import threading

from pymodbus.constants import ExcCodes
from pymodbus.pdu.device import ModbusDeviceIdentification
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice
from pymodbus.simulator.simutils import SimUtils

from machine.modbus import BIT_KINDS, RegisterMap, SlowIORefused
from plant_rt.slow_io_module import SlowIOModule

# ---- the Modbus TCP server -----------------------------------------------------------------------------------
_FC_KIND = {1: "coil", 5: "coil", 15: "coil", 2: "discrete", 3: "holding", 6: "holding", 16: "holding",
            22: "holding", 23: "holding", 4: "input"}
_SIM_KINDS = ("coil", "discrete", "holding", "input")          # the order of SimDevice's four blocks


class ModbusBoardServer:
    """A Modbus TCP server on the board's ``SlowIOModule``, in a daemon thread of the plant process.

    ``start()`` binds (port 0: a free one) and returns the port; ``update(now_s)`` every 10-100 ms of plant time
    (machine/data/modbus.toml server.update_period_s) from the plant loop; ``stop()`` at the end.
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
